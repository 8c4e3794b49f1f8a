"""The CAV's decisions as a pure state machine, on a fake clock: fusion frame, range, mode, CP watchdog."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from testbed.nodes import cp_message as cpm
from testbed.nodes.cav_logic import DEAD_REOPEN_S, REARM_S, RESUBSCRIBE_S, SILENCE_S, CavConfig, CavLogic, radio_wants
from testbed.twin.frame import CATEGORY_CODE, GroundTruthFrame, PerceivedFrame

S = 1_000_000_000  # ns per s
ORIGIN = (9.0, 9.0)  # intersection 1's RSU in the map frame


class Clock:
    #: the clock of the test running now: what cp_bytes stamps by default (the RSU's clock is the CAV's)
    current: Clock | None = None

    def __init__(self, t_s: float = 100.0) -> None:
        self.ns = int(t_s * S)
        Clock.current = self

    def __call__(self) -> int:
        return self.ns

    def advance(self, s: float) -> int:
        self.ns += int(round(s * S))
        return self.ns


class NoSensor:
    """An onboard sensor that sees nothing: every fused object is CP's."""

    def perceive(self, gt, ego_xy) -> PerceivedFrame:
        e = np.zeros(0)
        return PerceivedFrame(t=gt.t, frame=gt.frame, rsu_id="cav", track_id=np.zeros(0, np.int64),
                              category=np.zeros(0, np.int8), length=e, width=e, x=e, y=e, yaw=e, v=e, v_lon=e,
                              v_lat=e)


class Planner:
    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def control(self, ego, objects, dt=0.1):
        self.seen.append(objects)
        return 5.0, 0.01


class Driver:
    def control(self, ego, objects):
        return 4.0, -0.02


def gt_frame(objs: dict[str, tuple[float, float]], t: float = 10.0, k: int = 100) -> GroundTruthFrame:
    n = len(objs)
    z = np.zeros(n)
    return GroundTruthFrame(t=t, frame=k, sumo_id=list(objs), category=np.full(n, CATEGORY_CODE["car"], np.int8),
                            length=z + 4.5, width=z + 1.8, x=np.array([p[0] for p in objs.values()]),
                            y=np.array([p[1] for p in objs.values()]), yaw=z, v=z, v_lon=z, v_lat=z)


_SEQ = itertools.count(1)


def cp_bytes(objs: dict[str, tuple[float, float]], *, origin=ORIGIN, t: float = 10.0, seq: int | None = None,
             rsu_id: int = 1, sent_ns: int | None = None) -> bytes:
    """What the RSU sends: its tracks in its own frame, its map origin in the header, generated now
    (``Clock.current``) with the next sequence number unless told otherwise."""
    seq = next(_SEQ) if seq is None else seq
    sent_ns = Clock.current() if sent_ns is None else sent_ns
    n = len(objs)
    z = np.zeros(n)
    pf = PerceivedFrame(t=t, frame=int(t * 10), rsu_id="rsu", track_id=np.arange(n, dtype=np.int64),
                        category=np.full(n, CATEGORY_CODE["car"], np.int8), length=z + 4.5, width=z + 1.8,
                        x=np.array([p[0] for p in objs.values()]), y=np.array([p[1] for p in objs.values()]),
                        yaw=z, v=z, v_lon=z, v_lat=z)
    buf = cpm.encode(cpm.from_perceived(pf, rsu_id=rsu_id, seq=seq, origin_xy=origin))
    cpm.stamp(buf, sent_ns)
    return bytes(buf)


def logic(clock: Clock, *, agent: str = "auto", planner=None, closed_loop: bool = False,
          ranges=None) -> CavLogic:
    cfg = CavConfig(cav_id="cav-1", rsu="rsu-1", ranges=ranges or {"wifi": 30.0, "mmwave": 20.0}, max_age_s=0.15,
                    frame_origin_xy=ORIGIN, agent=agent)
    return CavLogic(cfg, clock_ns=clock, timer_ns=clock, perception=NoSensor(), planner=planner,
                    closed_loop=closed_loop)


# ---------------------------------------------------------------- defect 1: CP fused in the CAV's frame

def test_cp_objects_land_on_the_ground_truth_and_the_ego_is_not_duplicated():
    clock = Clock()
    cav = logic(clock)
    ego = (-12.0, 3.0)
    world = {"cav-1": ego, "a": (5.0, -2.0), "b": (-20.0, 8.0), "c": (14.0, 14.0)}
    cav.on_radio("wifi", True, 1)
    # the RSU sees every object, the ego included, in its own frame (which is the CAV's frame)
    table, row = cav.on_cp(cp_bytes(world), clock(), 1)
    assert table == "cp_rx"
    out = cav.step((*ego, 0.0, 5.0, True), gt_frame(world), run_t=1.0, wall_ns=clock(), k=10)
    fused = out.fused.states[:, 3:5]
    others = np.array([world[k] for k in ("a", "b", "c")])
    # every fused object is one of the others, where it is (0 noise, 0 speed: exactly)
    assert len(fused) == 3
    np.testing.assert_allclose(np.sort(fused, axis=0), np.sort(others, axis=0), atol=1e-6)
    assert out.fused.n_ego_dropped == 1
    assert np.hypot(*(fused - ego).T).min() > 2.0  # no phantom of the ego
    rows = [r for t, r in out.rows if t == "cp_fused"]
    assert len(rows) == 3 and all(r["gt_error_m"] < 1e-6 and r["source"] == "cp" for r in rows)
    assert {r["gt_nearest"] for r in rows} == {"a", "b", "c"}


def test_cp_of_another_rsu_is_moved_from_its_frame_into_the_cavs():
    clock = Clock()
    cav = logic(clock)
    cav.on_radio("wifi", True, 1)
    # an RSU at map (39, 9) reports an object at (-30, 0) of its frame: map (9, 9), the CAV frame's (0, 0)
    cav.on_cp(cp_bytes({"x": (-30.0, 0.0)}, origin=(39.0, 9.0), rsu_id=2), clock(), 1)
    out = cav.step((-20.0, 0.0, 0.0, 5.0, True), gt_frame({"x": (0.0, 0.0)}), 1.0, clock())
    np.testing.assert_allclose(out.fused.states[:, 3:5], [[0.0, 0.0]], atol=1e-6)


# ---------------------------------------------------------------- range, download, freshness, mode

def test_radios_follow_their_own_links_and_the_download_starts_once_on_entering_v2i_range():
    clock = Clock()
    cav = logic(clock, ranges={"wifi": 30.0, "mmwave": 20.0})
    gt = gt_frame({})
    far = cav.step((40.0, 0.0, 0.0, 5.0, True), gt, 0.0, clock())
    assert far.radios == {"wifi": False, "wifi_tcp": False, "mmwave": False, "cellular": True}
    assert not far.start_download and not cav.in_v2i_range
    wifi = cav.step((25.0, 0.0, 0.0, 5.0, True), gt, 0.1, clock())
    assert wifi.radios == {"wifi": True, "wifi_tcp": True, "mmwave": False, "cellular": True}
    assert wifi.start_download and cav.in_range and cav.entered_ns == clock()
    mm = cav.step((15.0, 0.0, 0.0, 5.0, True), gt, 0.2, clock())
    assert mm.radios["mmwave"] and not mm.start_download  # once
    # a link without a range is always in range; the mmWave radio follows mmWave's own range
    assert radio_wants(1e6, {"wifi": None, "mmwave": 50.0})["wifi"]
    assert radio_wants(40.0, {"wifi": 30.0, "mmwave": 50.0}) == {"wifi": False, "wifi_tcp": False, "mmwave": True}


def test_agent_none_never_downloads():
    clock = Clock()
    cav = logic(clock, agent="none")
    out = cav.step((10.0, 0.0, 0.0, 5.0, True), gt_frame({}), 0.0, clock())
    assert not out.start_download and any("agent: none" in line for line in out.log)


def test_local_mode_needs_the_local_range_an_agent_and_fresh_cp():
    clock = Clock()
    planner = Planner()
    cav = logic(clock, planner=planner, closed_loop=True)
    cav.on_radio("wifi", True, 1)
    gt = gt_frame({"a": (5.0, 5.0)})
    pose = (10.0, 0.0, 0.0, 5.0, True)
    cav.on_cp(cp_bytes({"a": (5.0, 5.0)}), clock(), 1)
    assert cav.step(pose, gt, 0.0, clock()).mode == "conventional"  # no agent yet
    cav.on_agent(Driver(), clock())
    clock.advance(0.1)
    out = cav.step(pose, gt, 0.1, clock() - 2_000_000, k=7)
    assert out.mode == "local" and out.control.message() == {"frame": 7, "v_r": 4.0, "delta": -0.02,
                                                             "mode": "local", "sent_ns": clock()}
    state = dict(out.rows)["cav_state"]
    assert state["cp_fresh"] and state["cp_age_ms"] == pytest.approx(100.0) and state["inference_ms"] == 0.0
    assert state["control_latency_ms"] == pytest.approx(2.0)
    clock.advance(0.07)  # generated 170 ms ago: stale, over max_age_s + skew = 0.15 + 0.01 s
    out = cav.step(pose, gt, 0.2, clock())
    assert out.mode == "conventional" and not dict(out.rows)["cav_state"]["cp_fresh"]
    assert out.control.v_r == 5.0 and len(planner.seen[-1]) == 0  # stale CP is not fused
    cav.on_cp(cp_bytes({"a": (5.0, 5.0)}, seq=2), clock(), 1)
    assert cav.step((16.0, 0.0, 0.0, 5.0, True), gt, 0.3, clock()).mode == "conventional"  # outside 15 m


def test_cp_rows_and_rejects():
    clock = Clock()
    cav = logic(clock)
    cav.step((3.0, 4.0, 0.0, 5.0, True), gt_frame({}), 0.0, clock())
    table, row = cav.on_cp(cp_bytes({"a": (1.0, 1.0)}, seq=9, sent_ns=clock() - 7_000_000), clock(), 1)
    assert table == "cp_rx" and row["seq"] == 9 and row["latency_ms"] == pytest.approx(7.0)
    assert row["objects"] == 1 and row["distance_m"] == pytest.approx(5.0)
    table, row = cav.on_cp(b"LDCP" + bytes(10), clock(), 1)
    assert table == "cp_rejects" and row["reason"] in cpm.DECODE_REASONS
    assert cav.cp_direct_row(b"junk", clock()) is None


def test_an_accepted_message_says_how_long_the_cavs_checks_took():
    """The latency ends at the receipt; the checks come after it, before the message is used, so each
    ``cp_rx`` row carries their time (the timer is read before and after the verifier)."""
    clock = Clock()
    cav = logic(clock)
    cav.step((3.0, 4.0, 0.0, 5.0, True), gt_frame({}), 0.0, clock())
    ticks = iter([1_000_000, 1_250_000])
    cav.timer_ns = lambda: next(ticks)
    table, row = cav.on_cp(cp_bytes({"a": (1.0, 1.0)}, seq=3, sent_ns=clock() - 7_000_000), clock(), 1)
    assert table == "cp_rx" and row["check_ms"] == pytest.approx(0.25)
    assert row["latency_ms"] == pytest.approx(7.0)  # not moved by the checks


# ---------------------------------------------------------------- the CP watchdog

def in_range_steps(cav: CavLogic, clock: Clock, seconds: float, *, cp_every: int = 0, gen=None) -> list:
    """Steps at 10 Hz inside the Wi-Fi range; a CP receipt every ``cp_every`` steps (0: none)."""
    outs = []
    for i in range(int(round(seconds * 10))):
        clock.advance(0.1)
        if cp_every and i % cp_every == 0:
            cav.on_cp(cp_bytes({}), clock(), gen if gen is not None else cav.wifi_gen)
        outs.append(cav.step((10.0, 0.0, 0.0, 5.0, True), gt_frame({}), 0.0, clock()))
    return outs


def test_a_session_that_never_hears_cp_is_reopened_with_a_doubling_wait():
    clock = Clock()
    cav = logic(clock)
    cav.on_radio("wifi", True, 1)
    t_open = clock()
    outs = in_range_steps(cav, clock, 0.5)
    first = next(i for i, o in enumerate(outs) if o.resubscribe)
    assert (first + 1) * 0.1 == pytest.approx(0.4)  # the first step at or past 0.35 s
    assert sum(o.resubscribe for o in outs) == 1 and cav.resubscribes == 1
    assert (clock() - t_open) / S >= RESUBSCRIBE_S
    # the adapter re-opened it; the next session waits twice as long before it is given up
    cav.on_radio("wifi", False, 1)
    cav.on_radio("wifi", True, 2)
    outs = in_range_steps(cav, clock, 1.0)
    first = next(i for i, o in enumerate(outs) if o.resubscribe)
    assert (first + 1) * 0.1 == pytest.approx(0.7)
    # CP arrives on the third session: no more re-subscriptions
    cav.on_radio("wifi", True, 3)
    assert not any(o.resubscribe for o in in_range_steps(cav, clock, 5.0, cp_every=1))


def test_a_short_gap_after_cp_flowed_does_not_reopen_but_a_long_one_does():
    clock = Clock()
    cav = logic(clock)
    cav.on_radio("wifi", True, 1)
    in_range_steps(cav, clock, 1.0, cp_every=1)
    gap = in_range_steps(cav, clock, SILENCE_S - 0.2)  # a loss burst, or the CAV itself frozen a moment
    assert not any(o.resubscribe for o in gap)
    assert any(o.resubscribe for o in in_range_steps(cav, clock, 0.3))


def test_out_of_range_or_closed_the_watchdog_is_quiet():
    clock = Clock()
    cav = logic(clock)
    cav.on_radio("wifi", True, 1)
    for _ in range(30):
        clock.advance(0.1)
        assert not cav.step((40.0, 0.0, 0.0, 5.0, True), gt_frame({}), 0.0, clock()).resubscribe
    cav.on_radio("wifi", False, 1)
    assert not any(o.resubscribe for o in in_range_steps(cav, clock, 3.0))


def test_after_the_rsu_is_frozen_and_resumes_cp_comes_back():
    """Defect 8: CP flowed, the RSU was SIGSTOPped for 2 s (its sessions' 1 s lease ran out: the
    CAV's session is deaf from then on and its liveliness watch saw the token go), then SIGCONT.
    The CAV used to wait for good: it re-subscribed only when nothing had come since subscribing."""
    clock = Clock()
    cav = logic(clock)
    rsu = {"running": True, "session_ok": 1}  # the session generation that still hears the RSU

    def open_session(gen: int) -> None:
        cav.on_radio("wifi", False, gen - 1)
        cav.on_radio("wifi", True, gen)
        if rsu["running"]:  # a fresh liveliness subscriber with history reports the token at once
            rsu["session_ok"] = gen
            cav.on_alive(True, gen)

    open_session(1)
    t_resume = None
    resumed_at = None
    for i in range(120):  # 12 s at 10 Hz
        t = i * 0.1
        clock.advance(0.1)
        if t == pytest.approx(3.0):
            rsu["running"] = False
        if t == pytest.approx(4.0):
            cav.on_alive(False, cav.wifi_gen)  # the lease expired: the token is gone
            rsu["session_ok"] = 0  # the old session's transport is dead
        if t == pytest.approx(5.0):
            rsu["running"], t_resume = True, t
        if rsu["running"] and rsu["session_ok"] == cav.wifi_gen:
            cav.on_cp(cp_bytes({}, seq=i), clock(), cav.wifi_gen)
            if t_resume is not None and resumed_at is None:
                resumed_at = t
        out = cav.step((10.0, 0.0, 0.0, 5.0, True), gt_frame({}), t, clock())
        if out.rearm_liveliness and rsu["running"]:
            cav.on_alive(True, cav.wifi_gen)  # the token is there again: the re-armed watch reports it
        if out.resubscribe:
            open_session(cav.wifi_gen + 1)
    assert resumed_at is not None, "CP never came back after the RSU resumed"
    assert resumed_at - t_resume <= DEAD_REOPEN_S + RESUBSCRIBE_S + 0.2
    assert cav.rearms >= 1 and cav.resubscribes >= 1
    assert cav.rsu_alive


def test_while_the_rsu_is_gone_the_watch_is_rearmed_and_the_session_reopened_slowly():
    clock = Clock()
    cav = logic(clock)
    cav.on_radio("wifi", True, 1)
    in_range_steps(cav, clock, 0.5, cp_every=1)
    cav.on_alive(False, 1)
    outs = in_range_steps(cav, clock, 4.0)
    rearm_t = [round((i + 1) * 0.1, 1) for i, o in enumerate(outs) if o.rearm_liveliness]
    reopen_t = [round((i + 1) * 0.1, 1) for i, o in enumerate(outs) if o.resubscribe]
    assert rearm_t[:3] == [REARM_S, 2 * REARM_S, 3 * REARM_S]
    assert reopen_t == [DEAD_REOPEN_S]  # then it waits for the fresh session


def test_events_of_an_older_session_are_ignored():
    clock = Clock()
    cav = logic(clock)
    cav.on_radio("wifi", True, 2)
    assert cav.on_alive(False, 1) is None and cav.rsu_alive  # the old session's liveliness going away
    cav.on_radio("wifi", False, 1)
    assert cav.radio_open["wifi"]
    assert cav.on_alive(False, 2) == "RSU rsu-1 liveliness: gone" and not cav.rsu_alive
    with pytest.raises(ValueError, match="unknown radio"):
        cav.on_radio("lte", True)
