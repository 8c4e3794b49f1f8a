"""The CP wire format: round trips, the category mapping, stamping, every rejection reason, fuzzing."""

from __future__ import annotations

import math
import struct
import timeit

import numpy as np
import pytest

from testbed.errors import UserError
from testbed.nodes import cp_message as cpm
from testbed.nodes.cp_message import (
    DECODE_REASONS,
    FLOAT_BOUNDS,
    HEADER_BYTES,
    LIDAR_32_POINTS,
    MAX_OBJECT_MESSAGE_BYTES,
    MAX_RAW_MESSAGE_BYTES,
    OBJECT_BYTES,
    OBJECT_FIELDS,
    POINT_BYTES,
    CpDecodeError,
    CpMessage,
    category_to_label,
    decode,
    encode,
    encode_raw,
    from_perceived,
    label_to_category,
    stamp,
    synthetic_point_cloud,
    to_state_rows,
)
from testbed.twin.frame import CATEGORIES, CATEGORY_CODE, PerceivedFrame
from testbed.twin.perception import CATEGORY_HEIGHT_M


def random_message(n: int, rng: np.random.Generator, **header) -> CpMessage:
    """n objects with every field random within the decoder's bounds (float32-exact values)."""
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    speed = rng.uniform(0, 60, n)
    ang = rng.uniform(-np.pi, np.pi, n)
    kw = dict(rsu_id=7, frame=123456, seq=98765, t=12.3, origin_x=4.5e5, origin_y=5.4e6, send_time_ns=1_700_000_000_123)
    kw.update(header)
    return CpMessage(
        **kw,
        object_id=rng.integers(0, 2 ** 32, n, dtype=np.uint32),
        existence_probability=f32(rng.random(n)), classification_probability=f32(rng.random(n)),
        x=f32(rng.uniform(-200, 200, n)), y=f32(rng.uniform(-200, 200, n)), z=f32(rng.uniform(0, 2, n)),
        yaw=f32(rng.uniform(-np.pi, np.pi, n)), var_x=f32(rng.uniform(0, 1, n)), var_y=f32(rng.uniform(0, 1, n)),
        var_yaw=f32(rng.uniform(0, 0.1, n)), v_lon=f32(speed * np.cos(ang)), v_lat=f32(speed * np.sin(ang)),
        yaw_rate=f32(rng.uniform(-1, 1, n)), length=f32(rng.uniform(0.3, 18, n)), width=f32(rng.uniform(0.3, 3, n)),
        height=f32(rng.uniform(0.5, 4, n)), label=rng.integers(0, 8, n).astype(np.uint8),
        shape_type=rng.integers(0, 2, n).astype(np.uint8),
        orientation_availability=rng.integers(0, 3, n).astype(np.uint8),
    )


def assert_same(a: CpMessage, b: CpMessage) -> None:
    for name in ("rsu_id", "frame", "seq", "t", "origin_x", "origin_y", "send_time_ns", "raw"):
        assert getattr(a, name) == getattr(b, name), name
    assert len(a) == len(b)
    for name in OBJECT_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    if a.raw:
        np.testing.assert_array_equal(a.points, b.points)


def reason(buf, **kw) -> str:
    with pytest.raises(CpDecodeError) as e:
        decode(buf, **kw)
    assert isinstance(e.value, UserError)
    assert e.value.reason in DECODE_REASONS
    return e.value.reason


def patched(buf: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(buf)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


def field_offset(name: str) -> int:
    return HEADER_BYTES + cpm.OBJECT_DTYPE.fields[name][1]


# -- sizes and round trips ------------------------------------------------------------------------------

def test_sizes_are_as_documented():
    assert HEADER_BYTES == 56 and OBJECT_BYTES == 68 and POINT_BYTES == 16
    assert MAX_OBJECT_MESSAGE_BYTES == 56 + 1000 * 68
    assert len(encode(random_message(50, np.random.default_rng(0)))) == 3456
    assert LIDAR_32_POINTS * POINT_BYTES * 10 * 8 / 1e6 == pytest.approx(73.7, abs=0.1)  # Mbit/s at 10 Hz


@pytest.mark.parametrize("n", [0, 1, 50, 1000])
def test_round_trip_every_field(n):
    msg = random_message(n, np.random.default_rng(n))
    buf = encode(msg)
    assert len(buf) == HEADER_BYTES + n * OBJECT_BYTES == msg.nbytes
    back = decode(bytes(buf))
    assert_same(msg, back)
    assert back.version == cpm.VERSION and not back.raw and back.points is None
    assert_same(msg, decode(memoryview(buf)))
    doubled = bytes(b for c in bytes(buf) for b in (c, 0))  # a strided memoryview over every other byte
    assert_same(msg, decode(memoryview(doubled)[::2]))
    assert_same(msg, decode(buf))
    if n:  # decoded arrays are private: writable, and changing the buffer afterwards does not move them
        x0 = float(back.x[0])
        back2 = decode(buf)
        buf[field_offset("x"):field_offset("x") + 4] = struct.pack("<f", 1.0)
        assert float(back2.x[0]) == float(msg.x[0]) and x0 == float(msg.x[0])
        back2.x[0] = 3.0


def test_round_trip_extremes_of_the_bounds():
    msg = random_message(4, np.random.default_rng(1))
    msg.x[:] = [1e4, -1e4, 0, 0]
    msg.y[:] = [-1e4, 1e4, 0, 0]
    msg.existence_probability[:] = [0, 1, 0, 1]
    msg.length[:] = [50, 1e-3, 50, 1]
    msg.v_lon[:] = [100, 0, -70.7, 70.7]
    msg.v_lat[:] = [0, -100, 70.7, 70.7]
    msg.yaw[:] = [2 * np.pi, -2 * np.pi, 0, 0]  # float32 of 2 pi rounds to within the bound
    msg.yaw = np.clip(msg.yaw, np.float32(-2 * np.pi), np.float32(2 * np.pi))
    assert_same(msg, decode(encode(msg)))


def test_header_integers_at_their_limits_and_beyond():
    msg = random_message(1, np.random.default_rng(2), rsu_id=65535, frame=2 ** 32 - 1, seq=2 ** 32 - 1,
                         send_time_ns=2 ** 64 - 1)
    assert_same(msg, decode(encode(msg)))
    for k, v in (("rsu_id", 65536), ("seq", -1), ("frame", 2 ** 32), ("send_time_ns", 2 ** 64)):
        with pytest.raises(ValueError, match=k):
            encode(random_message(0, np.random.default_rng(0), **{k: v}))
    bad = random_message(3, np.random.default_rng(0))
    bad.width = bad.width[:2]
    with pytest.raises(ValueError, match="width"):
        encode(bad)


def test_raw_round_trip_is_a_view():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-50, 50, (1000, 4)).astype(np.float32)
    buf = bytes(encode_raw(pts, rsu_id=2, frame=5, seq=9, t=0.5, origin_xy=(10.0, -20.0), send_time_ns=77))
    assert len(buf) == HEADER_BYTES + 1000 * POINT_BYTES
    back = decode(buf)
    assert back.raw and len(back) == 0 and back.points.shape == (1000, 4) and back.points.dtype == np.float32
    np.testing.assert_array_equal(back.points, pts)
    assert (back.rsu_id, back.frame, back.seq, back.t, back.origin_xy, back.send_time_ns) == (2, 5, 9, 0.5,
                                                                                             (10.0, -20.0), 77)
    assert np.shares_memory(back.points, np.frombuffer(buf, dtype=np.uint8))  # no copy
    # objects and points together, and an empty point cloud
    msg = random_message(3, rng)
    msg.points = pts[:10]
    assert_same(msg, decode(encode(msg)))
    empty = decode(encode_raw(np.zeros((0, 4), np.float32), rsu_id=1, frame=0, seq=0, t=0.0))
    assert empty.raw and empty.points.shape == (0, 4)
    with pytest.raises(ValueError, match="points"):
        encode_raw(np.zeros((5, 3), np.float32), rsu_id=1, frame=0, seq=0, t=0.0)


def test_synthetic_point_cloud_is_lidar_sized():
    rng = np.random.default_rng(4)
    pf = hand_frame()
    pts = synthetic_point_cloud(pf, LIDAR_32_POINTS, rng)
    assert pts.shape == (LIDAR_32_POINTS, 4) and pts.dtype == np.float32 and np.isfinite(pts).all()
    buf = encode_raw(pts, rsu_id=1, frame=0, seq=0, t=0.0)
    assert len(buf) == HEADER_BYTES + 921_600 < MAX_RAW_MESSAGE_BYTES
    assert decode(buf).points.shape == (LIDAR_32_POINTS, 4)
    on_obj = pts[pts[:, 2] > 0]
    assert len(on_obj) == pytest.approx(LIDAR_32_POINTS / 2, rel=0.05)
    # every object point lies on (or in) one of the boxes
    s = pf.state_matrix()
    inside = np.zeros(len(on_obj), dtype=bool)
    for row in s:
        dx, dy = on_obj[:, 0] - row[3], on_obj[:, 1] - row[4]
        lon = dx * np.cos(row[5]) + dy * np.sin(row[5])
        lat = -dx * np.sin(row[5]) + dy * np.cos(row[5])
        inside |= (np.abs(lon) <= row[1] / 2 + 1e-3) & (np.abs(lat) <= row[2] / 2 + 1e-3)
    assert inside.all()
    assert synthetic_point_cloud(np.zeros((0, 9)), 100, rng)[:, 2].max() == 0.0  # ground only


# -- categories, the twin's frames --------------------------------------------------------------------

def test_category_mapping_both_ways():
    expect = {"car": 1, "truck": 2, "bus": 3, "motorcycle": 5, "bicycle": 6, "pedestrian": 7, "unknown": 0}
    for name, label in expect.items():
        assert int(category_to_label(CATEGORY_CODE[name])) == label
        assert int(label_to_category(label)) == CATEGORY_CODE[name]
    codes = np.arange(len(CATEGORIES))
    np.testing.assert_array_equal(label_to_category(category_to_label(codes)), codes)
    assert int(label_to_category(cpm.LABEL_CODE["TRAILER"])) == CATEGORY_CODE["truck"]
    assert cpm.AUTOWARE_LABELS == ("UNKNOWN", "CAR", "TRUCK", "BUS", "TRAILER", "MOTORCYCLE", "BICYCLE",
                                   "PEDESTRIAN")


def hand_frame() -> PerceivedFrame:
    cat = np.array([CATEGORY_CODE[c] for c in ("car", "bus", "pedestrian", "unknown")], dtype=np.int8)
    return PerceivedFrame(
        t=3.2, frame=32, rsu_id="rsu-1", track_id=np.array([5, 9, 2 ** 32 + 3, 11], dtype=np.int64), category=cat,
        length=np.array([4.5, 12.0, 0.5, 1.0]), width=np.array([1.8, 2.5, 0.5, 0.8]),
        x=np.array([10.0, -20.0, 3.0, 0.5]), y=np.array([2.0, 5.0, -7.0, 30.0]),
        yaw=np.array([0.0, np.pi / 2, -1.0, 3.0]), v=np.array([5.0, 3.0, 1.2, 0.0]),
        v_lon=np.array([4.8, 3.0, 1.2, 0.0]), v_lat=np.array([1.4, 0.0, 0.0, 0.0]), sumo_id=["a", "b", "c", ""])


def test_from_perceived_and_back_to_state_rows():
    pf = hand_frame()
    msg = from_perceived(pf, rsu_id=3, seq=41, origin_xy=(100.0, 200.0), send_time_ns=5)
    assert (msg.rsu_id, msg.seq, msg.frame, msg.t, msg.origin_xy, len(msg)) == (3, 41, 32, 3.2, (100.0, 200.0), 4)
    np.testing.assert_array_equal(msg.object_id, [5, 9, 3, 11])  # modulo 2**32
    np.testing.assert_array_equal(msg.label, [1, 3, 7, 0])
    heights = [CATEGORY_HEIGHT_M[c] for c in ("car", "bus", "pedestrian", "unknown")]
    np.testing.assert_allclose(msg.height, heights)
    np.testing.assert_allclose(msg.z, np.array(heights) / 2)
    np.testing.assert_allclose(msg.var_x, cpm.DEFAULT_POSITION_SD_M ** 2)
    np.testing.assert_allclose(msg.var_yaw, cpm.DEFAULT_HEADING_SD_RAD ** 2)
    np.testing.assert_allclose(msg.existence_probability, cpm.DEFAULT_EXISTENCE_PROBABILITY)
    assert (msg.shape_type == cpm.SHAPE_BOUNDING_BOX).all()
    assert (msg.orientation_availability == cpm.ORIENTATION_AVAILABLE).all()
    back = decode(encode(msg))
    rows = to_state_rows(back)
    s = pf.state_matrix()
    s[:, 6] = np.hypot(pf.v_lon, pf.v_lat)  # v is recomputed from the twist
    np.testing.assert_allclose(rows, s, rtol=0, atol=1e-5)
    # into another frame whose map origin is (90, 210): positions shift by (+10, -10)
    moved = to_state_rows(back, origin_xy=(90.0, 210.0))
    np.testing.assert_allclose(moved[:, 3:5], s[:, 3:5] + [10.0, -10.0], atol=1e-5)
    # per-object arguments
    m2 = from_perceived(pf, rsu_id=3, seq=0, existence_probability=np.array([0.1, 0.2, 0.3, 0.4]),
                        position_sd_m=np.array([1.0, 2.0, 3.0, 4.0]), yaw_rate=0.5)
    np.testing.assert_allclose(decode(encode(m2)).var_y, [1, 4, 9, 16])
    np.testing.assert_allclose(m2.yaw_rate, 0.5)
    assert to_state_rows(CpMessage(rsu_id=1, frame=0, seq=0, t=0.0)).shape == (0, 9)


def test_stamp_patches_the_send_time_in_place():
    buf = encode(random_message(5, np.random.default_rng(5)), send_time_ns=1)
    before = bytes(buf)
    stamp(buf, 1_723_456_789_012_345_678)
    assert decode(buf).send_time_ns == 1_723_456_789_012_345_678
    changed = [i for i in range(len(buf)) if buf[i] != before[i]]
    assert changed and min(changed) >= cpm.SEND_TIME_OFFSET and max(changed) < cpm.SEND_TIME_OFFSET + 8
    mv = memoryview(buf)
    stamp(mv, 2)
    assert decode(buf).send_time_ns == 2


def test_encode_decode_speed_print():
    msg = random_message(50, np.random.default_rng(6))
    buf = bytes(encode(msg))
    te = min(timeit.repeat(lambda: encode(msg), number=200, repeat=3)) / 200
    td = min(timeit.repeat(lambda: decode(buf), number=200, repeat=3)) / 200
    print(f"\n50 objects, {len(buf)} B: encode {te * 1e6:.1f} us, decode {td * 1e6:.1f} us")


# -- rejections ---------------------------------------------------------------------------------------

def test_each_rejection_reason():
    rng = np.random.default_rng(7)
    good = bytes(encode(random_message(3, rng)))
    assert reason(good[:10]) == "truncated"
    assert reason(b"") == "truncated"
    assert reason(b"XDCP" + good[4:]) == "magic"
    assert reason(patched(good, 4, "<B", 2)) == "version"
    assert reason(patched(good, 5, "<B", 0x04)) == "flags"  # bit 1 is FLAG_SIGNED now
    assert reason(patched(good, 50, "<H", 1)) == "flags"  # reserved header field
    assert reason(patched(good, field_offset("reserved"), "<B", 1)) == "flags"
    assert reason(good + b"\0") == "length"  # trailing garbage
    assert reason(patched(good, 48, "<H", 4)) == "length"
    assert reason(patched(good, 48, "<H", 2)) == "length"
    assert reason(patched(good, 52, "<I", 16)) == "length"  # raw length without the raw flag
    raw = bytes(encode_raw(np.zeros((4, 4), np.float32), rsu_id=1, frame=0, seq=0, t=0.0))
    assert reason(patched(raw, 52, "<I", 60)) == "length"  # not a multiple of 16
    assert reason(patched(raw, 52, "<I", 48)) == "length"
    assert reason(good, max_bytes=len(good) - 1) == "oversize"
    big = bytes(encode(random_message(1001, rng)))
    assert reason(big) == "oversize"
    assert len(decode(big, max_bytes=len(big))) == 1001
    raw_big = bytes(encode_raw(np.zeros((5000, 4), np.float32), rsu_id=1, frame=0, seq=0, t=0.0))
    assert reason(raw_big, max_bytes=MAX_OBJECT_MESSAGE_BYTES) == "oversize"
    assert decode(raw_big).points.shape == (5000, 4)  # the raw default allows it
    # oversize is checked before anything is parsed: garbage too long is oversize, not magic
    assert reason(b"\xff" * (MAX_RAW_MESSAGE_BYTES + 1)) == "oversize"
    assert reason(b"\xff" * (len(good) + 1), max_bytes=len(good)) == "oversize"


ABSURD = [
    ("x", "<f", 1.0e4 * 1.001), ("y", "<f", -2.0e4), ("x", "<f", math.nan), ("y", "<f", math.inf),
    ("z", "<f", 150.0), ("yaw", "<f", 7.0), ("yaw", "<f", -math.inf), ("existence_probability", "<f", 1.5),
    ("classification_probability", "<f", -0.1), ("var_x", "<f", -1.0), ("var_yaw", "<f", math.nan),
    ("v_lon", "<f", 101.0), ("v_lat", "<f", -150.0), ("yaw_rate", "<f", 25.0), ("length", "<f", 0.0),
    ("width", "<f", -1.0), ("height", "<f", 51.0), ("length", "<f", math.nan), ("label", "<B", 8),
    ("shape_type", "<B", 2), ("orientation_availability", "<B", 3),
]


@pytest.mark.parametrize("name,fmt,value", ABSURD, ids=[f"{a}={c}" for a, _, c in ABSURD])
def test_absurd_object_values(name, fmt, value):
    msg = random_message(3, np.random.default_rng(8))
    msg.v_lon[:] = 1.0
    msg.v_lat[:] = 1.0
    good = bytes(encode(msg))
    bad = patched(good, field_offset(name) + 2 * OBJECT_BYTES, fmt, value)  # object 2
    with pytest.raises(CpDecodeError) as e:
        decode(bad)
    assert e.value.reason == "absurd"
    assert name in str(e.value) and "object 2" in str(e.value)


def test_absurd_speed_and_header():
    msg = random_message(2, np.random.default_rng(9))
    msg.v_lon[:] = 80.0
    msg.v_lat[:] = 80.0  # each axis within 100, but hypot 113 m/s
    with pytest.raises(CpDecodeError, match="speed") as e:
        decode(encode(msg))
    assert e.value.reason == "absurd"
    msg.v_lon[:] = 70.0
    msg.v_lat[:] = 70.0  # 99 m/s: fine
    decode(encode(msg))
    good = bytes(encode(random_message(1, np.random.default_rng(9))))
    for off, value in ((24, math.nan), (32, math.inf), (40, 2e8)):
        assert reason(patched(good, off, "<d", value)) == "absurd"
    raw = bytes(encode_raw(np.ones((3, 4), np.float32), rsu_id=1, frame=0, seq=0, t=0.0))
    assert reason(patched(raw, HEADER_BYTES + 16 + 8, "<f", math.nan)) == "absurd"
    assert reason(patched(raw, HEADER_BYTES + 32, "<f", 2e4)) == "absurd"


def test_every_truncation_is_truncated_or_length():
    rng = np.random.default_rng(10)
    for buf in (bytes(encode(random_message(2, rng))),
                bytes(encode_raw(np.ones((3, 4), np.float32), rsu_id=1, frame=0, seq=0, t=0.0))):
        for k in range(len(buf)):
            r = reason(buf[:k])
            assert r == ("truncated" if k < HEADER_BYTES else "length"), (k, r)


# -- fuzzing ------------------------------------------------------------------------------------------

def within_bounds(msg: CpMessage) -> None:
    """An independent statement of the decoder's promises about what it returns."""
    assert 0 <= msg.rsu_id < 2 ** 16 and 0 <= msg.seq < 2 ** 32 and 0 <= msg.frame < 2 ** 32
    assert math.isfinite(msg.t) and abs(msg.origin_x) <= 1e8 and abs(msg.origin_y) <= 1e8
    n = len(msg)
    assert n <= 1000 or msg.raw
    for name in OBJECT_FIELDS:
        assert len(getattr(msg, name)) == n
    if n:
        for name, (lo, hi) in FLOAT_BOUNDS.items():
            a = getattr(msg, name).astype(np.float64)
            assert np.isfinite(a).all() and (a >= lo).all() and (a <= hi).all(), name
        assert (msg.length > 0).all() and (msg.width > 0).all() and (msg.height > 0).all()
        assert (np.hypot(msg.v_lon.astype(float), msg.v_lat.astype(float)) <= 100.0 + 1e-9).all()
        assert (msg.label <= 7).all() and (msg.shape_type <= 1).all() and (msg.orientation_availability <= 2).all()
        rows = to_state_rows(msg)
        assert np.isfinite(rows).all() and set(rows[:, 0].astype(int).tolist()) <= set(range(len(CATEGORIES)))
    if msg.raw:
        assert msg.points.ndim == 2 and msg.points.shape[1] == 4 and np.isfinite(msg.points).all()
        assert (np.abs(msg.points[:, :3]) <= 1e4).all()


def test_decoded_fields_are_within_the_absurd_bounds():
    for n in (0, 1, 50):
        within_bounds(decode(encode(random_message(n, np.random.default_rng(n)))))


def test_fuzz_only_messages_or_decode_errors():
    rng = np.random.default_rng(20240611)
    seeds = [bytes(encode(random_message(n, rng))) for n in (0, 1, 3)]
    pts = rng.uniform(-50, 50, (5, 4)).astype(np.float32)
    seeds.append(bytes(encode_raw(pts, rsu_id=1, frame=2, seq=3, t=0.4)))
    m = random_message(2, rng)
    m.points = pts
    seeds.append(bytes(encode(m)))
    outcomes = {"ok": 0} | {r: 0 for r in DECODE_REASONS}
    for it in range(20_000):
        base = bytearray(seeds[it % len(seeds)])
        kind = rng.integers(7)
        if kind == 0:  # bit flips
            for _ in range(rng.integers(1, 9)):
                i = int(rng.integers(len(base) * 8))
                base[i // 8] ^= 1 << (i % 8)
        elif kind == 1:  # truncation
            base = base[:int(rng.integers(len(base) + 1))]
        elif kind == 2:  # random bytes
            base = bytearray(rng.bytes(int(rng.integers(0, 400))))
        elif kind == 3:  # appended bytes
            base += rng.bytes(int(rng.integers(1, 100)))
        elif kind == 4:  # a random slice overwritten
            i = int(rng.integers(len(base)))
            k = int(rng.integers(1, 9))
            base[i:i + k] = rng.bytes(len(base[i:i + k]))
        elif kind == 5:  # random header integers that keep the magic and version
            off, fmt = [(5, "<B"), (48, "<H"), (52, "<I"), (50, "<H")][int(rng.integers(4))]
            struct.pack_into(fmt, base, off, int(rng.integers(0, 2 ** (8 * struct.calcsize(fmt)))))
        else:  # random bytes behind a valid header prefix
            base = base[:HEADER_BYTES] + bytearray(rng.bytes(int(rng.integers(0, 300))))
        try:
            msg = decode(bytes(base))
        except CpDecodeError as e:
            outcomes[e.reason] += 1
            continue
        within_bounds(msg)
        outcomes["ok"] += 1
    print("\nfuzz outcomes:", outcomes)
    assert outcomes["ok"] > 1000  # many mutations (low mantissa bits, ids, times) stay valid
    for r in ("truncated", "magic", "length", "absurd", "flags"):
        assert outcomes[r] > 0, outcomes


def test_a_signed_message_has_the_flag_and_a_trailer_that_decode_sizes():
    """FLAG_SIGNED adds exactly TRAILER_BYTES at the end (cp_auth fills them); the decoder checks
    the length with the trailer, so a signed message without it, or a plain one with 80 bytes more,
    is refused as ``length``."""
    rng = np.random.default_rng(3)
    msg = random_message(4, rng)
    plain = bytes(encode(msg))
    signed = bytes(encode(msg, signed=True))
    assert len(signed) == len(plain) + cpm.TRAILER_BYTES == 56 + 4 * 68 + 80
    assert signed[cpm.FLAGS_OFFSET] == cpm.FLAG_SIGNED and plain[cpm.FLAGS_OFFSET] == 0
    assert signed[-cpm.TRAILER_BYTES:] == bytes(cpm.TRAILER_BYTES)  # zeroed for the signer
    back = decode(signed)
    assert back.signed and not decode(plain).signed
    assert_same(msg, back)
    assert reason(signed[:-cpm.TRAILER_BYTES]) == "length"
    assert reason(plain + bytes(cpm.TRAILER_BYTES)) == "length"
    assert cpm.TRAILER.size == cpm.TRAILER_BYTES == cpm.TRAILER_SIGNED_PREFIX + cpm.SIGNATURE_BYTES
