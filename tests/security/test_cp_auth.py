"""Attacks on cooperative perception, one test per attack class of the CP part of issue 17.

Each test drives one CAV's real decision logic (``CavLogic`` with the verifier a run builds,
``cp_auth``) and a real RSU's (``RsuLogic`` with its signer) on an injected clock, next to an
attacker that hands the CAV datagrams as a hostile zenoh client on the CP key would. Valid
messages come from the project's own encoder (``RsuLogic.encode`` / ``cp_message.encode``).

Each asserts the refusal, its ``cp_rejects`` reason and count, and that driving is unaffected:
step by step the fused objects and ``cp_state`` are those of the same drive without the
attacker. Each also shows that today's ``main`` took the message: its ``CavLogic.on_cp`` ran
``cp_message.decode`` and nothing else, so :func:`old_code_accepts` (decode of the message's
unsigned form) is what it would have done.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from testbed.nodes import cp_auth as A
from testbed.nodes import cp_message as cpm
from testbed.nodes.cav_logic import CavConfig, CavLogic
from testbed.nodes.pki import RunSecrets
from testbed.nodes.rsu_logic import Resume, RsuConfig, RsuLogic
from testbed.twin.frame import CATEGORY_CODE, GroundTruthFrame, PerceivedFrame
from tests.nodes.test_cav_logic import NoSensor

S = 1_000_000_000
MS = 1_000_000
ORIGIN = (9.0, 9.0)
RANGE_M = 50.0
N_CARS = 10
EGO = (0.0, -40.0)  # waiting inside the Wi-Fi range, 15 m or more from every other car
T0 = int(time.time()) * S  # the drive starts now: inside the certificates' validity


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("cp-pki")
    (d / "secrets").mkdir(mode=0o700)
    staged = A.stage_cp_pki({"rsu-1": 1, "rsu-2": 2}, d / "public", RunSecrets(d / "secrets").write,
                            T0 / S, 3600.0)
    signers = {r: A.load_signer(staged.keys[r], staged.certs[r]) for r in ("rsu-1", "rsu-2")}
    return staged, signers


class Clock:
    def __init__(self) -> None:
        self.ns = T0

    def __call__(self) -> int:
        return self.ns


def cars(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The other cars at frame k: on a ring inside the RSU's range, swaying east and west by 2 m."""
    a = np.linspace(0.0, 2.0 * np.pi, N_CARS, endpoint=False)
    return 25.0 * np.cos(a) + 2.0 * np.sin(0.1 * k), 25.0 * np.sin(a)


def truth(k: int) -> GroundTruthFrame:
    x, y = cars(k)
    n = N_CARS + 1
    z = np.zeros(n)
    return GroundTruthFrame(t=0.1 * k, frame=k, sumo_id=["cav-1"] + [f"car{i}" for i in range(N_CARS)],
                            category=np.full(n, CATEGORY_CODE["car"], np.int8), length=z + 4.5, width=z + 1.8,
                            x=np.r_[EGO[0], x], y=np.r_[EGO[1], y], yaw=z, v=z + 2.0, v_lon=z + 2.0, v_lat=z)


def perceived(k: int, n: int = N_CARS, t: float | None = None, x=None, y=None) -> PerceivedFrame:
    cx, cy = cars(k)
    x = cx[:n] if x is None else np.asarray(x, float)
    y = cy[:n] if y is None else np.asarray(y, float)
    n = len(x)
    z = np.zeros(n)
    return PerceivedFrame(t=0.1 * k if t is None else t, frame=k, rsu_id="rsu-1", track_id=np.arange(n, dtype=np.int64),
                          category=np.full(n, CATEGORY_CODE["car"], np.int8), length=z + 4.5, width=z + 1.8,
                          x=x, y=y, yaw=z, v=z + 2.0, v_lon=z + 2.0, v_lat=z)


def unsigned(frame: PerceivedFrame, *, seq: int, sent_ns: int, rsu_id: int = 1, origin=ORIGIN) -> bytes:
    """An attacker's message: the project's encoder, no signature (it has no RSU key)."""
    buf = cpm.encode(cpm.from_perceived(frame, rsu_id=rsu_id, seq=seq, origin_xy=origin))
    cpm.stamp(buf, sent_ns)
    return bytes(buf)


def old_code_accepts(data: bytes) -> bool:
    """What today's main did with a datagram: ``cp_message.decode`` of it, nothing else (its messages had
    no trailer: a signed one is judged in its unsigned form, flag and trailer taken off)."""
    b = bytearray(data)
    if len(b) > cpm.FLAGS_OFFSET and b[cpm.FLAGS_OFFSET] & cpm.FLAG_SIGNED:
        b[cpm.FLAGS_OFFSET] &= ~cpm.FLAG_SIGNED
        del b[-cpm.TRAILER_BYTES:]
    try:
        cpm.decode(bytes(b))
    except cpm.CpDecodeError:
        return False
    return True


class Drive:
    """One RSU (signing) and one CAV (verifying) at 10 Hz on one injected clock; the CAV waits at
    ``EGO`` inside the Wi-Fi range. ``attack(k, drive)`` may hand the CAV datagrams in each frame."""

    def __init__(self, pki, *, signed: bool = True, rsu: str = "rsu-1", numeric: int = 1, loss=None,
                 resume: Resume | None = None, empty: bool = False) -> None:
        staged, signers = pki
        self.clock = Clock()
        certs = A.load_certs(staged.root_cert, list(staged.certs.values()), T0 / S)
        vcfg = A.VerifierConfig(rsu="rsu-1", numeric_id=1, signed=signed, origin_xy=ORIGIN, range_m=RANGE_M,
                                max_bytes=cpm.MAX_OBJECT_MESSAGE_BYTES + cpm.TRAILER_BYTES)
        self.cav = CavLogic(CavConfig(cav_id="cav-1", rsu="rsu-1", ranges={"wifi": 100.0, "mmwave": 50.0},
                                      max_age_s=0.15, frame_origin_xy=ORIGIN, cp_verifier=A.CpVerifier(vcfg, certs)),
                            clock_ns=self.clock, timer_ns=self.clock, perception=NoSensor())
        self.rsu = RsuLogic(RsuConfig(numeric_id=numeric, origin_xy=ORIGIN, lowlatency=True, max_bytes=48_000,
                                      signer=signers[rsu] if signed else None), resume=resume)
        self.cav.on_radio("wifi", True, 1)
        self.loss = loss  # None, or a Generator: each genuine message lost with probability 0.15
        self.empty = empty
        self.sent: list[bytes] = []  # every genuine message, in order
        self.rows: list[tuple[str, dict]] = []
        self.steps: list = []

    def deliver(self, data: bytes, recv_ns: int) -> tuple[str, dict]:
        table, row = self.cav.on_cp(data, recv_ns, 1)
        self.rows.append((table, row))
        return table, row

    def run(self, frames: int, attack=None) -> Drive:
        for k in range(1, frames + 1):
            wall = T0 + k * 100 * MS
            self.clock.ns = wall + 2 * MS
            f = perceived(k, 0 if self.empty else N_CARS)
            s = self.rsu.send(self.rsu.encode(f), self.clock.ns, world_frame=k, run_t=0.1 * k, world_wall_ns=wall)
            self.sent.append(s.data)
            self.clock.ns = wall + 7 * MS  # 5 ms over the link
            if self.loss is None or self.loss.random() >= 0.15:
                self.deliver(s.data, self.clock.ns)
            if attack is not None:
                attack(k, self)
            self.clock.ns = wall + 10 * MS
            out = self.cav.step((*EGO, 0.0, 0.0, True), truth(k), run_t=0.1 * k, wall_ns=wall, k=k)
            self.steps.append(out)
        return self

    # ---- what the tests read
    def rx(self) -> list[dict]:
        return [r for t, r in self.rows if t == "cp_rx"]

    def rejects(self) -> list[dict]:
        return [r for t, r in self.rows if t == "cp_rejects"]

    def driving(self) -> list[tuple]:
        """Per step: cp_state, the fused objects (rounded) and the mode: what the car drove with."""
        return [(dict(o.rows)["cav_state"]["cp_state"], np.round(o.fused.states[:, 3:5], 6).tobytes(), o.mode)
                for o in self.steps]


def assert_driving_unaffected(attacked: Drive, pki, **kw) -> None:
    clean = Drive(pki, **kw).run(len(attacked.steps))
    assert attacked.driving() == clean.driving()
    assert [r["seq"] for r in attacked.rx()] == [r["seq"] for r in clean.rx()]
    assert all(o.fused.n_cp == N_CARS for o in attacked.steps if dict(o.rows)["cav_state"]["cp_state"] == "fresh")


def pdr(d: Drive) -> float:
    return len({r["seq"] for r in d.rx()} & set(range(1, d.rsu.seq + 1))) / d.rsu.seq


# ---------------------------------------------------------------- the attacks

def test_replays_of_genuine_cp_4_s_old_are_refused(pki):
    """Issue 17: 30 of 30 replays of genuine CP 4 s old were fused. Today's main judged freshness by
    its own receipt and checked no sequence, so each replay was a fresh message to it; now each is
    older than the acceptance window (stale) and its number is below the replay window."""
    replays = []

    def attack(k, d):
        if k >= 50 and k < 80:  # frames 10..39 again, 4 s later
            old = d.sent[k - 41]
            assert old_code_accepts(old)
            replays.append(d.deliver(old, d.clock.ns + MS))
        if k == 60:  # and a replay right away, inside the freshness window: the replay window's
            replays.append(d.deliver(d.sent[-1], d.clock.ns + 2 * MS))

    d = Drive(pki).run(90, attack)
    assert len(replays) == 31 and all(t == "cp_rejects" for t, _ in replays)
    assert [r["reason"] for _, r in replays].count("stale") == 30
    assert replays[11][1]["reason"] == "replay"
    assert d.cav.rejects == {"stale": 30, "replay": 1}
    assert_driving_unaffected(d, pki)


def test_another_rsus_cp_and_a_swapped_rsu_id_are_refused(pki):
    """Issue 17: CP with another RSU's id was fused (99 of 100): today's main checked neither rsu_id nor
    origin. Now rsu-2's genuinely signed CP is refused (signed by another RSU's certificate), and so is
    the same message with its header id swapped to rsu-1's (the signature covers the header), an
    attacker's unsigned one with rsu-1's id, and one signed by a key of another root."""
    _, signers = pki
    rsu2 = RsuLogic(RsuConfig(numeric_id=2, origin_xy=ORIGIN, signer=signers["rsu-2"]))
    evil_key, evil_root = A.make_root(T0 / S, 3600.0)
    k_evil = A.new_key()
    evil = A.CpSigner(k_evil, A.issue_rsu_cert(evil_key, evil_root, "rsu-1", 1, k_evil.public_key(), T0 / S, 3600.0))
    got = []

    def attack(k, d):
        other = rsu2.send(rsu2.encode(perceived(k, x=[5.0], y=[5.0])), d.clock.ns, world_frame=k, run_t=0.1 * k,
                          world_wall_ns=d.clock.ns).data
        swapped = bytearray(other)  # rsu-2's message passed off as rsu-1's: header id and signer digest
        swapped[6:8] = (1).to_bytes(2, "little")
        swapped[-72:-64] = signers["rsu-1"].digest
        plain = unsigned(perceived(k, x=[5.0], y=[5.0]), seq=d.rsu.seq + 1000, sent_ns=d.clock.ns)
        forged = bytearray(cpm.encode(cpm.from_perceived(perceived(k, x=[5.0], y=[5.0]), rsu_id=1,
                                                         seq=d.rsu.seq + 2000, origin_xy=ORIGIN), signed=True))
        cpm.stamp(forged, d.clock.ns)
        evil.sign_into(forged)
        for data in (other, bytes(swapped), plain, bytes(forged)):
            assert old_code_accepts(data)
            got.append(d.deliver(data, d.clock.ns + MS)[1]["reason"])

    d = Drive(pki).run(100, attack)
    assert got[0::4] == ["wrong_rsu"] * 100 and got[1::4] == ["signature"] * 100
    assert got[2::4] == ["unsigned"] * 100 and got[3::4] == ["unknown_signer"] * 100
    assert d.cav.rejects == {"wrong_rsu": 100, "signature": 100, "unsigned": 100, "unknown_signer": 100}
    assert_driving_unaffected(d, pki)


def test_a_wall_of_phantom_cars_stamped_in_the_far_future_is_refused(pki):
    """Issue 17: a wall of 30 phantom cars stamped t = 1e9 never went stale on today's main (its fusion
    dropped only frames perceived too long ago), and the local agent drove 33 steps with it. An
    attacker cannot sign it; a faulty RSU that does sign it is refused as implausible, and one with a
    send stamp in the far future as from the future. Fusion alone now drops a frame from the future too."""
    _, signers = pki
    wall = perceived(0, x=np.full(30, -14.0), y=np.linspace(-7.0, 7.0, 30), t=1e9)
    got = []

    def attack(k, d):
        if 20 <= k < 53:  # 33 steps of it
            data = unsigned(wall, seq=d.rsu.seq + 1, sent_ns=d.clock.ns)
            assert old_code_accepts(data)
            got.append(d.deliver(data, d.clock.ns + MS)[1]["reason"])
            signed = bytearray(cpm.encode(cpm.from_perceived(wall, rsu_id=1, seq=d.rsu.seq + 1, origin_xy=ORIGIN),
                                          signed=True))
            cpm.stamp(signed, d.clock.ns)
            signers["rsu-1"].sign_into(signed)  # the RSU's own key: a faulty or captured RSU
            got.append(d.deliver(bytes(signed), d.clock.ns + MS)[1]["reason"])
            cpm.stamp(signed, d.clock.ns + 10**18)  # a send stamp ~30 years ahead, signed again
            signers["rsu-1"].sign_into(signed)
            got.append(d.deliver(bytes(signed), d.clock.ns + MS)[1]["reason"])

    d = Drive(pki).run(60, attack)
    assert got == ["unsigned", "implausible", "future"] * 33
    assert d.cav.rejects == {"unsigned": 33, "implausible": 33, "future": 33}
    assert max(o.fused.n_cp for o in d.steps) == N_CARS  # no phantom among them
    assert_driving_unaffected(d, pki)
    # fusion itself: a frame from the future is dropped, as one from the past is
    from testbed.nodes.fusion import fuse

    msg = cpm.decode(unsigned(wall, seq=1, sent_ns=T0))
    assert len(fuse(np.zeros((0, 9)), [msg], EGO, now=5.0, max_age_s=0.15, origin_xy=ORIGIN)) == 0


def test_an_empty_list_flood_is_refused_and_a_genuine_empty_stream_is_reported_empty(pki):
    """Issue 17: 0-object messages at 200 Hz cut the objects per step from ~10 to 0.4 while cp_fresh
    stayed 100 % on today's main (the newest message, whatever it held, was "fresh"). Now the
    attacker's messages are refused (unsigned: it has no key), the objects per step stay 10 and
    cp_state stays fresh; a genuine RSU that sees nothing is reported as ``empty``, not ``fresh``,
    with the truth it should have seen beside it (truth_in_cp_range)."""
    flood = []

    def attack(k, d):
        if k >= 10:
            for i in range(20):  # 20 per 100 ms: 200 Hz
                data = unsigned(perceived(k, 0), seq=d.rsu.seq + 1 + i, sent_ns=d.clock.ns + i * 5 * MS)
                assert old_code_accepts(data)
                flood.append(d.deliver(data, d.clock.ns + i * 5 * MS + 100)[1]["reason"])

    d = Drive(pki).run(40, attack)
    assert flood == ["unsigned"] * 31 * 20 and d.cav.rejects == {"unsigned": 620}
    states = [dict(o.rows)["cav_state"] for o in d.steps]
    assert all(s["cp_state"] == "fresh" and s["n_cp"] == N_CARS for s in states)
    assert_driving_unaffected(d, pki)
    empty = Drive(pki, empty=True).run(10)
    es = [dict(o.rows)["cav_state"] for o in empty.steps]
    assert all(s["cp_state"] == "empty" and s["cp_fresh"] and s["truth_in_cp_range"] == N_CARS for s in es)


def test_thousands_of_bit_flips_of_valid_signed_messages_are_all_refused(pki):
    """Issue 17: 1,685 of 4,000 bit-flipped valid messages were fused on today's main (the decoder
    checks bounds, not integrity). 4,000 seeded mutations (1 to 3 flipped bits anywhere, in header,
    objects or trailer) of genuine signed messages: every one refused, none accepted."""
    rng = np.random.default_rng(17)
    d = Drive(pki).run(5)
    base = d.sent[-5:]
    recv = d.clock.ns
    reasons = []
    old_accepted = 0
    t0 = time.perf_counter()
    for i in range(4000):
        b = bytearray(base[i % len(base)])
        for pos in rng.choice(len(b) * 8, size=int(rng.integers(1, 4)), replace=False):
            b[pos // 8] ^= 1 << (pos % 8)
        old_accepted += old_code_accepts(bytes(b))
        table, row = d.deliver(bytes(b), recv)
        reasons.append(row["reason"] if table == "cp_rejects" else "ACCEPTED")
    elapsed = time.perf_counter() - t0
    assert "ACCEPTED" not in reasons and len(reasons) == 4000
    # a flip the decoder sees (a bound, a length, the magic) is named by it; the rest only the signature catches
    assert set(reasons) <= set(A.REJECT_REASONS) and reasons.count("signature") > 2500
    assert old_accepted > 1000  # most flips keep a message that today's decoder took
    assert sum(d.cav.rejects.values()) == 4000 and len(d.rx()) == 5
    assert elapsed < 10.0, f"{elapsed:.1f} s for 4,000 mutated messages"


def test_forged_sequence_numbers_do_not_raise_the_pdr(pki):
    """Issue 17: forged sequence numbers raised the reported PDR from a genuine 85.1 % to 99.9 % on
    today's main (every decoded message's seq counted as received). Here 15 % of the genuine
    messages are lost on the link; the attacker sends a message with each lost number at once:
    refused, and the PDR over the accepted messages is the genuine one."""
    lost = []

    def attack(k, d):
        if not d.rows or d.rows[-1][1].get("seq") != d.rsu.seq:  # this frame's message was lost
            data = unsigned(perceived(k), seq=d.rsu.seq, sent_ns=d.clock.ns)
            assert old_code_accepts(data)
            lost.append(d.deliver(data, d.clock.ns + MS)[1]["reason"])

    d = Drive(pki, loss=np.random.default_rng(5)).run(300, attack)
    clean = Drive(pki, loss=np.random.default_rng(5)).run(300)
    assert len(lost) > 20 and set(lost) == {"unsigned"}
    assert pdr(d) == pdr(clean) < 0.9
    assert_driving_unaffected(d, pki, loss=np.random.default_rng(5))


def test_hostile_rows_cannot_enter_cp_rx_and_the_latency_p50_stays_genuine(pki):
    """Issue 17: hostile rows in cp_rx made the summary report a CP latency p50 of 3,386 ms (today's main
    wrote a cp_rx row for every message that decoded, with the send stamp it claimed). Messages
    claiming a send stamp 3.4 s old, from an attacker (unsigned) and replayed genuine ones, make no
    cp_rx row: the latency p50 over cp_rx is the genuine 5 ms."""

    def attack(k, d):
        for i in range(3):
            data = unsigned(perceived(k), seq=d.rsu.seq + 5000 + 3 * k + i, sent_ns=d.clock.ns - 3386 * MS)
            assert old_code_accepts(data)
            d.deliver(data, d.clock.ns)
        if k > 34:
            d.deliver(d.sent[k - 35], d.clock.ns)  # genuine, 3.4 s late

    d = Drive(pki).run(100, attack)
    lat = np.array([r["latency_ms"] for r in d.rx()])
    assert len(lat) == 100 and np.median(lat) == pytest.approx(5.0) and lat.max() == pytest.approx(5.0)
    assert d.cav.rejects == {"unsigned": 300, "stale": 66}
    assert_driving_unaffected(d, pki)


def test_a_restarted_rsu_continues_its_sequence_and_is_accepted(pki):
    """rsu_logic.Resume carries the RSU's last sequence number across its re-execution: the CAV's replay
    window accepts the numbers that follow. A restart that began at 1 again would be refused as replays
    (which is why Resume carries it)."""
    d = Drive(pki).run(20)
    again = RsuLogic(RsuConfig(numeric_id=1, origin_xy=ORIGIN, signer=pki[1]["rsu-1"]),
                     resume=Resume(seq=d.rsu.seq))
    fresh_start = RsuLogic(RsuConfig(numeric_id=1, origin_xy=ORIGIN, signer=pki[1]["rsu-1"]))
    for k in range(21, 26):
        d.clock.ns = T0 + k * 100 * MS
        s = again.send(again.encode(perceived(k)), d.clock.ns, world_frame=k, run_t=0.1 * k,
                       world_wall_ns=d.clock.ns)
        assert d.deliver(s.data, d.clock.ns + 5 * MS)[0] == "cp_rx"
        s = fresh_start.send(fresh_start.encode(perceived(k)), d.clock.ns, world_frame=k, run_t=0.1 * k,
                             world_wall_ns=d.clock.ns)
        assert d.deliver(s.data, d.clock.ns + 5 * MS)[1]["reason"] == "replay"
    assert [r["seq"] for r in d.rx()][-5:] == [21, 22, 23, 24, 25]


def test_plain_cp_keeps_the_checks_that_need_no_signature(pki):
    """``security.cp: plain`` (the side-by-side measurement) drops only the signature: a replay, a
    frame from the future and another RSU's header id are still refused; an attacker's fresh message
    with a new number is accepted there (which is what signing is for)."""
    d = Drive(pki, signed=False).run(10)
    now = d.clock.ns
    assert d.deliver(d.sent[-1], now)[1]["reason"] == "replay"
    assert d.deliver(unsigned(perceived(10), seq=900, sent_ns=now + S), now)[1]["reason"] == "future"
    assert d.deliver(unsigned(perceived(10), seq=901, sent_ns=now, rsu_id=2), now)[1]["reason"] == "wrong_rsu"
    assert d.deliver(unsigned(perceived(10), seq=902, sent_ns=now), now)[0] == "cp_rx"


def test_rows_in_cp_rx_that_no_rsu_message_explains_are_left_out_of_every_cp_kpi(tmp_path):
    """The table level, behind the CAV's checks (a run with ``security.cp: plain``, or rows written by
    anything but the CAV's verifier): today's main measured every cp_rx row, so rows claiming sent
    numbers with stamps 3.386 s old made the latency p50 3,386 ms, and rows with numbers the RSU
    sent but the CAV never got raised the PDR. ``runs.measure`` now keeps only rows whose seq and
    send stamp are a cp_tx row of the CAV's RSU: the KPIs are those of the genuine rows."""
    from testbed.runs.measure import measure
    from testbed.runs.reader import open_run
    from tests.runs.test_measure import SEC, build_run, rx
    from tests.runs.test_measure import T0 as RUN_T0

    genuine = [rx(s, RUN_T0 + s * SEC // 10, 5.0) for s in range(20, 40) if s % 5]  # 16 of 20 in range
    hostile = [rx(s, RUN_T0 + s * SEC // 10 - 3386 * MS, 3391.0) for s in range(20, 40)]  # stamps made up
    hostile += [rx(s, RUN_T0 + s * SEC // 10 + 1, 5.0) for s in range(20, 40) if not s % 5]  # the lost ones, forged
    clean = measure(open_run(build_run(tmp_path / "clean", cp_rx=genuine)))
    attacked = measure(open_run(build_run(tmp_path / "attacked", cp_rx=genuine + hostile)))
    assert attacked.cavs["cav-1"].unmatched_rx == len(hostile) == 24 and clean.cavs["cav-1"].unmatched_rx == 0
    assert attacked.pdr == clean.pdr == 16 / 20
    assert np.median(attacked.cp_latency_ms) == np.median(clean.cp_latency_ms) == 5.0
    assert attacked.kpis()["cp.latency_ms"].stats() == clean.kpis()["cp.latency_ms"].stats()
    assert "24 cp_rx rows no RSU message explains, left out" in attacked.kpis()["cp.latency_ms"].note
