"""The world's ego vehicle (add / move / remove), its absence from the frames, and snapshots."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from testbed.twin.frame import CATEGORY_CODE
from testbed.twin.world import SumoWorld, WorldError

L, W = 4.5, 1.8


def frames_equal(a, b) -> bool:
    return a.sumo_id == b.sumo_id and all(np.array_equal(getattr(a, k), getattr(b, k)) for k in
                                          ("category", "length", "width", "x", "y", "yaw", "v", "v_lon", "v_lat",
                                           "true_direction", "parked"))


def sumo_children() -> list[int]:
    """Processes below this one that run sumo (traci starts one per world, through a wrapper)."""
    parent, command = {}, {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            command[int(pid)] = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[:2]
        except OSError:
            continue
        parent[int(pid)] = int(stat.rsplit(")", 1)[1].split()[1])

    def below_me(pid: int) -> bool:
        while pid in parent and pid > 1:
            pid = parent[pid]
            if pid == os.getpid():
                return True
        return False

    return [pid for pid, cmd in command.items()
            if below_me(pid) and any(os.path.basename(c) == b"sumo" for c in cmd)]


def lane_offset(w: SumoWorld) -> float:
    """How far the road lane's centre lies from the centreline at #1 (the 3.5 m lane: 1.75 m): an
    eastbound lane this far north of it, a northbound one this far west; negative (south, east) in
    right-hand traffic."""
    return 1.75 if w.profile.traffic_side == "left" else -1.75


def front_bumper_net(w: SumoWorld, x: float, y: float, yaw: float) -> tuple[float, float]:
    rx, ry = w.intersection.rsu_xy
    return x + rx + 0.5 * L * math.cos(yaw), y + ry + 0.5 * L * math.sin(yaw)


def test_ego_goes_where_asked_and_is_left_out_of_the_frame():
    with SumoWorld(1, "middle", seed=2) as w:
        rx, ry = w.intersection.rsu_xy
        for _ in range(20):
            w.step()
        assert w.ego_id is None and w.ego_pose() is None
        w.add_ego(["S2C", "C2E"], depart_pos_m=20.0, length_m=L, width_m=W)
        # the S2C lane's centre is x = -1.75 (network; +1.75 in right-hand traffic); drive north, then
        # turn right and leave the road
        sx = -lane_offset(w)
        poses = [(sx - rx, -50.0 + 0.5 * k - ry, math.pi / 2) for k in range(30)]
        poses += [(sx - rx + 0.3 * k, -35.0 - ry, math.pi / 2 - 0.05 * k) for k in range(10)]
        poses += [(30.0 - rx, 30.0 - ry, -2.5)]  # off-road (keepRoute=2)
        api = w._api
        for k, (x, y, yaw) in enumerate(poses):
            w.move_ego(x, y, yaw)
            gt = w.step()
            assert "ego" not in gt.sumo_id
            px, py = api.vehicle.getPosition("ego")
            fx, fy = front_bumper_net(w, x, y, yaw)
            assert (px, py) == pytest.approx((fx, fy), abs=1e-6)
            assert api.vehicle.getAngle("ego") == pytest.approx((90.0 - math.degrees(yaw)) % 360.0, abs=1e-6)
            ex, ey, eyaw, _ = w.ego_pose()
            assert (ex, ey) == pytest.approx((x, y), abs=1e-6)
            assert math.cos(eyaw - yaw) == pytest.approx(1.0, abs=1e-9)
            if 1 <= k < 30:  # on the lane SUMO derives the speed from the distance moved: 0.5 m per 0.1 s
                assert w.ego_pose()[3] == pytest.approx(5.0, abs=1e-6)
            # the frame holds every other object SUMO simulates, and only those
            others = set(api.vehicle.getIDList()) | set(api.person.getIDList())
            assert set(gt.sumo_id) == others - {"ego"}
        assert api.vehicletype.getLength(api.vehicle.getTypeID("ego")) == L
        with pytest.raises(WorldError, match="already has an ego"):
            w.add_ego(["S2C", "C2E"])
        w.remove_ego()
        w.step()
        assert "ego" not in api.vehicle.getIDList() and w.ego_id is None
        w.remove_ego()  # twice is fine
        with pytest.raises(WorldError, match="no ego"):
            w.move_ego(0.0, 0.0, 0.0)
        # a second ego after the first
        w.add_ego(["W2C", "C2E"], depart_pos_m=10.0, ego_id="ego2")
        w.move_ego(-55.0 - rx, lane_offset(w) - ry, 0.0)
        assert "ego2" not in w.step().sumo_id and w.ego_pose()[0] == pytest.approx(-55.0 - rx)


def test_snapshot_option_leaves_the_frames_unchanged():
    runs = []
    for snapshots in (False, True):
        with SumoWorld(1, "middle", seed=4, snapshots=snapshots, end_s=40.0) as w:
            runs.append([w.step() for _ in range(300)])
    assert all(frames_equal(a, b) for a, b in zip(*runs))


def _clear_spot(w: SumoWorld, x: float, y: float, radius: float, steps: int = 3000) -> None:
    for _ in range(steps):
        gt = w.step()
        if not np.any(np.hypot(gt.x - x, gt.y - y) < radius):
            return
    raise AssertionError("the spot never cleared")


def test_humans_brake_behind_a_standing_ego():
    with SumoWorld(1, "high", seed=3) as w:
        rx, ry = w.intersection.rsu_xy
        # centre on W2C (eastbound, the priority road), 17.5 m before the junction
        x, y = -25.0 - rx, lane_offset(w) - ry
        _clear_spot(w, x, y, 15.0)
        w.add_ego(["W2C", "C2E"], depart_pos_m=40.0)
        seen_moving, stopped_behind, overlaps = set(), set(), set()
        for _ in range(300):
            w.move_ego(x, y, 0.0)
            gt = w.step()
            lane = (np.abs(gt.y - y) < 1.0) & (gt.x < x) & (gt.category != CATEGORY_CODE["pedestrian"])
            gap = (x - 0.5 * L) - (gt.x + 0.5 * gt.length)  # ego's rear to the follower's front, m
            for i in np.flatnonzero(lane):
                sid = gt.sumo_id[i]
                if gap[i] < 0:
                    overlaps.add(sid)
                if gt.v[i] > 2.0 and gap[i] > 10.0:
                    seen_moving.add(sid)
                if gt.v[i] < 0.1 and 0.0 <= gap[i] < 6.0 and sid in seen_moving:
                    stopped_behind.add(sid)
        assert stopped_behind, "no human driver stopped behind the ego"
        assert not overlaps
        assert not w.ego_collisions()


def test_crossing_traffic_stops_for_an_ego_inside_the_junction():
    with SumoWorld(1, "high", seed=4) as w:
        rx, ry = w.intersection.rsu_xy
        x, y = -lane_offset(w) - rx, 0.0 - ry  # on S2C's straight path, in the middle of the junction, heading north
        _clear_spot(w, x, y, 6.0)
        w.add_ego(["S2C", "C2N"], depart_pos_m=0.0)
        stopped = set()
        for _ in range(150):  # 15 s (< the 20 s after which SUMO's drivers ignore a junction blocker)
            w.move_ego(x, y, math.pi / 2)
            gt = w.step()
            d = np.hypot(gt.x - x, gt.y - y)
            towards = np.cos(np.arctan2(y - gt.y, x - gt.x) - gt.yaw) > 0.7
            car = gt.category <= CATEGORY_CODE["motorcycle"]
            stopped |= {gt.sumo_id[i] for i in np.flatnonzero((d < 10.0) & (gt.v < 0.1) & towards & car)}
        assert stopped, "no vehicle waited for the ego in the junction"


def test_save_and_load_state_continue_the_run():
    with SumoWorld(1, "middle", seed=3, snapshots=True) as w:
        for _ in range(50):
            w.step()
        snap = w.save_state(w.run_dir / "s.state.xml")
        assert snap.frame == 50 and snap.sumo_time_s == pytest.approx(w.warmup_s + 5.0)
        straight_on = [w.step() for _ in range(200)]
        w.add_ego(["S2C", "C2E"], depart_pos_m=5.0)
        w.step()
        with pytest.raises(WorldError, match="remove the ego"):
            w.save_state(w.run_dir / "t.state.xml")
        reloaded = []
        for _ in range(2):
            w.load_state(snap)
            assert w.ego_id is None
            reloaded.append([w.step() for _ in range(200)])
        # every load gives exactly the same frames ...
        assert all(frames_equal(a, b) for a, b in zip(*reloaded))
        # ... which continue the saved run closely for the first second (then it is another sample of
        # the demand: a car's dawdling draws after the load differ, veh.7 here is 0.55 m off after 1.1 s)
        for a, b in zip(straight_on[:10], reloaded[0][:10]):
            assert a.t == b.t and a.frame == b.frame and a.sumo_id == b.sumo_id
            assert np.allclose(a.x, b.x, atol=0.5) and np.allclose(a.y, b.y, atol=0.5)
        assert sum(len(f) for f in straight_on) > 500
        # an ego after a load
        w.load_state(snap)
        w.add_ego(["S2C", "C2E"], depart_pos_m=5.0)
        w.move_ego(-lane_offset(w) - 9.0, -60.0 - 9.0, math.pi / 2)
        assert "ego" not in w.step().sumo_id and w.ego_pose() is not None
        # fast-forward gives the frames stepping gives
        w.remove_ego()
        w.load_state(snap)
        w.advance(10.0)
        after_skip = [w.step() for _ in range(20)]
        assert all(frames_equal(a, b) for a, b in zip(reloaded[0][100:120], after_skip))
        with pytest.raises(WorldError, match="does not exist"):
            w.load_state(type(snap)(w.run_dir / "missing.xml", 0.0, 0))
    with SumoWorld(1, "low", seed=0, end_s=5.0) as w:
        with pytest.raises(WorldError, match="snapshots=True"):
            w.save_state(w.run_dir / "x.xml")


def _saved_and_loaded(seed: int) -> list:
    with SumoWorld(1, "middle", seed=seed, snapshots=True) as w:
        for _ in range(30):
            w.step()
        w.load_state(w.save_state(w.run_dir / "s.state.xml"))
        return [w.step() for _ in range(150)]


def test_state_files_do_not_depend_on_what_ran_before_in_the_process():
    first = _saved_and_loaded(3)
    with SumoWorld(1, "high", seed=9) as other:  # another run draws SUMO's random numbers meanwhile
        for _ in range(300):
            other.step()
    again = _saved_and_loaded(3)
    assert all(frames_equal(a, b) for a, b in zip(first, again))


def test_traci_backend_ego_and_snapshots_leave_no_process():
    with SumoWorld(1, "low", seed=1, backend="traci", snapshots=True) as w:
        rx, ry = w.intersection.rsu_xy
        w.step()
        snap = w.save_state(w.run_dir / "s.state.xml")
        first = [w.step() for _ in range(30)]
        w.load_state(snap)
        again = [w.step() for _ in range(30)]
        assert [f.sumo_id for f in first] == [f.sumo_id for f in again]
        w.add_ego(["S2C", "C2E"], depart_pos_m=5.0)
        w.move_ego(-lane_offset(w) - rx, -60.0 - ry, math.pi / 2)
        assert "ego" not in w.step().sumo_id
        assert w.ego_pose()[:2] == pytest.approx((-lane_offset(w) - rx, -60.0 - ry), abs=1e-6)
        run_dir = w.run_dir
        assert sumo_children()
    assert not sumo_children() and not run_dir.exists()
