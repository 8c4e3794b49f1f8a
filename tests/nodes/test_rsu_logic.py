"""The RSU's CP decisions without zenoh: sequence numbers, the frame origin, the low-latency size limit."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.nodes import cp_message as cpm
from testbed.nodes.rsu_logic import LOG_EVERY, REASON_OVER_LOWLATENCY, RsuConfig, RsuLogic
from testbed.twin.frame import CATEGORY_CODE, PerceivedFrame


def frame(n: int, k: int = 7) -> PerceivedFrame:
    z = np.zeros(n)
    return PerceivedFrame(t=0.1 * k, frame=k, rsu_id="rsu-1", track_id=np.arange(n, dtype=np.int64),
                          category=np.full(n, CATEGORY_CODE["car"], dtype=np.int8), length=z + 4.5, width=z + 1.8,
                          x=np.arange(n, dtype=float), y=z - 3.0, yaw=z, v=z + 2.0, v_lon=z + 2.0, v_lat=z)


def limit_for(n_objects: int) -> int:
    return cpm.HEADER_BYTES + n_objects * cpm.OBJECT_BYTES


def send(logic: RsuLogic, f: PerceivedFrame, t_ns: int = 1_000_000_000):
    return logic.send(logic.encode(f), t_ns, world_frame=f.frame, run_t=f.t, world_wall_ns=t_ns - 2_000_000)


def test_messages_carry_the_rsu_origin_a_sequence_and_the_stamp_taken_before_put():
    logic = RsuLogic(RsuConfig(numeric_id=1, origin_xy=(9.0, 9.0)))
    a, b = send(logic, frame(3), 5_000_000_000), send(logic, frame(2), 5_100_000_000)
    ma, mb = cpm.decode(a.data), cpm.decode(b.data)
    assert (ma.seq, mb.seq) == (1, 2) and ma.origin_xy == (9.0, 9.0) and ma.send_time_ns == 5_000_000_000
    np.testing.assert_allclose(ma.x, [0.0, 1.0, 2.0])  # RSU-frame positions, the origin only in the header
    assert a.publish and not a.mirror and a.reason == "" and a.log is None
    assert a.tx_row == {"seq": 1, "frame": 7, "run_t": pytest.approx(0.7), "send_ns": 5_000_000_000,
                        "bytes": len(a.data), "objects": 3, "world_to_send_ms": 2.0, "sent": True, "reason": ""}


def test_an_oversize_frame_is_counted_by_reason_in_its_row_and_logged_first_then_every_100th():
    logic = RsuLogic(RsuConfig(numeric_id=1, origin_xy=(0, 0), lowlatency=True, max_bytes=limit_for(5),
                               direct_mirror=True))
    fits = send(logic, frame(5))
    assert fits.publish and fits.mirror and len(fits.data) == limit_for(5)
    outs = [send(logic, frame(6)) for _ in range(2 * LOG_EVERY)]
    assert not any(o.publish or o.mirror for o in outs)
    assert all(o.reason == REASON_OVER_LOWLATENCY and o.tx_row["sent"] is False
               and o.tx_row["reason"] == REASON_OVER_LOWLATENCY for o in outs)
    assert logic.refused == {REASON_OVER_LOWLATENCY: 2 * LOG_EVERY} and logic.oversize == 2 * LOG_EVERY
    logged = [i + 1 for i, o in enumerate(outs) if o.log]
    assert logged == [1, LOG_EVERY, 2 * LOG_EVERY]
    assert "cp.lowlatency: false" in outs[0].log and "6 objects" in outs[0].log
    # a refused frame uses its sequence number: the CAV's PDR sees it as not received
    assert [o.tx_row["seq"] for o in outs[:2]] == [2, 3] and send(logic, frame(1)).tx_row["seq"] == 2 * LOG_EVERY + 2


def test_without_the_low_latency_transport_any_size_goes_out():
    logic = RsuLogic(RsuConfig(numeric_id=2, origin_xy=(0, 0), lowlatency=False, max_bytes=limit_for(1)))
    out = send(logic, frame(50))
    assert out.publish and out.reason == "" and logic.oversize == 0


def test_raw_mode_sends_a_point_cloud_with_the_origin():
    logic = RsuLogic(RsuConfig(numeric_id=1, origin_xy=(9.0, -4.0), cp_mode="raw", raw_points=1000),
                     np.random.default_rng(1))
    msg = cpm.decode(send(logic, frame(3)).data)
    assert msg.points is not None and len(msg.points) == 1000 and msg.origin_xy == (9.0, -4.0) and len(msg) == 0
    with pytest.raises(ValueError, match="cp_mode"):
        RsuLogic(RsuConfig(numeric_id=1, origin_xy=(0, 0), cp_mode="voxels"))


def test_the_rsu_frame_origin_is_the_twin_profiles_rsu_position():
    from testbed.nodes.rsu_logic import rsu_map_origin

    assert rsu_map_origin(1) == (9.0, 9.0)  # intersection 1: the 12.7 m every CP object was off
    assert rsu_map_origin("intersection-2") == rsu_map_origin(2)


def test_a_clock_jump_past_zenohs_lease_is_one_stall_each_and_normal_turns_are_none():
    from testbed.nodes.rsu_logic import ZENOH_LEASE_S, StallWatch

    w = StallWatch(now=100.0)
    assert [w.tick(100.0 + 0.2 * k) for k in range(1, 6)] == [None] * 5  # 0.2 s turns: the loop's longest wait
    assert w.tick(101.0 + ZENOH_LEASE_S) is None  # exactly the lease is no stall
    s = w.tick(101.0 + ZENOH_LEASE_S + 5.0)  # frozen for 5 s (SIGSTOP)
    assert s is not None and s.gap_s == pytest.approx(5.0) and s.count == 1 and w.stalls == 1
    assert w.tick(107.2) is None  # the next turn after the stall is normal again
    assert w.tick(105.0) is None and w.tick(107.3) is None  # a clock going back is neither a stall nor a reset
    assert w.tick(109.0).count == 2
    with pytest.raises(ValueError, match="stall_s"):
        StallWatch(0.0, stall_s=0.0)


def test_the_stall_bound_is_the_lease_the_sessions_are_opened_with():
    import json

    from testbed.nodes import bus
    from testbed.nodes.rsu_logic import ZENOH_LEASE_S

    assert json.loads(bus._config("peer").get_json("transport/link/tx/lease")) == ZENOH_LEASE_S * 1000


def test_a_freeze_asks_for_a_restart_and_a_slow_turn_does_not():
    """Defect 8 (the RSU side): a stall that was a freeze (a stop seen, or a jump of RESTART_GAP_S) asks
    the RSU to re-execute itself; a slow turn just past the lease on a busy host is a stall row only."""
    from testbed.nodes.rsu_logic import RESTART_GAP_S, ZENOH_LEASE_S, StallWatch

    assert ZENOH_LEASE_S < 1.3 < RESTART_GAP_S < 2.5
    w = StallWatch(now=0.0)
    slow = w.tick(1.3)  # a busy host, no stop: its peers' transports may have outlived it
    assert slow is not None and not slow.restart
    stopped = w.tick(2.6, continued=True)  # the same jump after a SIGSTOP/SIGCONT
    assert stopped is not None and stopped.restart and stopped.count == 2
    assert w.tick(3.1, continued=True) is None  # a stop shorter than the lease: no stall, no restart
    hung = w.tick(5.6)  # frozen 2.5 s with no stop seen (a hung host)
    assert hung is not None and hung.restart
    resumed = StallWatch(now=0.0, count=3)  # a re-executed RSU goes on counting
    assert resumed.tick(RESTART_GAP_S + 1.0).count == 4
    with pytest.raises(ValueError, match="restart_s"):
        StallWatch(0.0, stall_s=2.0, restart_s=1.0)


def test_a_resumed_rsu_goes_on_numbering_and_counting_where_it_stopped():
    """The re-executed RSU's CP numbers go on (a CAV's PDR counts over them: starting again at 1 would
    count the same numbers twice), and so do its refusal counts."""
    from testbed.nodes.rsu_logic import Resume

    cfg = RsuConfig(numeric_id=1, origin_xy=(9.0, 9.0), lowlatency=True, max_bytes=limit_for(5))
    first = RsuLogic(cfg)
    send(first, frame(3))
    send(first, frame(6))  # refused: over the limit
    state = Resume.from_json(Resume(seq=first.seq, stalls=1, restarts=1, refused=dict(first.refused),
                                    prefetched=("intersection-1-right",)).to_json())
    again = RsuLogic(cfg, resume=state)
    s = send(again, frame(3))
    assert cpm.decode(s.data).seq == 3 and s.tx_row["seq"] == 3
    send(again, frame(6))
    assert again.oversize == 2 and state.prefetched == ("intersection-1-right",)


@pytest.mark.parametrize("text, key", [
    ("not json", "not JSON"), ("[1]", "not an object"), ('{"seq": -1}', "seq"), ('{"seq": true}', "seq"),
    ('{"stalls": 1.5}', "stalls"), ('{"refused": {"x": "2"}}', "refused"), ('{"prefetched": "a"}', "prefetched"),
    ('{"sequence": 3}', "unknown key 'sequence'"),
])
def test_a_malformed_resume_state_is_refused_naming_the_key(text, key):
    from testbed.nodes.rsu_logic import RESUME_ENV, Resume

    with pytest.raises(ValueError, match=f"{RESUME_ENV}: .*{key}|{RESUME_ENV}: {key}"):
        Resume.from_json(text)


# ---------------------------------------------------------------- signed CP (cp_auth)

def _pki(tmp_path):
    import time

    from testbed.nodes import cp_auth
    from testbed.nodes.pki import RunSecrets

    staged = cp_auth.stage_cp_pki({"rsu-1": 1}, tmp_path / "pub", RunSecrets(tmp_path).write, time.time(), 3600.0)
    certs = cp_auth.load_certs(staged.root_cert, list(staged.certs.values()), time.time())
    return cp_auth.load_signer(staged.keys["rsu-1"], staged.certs["rsu-1"]), certs


def test_a_signed_message_is_signed_over_the_stamp_and_verifies(tmp_path):
    """The RSU signs after the stamp (the signature covers send_time_ns): the CAV's verifier accepts
    exactly the bytes sent, and the stamp patched afterwards breaks the signature."""
    import time

    from testbed.nodes import cp_auth

    signer, certs = _pki(tmp_path)
    logic = RsuLogic(RsuConfig(numeric_id=1, origin_xy=(9.0, 9.0), signer=signer))
    now = time.time_ns()  # inside the certificate's validity
    s = send(logic, frame(3), now)
    assert len(s.data) == limit_for(3) + cpm.TRAILER_BYTES and s.tx_row["bytes"] == len(s.data)
    v = cp_auth.CpVerifier(cp_auth.VerifierConfig(rsu="rsu-1", numeric_id=1, origin_xy=(9.0, 9.0)), certs)
    msg = v.check(s.data, now + 100_000)
    assert msg.signed and msg.seq == 1 and msg.send_time_ns == now
    restamped = bytearray(s.data)
    cpm.stamp(restamped, now + 1)
    with pytest.raises(cp_auth.CpRejected) as exc:
        v.check(bytes(restamped), now + 100_000)
    assert exc.value.reason == "signature"


def test_the_lowlatency_limit_counts_the_trailer(tmp_path):
    """A frame that fits the limit unsigned but not with its 80-byte trailer is refused, not sent."""
    signer, _ = _pki(tmp_path)
    cfg = RsuConfig(numeric_id=1, origin_xy=(0, 0), lowlatency=True, max_bytes=limit_for(5), signer=signer)
    logic = RsuLogic(cfg)
    s = send(logic, frame(5))
    assert not s.publish and s.reason == REASON_OVER_LOWLATENCY and logic.oversize == 1
    assert send(logic, frame(3)).publish  # 3 objects + trailer = 340 B < 396 B
