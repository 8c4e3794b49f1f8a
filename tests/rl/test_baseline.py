"""Conventional planner (pure pursuit + stop-and-wait) driving the bicycle model on the default routes."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from testbed.rl.baseline import V_MAX_MPS, ConventionalPlanner, PlannerConfig
from testbed.rl.kinematics import BicycleState, KinematicBicycle, state_vector
from testbed.rl.lanes import LaneMap, Route, default_route
from testbed.rl.planner_rules import STOP_STATES
from testbed.twin.frame import CATEGORY_CODE

DT_S = 0.1
NO_OBJECTS = np.zeros((0, 9))


def obj(category: str, x: float, y: float, yaw: float = 0.0, v: float = 0.0, length: float = 4.5,
        width: float = 1.8) -> np.ndarray:
    return np.array([CATEGORY_CODE[category], length, width, x, y, yaw, abs(v), v, 0.0])


def parked_car_1() -> np.ndarray:
    """The car parked kerbside on C2E at intersection 1 (12.5-17 m past the junction, 1.45 m right)."""
    r = default_route(1)
    lm = LaneMap.for_intersection(1)
    exit_start = next(s for s, lane in _lane_starts(r, lm) if lane == "C2E_1")
    x, y, h = r.point_at(exit_start + 14.75)
    return obj("car", x + 1.45 * math.sin(h), y - 1.45 * math.cos(h), h)


def _lane_starts(r: Route, lm: LaneMap):
    """(arc length where each lane of the route starts, lane id)."""
    import sumolib

    net = sumolib.net.readNet(str(lm.net_path), withInternal=True)
    s = 0.0
    for lane in r.lanes:
        yield s, lane
        shape = np.asarray(net.getLane(lane).getShape())
        s += np.hypot(*np.diff(shape, axis=0).T).sum()


def _lane_points(lane_id: str, intersection: int = 1) -> np.ndarray:
    """A lane's centreline in the RSU frame, densely resampled."""
    import sumolib

    lm = LaneMap.for_intersection(intersection)
    net = sumolib.net.readNet(str(lm.net_path), withInternal=True)
    shape = np.asarray(net.getLane(lane_id).getShape())[:, :2] - np.asarray(lm.rsu_xy)
    return Route.from_polyline(lane_id, "", "", "straight", [lane_id], shape, 10.0, step_m=0.25).centreline


def drive(route: Route, objects_at: Callable[[int, BicycleState], np.ndarray] = lambda k, ego: NO_OBJECTS,
          steps: int = 1500, planner: ConventionalPlanner | None = None, stop_when_done: bool = True):
    """Close the loop planner -> bicycle at 10 Hz from the route start, standing; per-step records."""
    x, y, h = route.point_at(0.0)
    ego = BicycleState(x, y, h, 0.0)
    bike = KinematicBicycle()
    planner = planner or ConventionalPlanner(route)
    log = []
    for k in range(steps):
        objects = objects_at(k, ego)
        v_r, delta = planner.control(ego, objects, DT_S)
        ego = bike.step(ego, v_r, delta, DT_S)
        s, lat = route.project(ego.x, ego.y)
        log.append((k, s, lat, ego.v, planner.status))
        if stop_when_done and planner.status.done:
            break
    return ego, log


def front_gap(ego: BicycleState, target: np.ndarray, route: Route, ego_length_m: float = 4.5) -> float:
    """Along-route distance from the ego's front bumper to the object's nearest end."""
    s_ego, _ = route.project(ego.x, ego.y)
    s_obj, _ = route.project(target[3], target[4])
    return s_obj - 0.5 * target[1] - (s_ego + 0.5 * ego_length_m)


def object_blocked(status) -> bool:
    """An object (not a rule of the junction) stops the ego."""
    return status.blocking_object >= 0


@pytest.mark.parametrize("n", [1, 2])
def test_drives_the_default_route_alone(n):
    r = default_route(n)
    planner = ConventionalPlanner(r)
    ego, log = drive(r, planner=planner)
    status = log[-1][4]
    assert status.done and not any(object_blocked(rec[4]) for rec in log)
    # alone, the only rule that stops it is a stop sign on its approach, where the network has one
    # (intersection #1's north-south road), and there it stands still at the stop line once
    rules = {rec[4].rule for rec in log} - {""}
    assert rules == ({"stop_sign"} if planner.link.state in STOP_STATES else set())
    if rules:
        stood = [rec for rec in log if abs(rec[3]) < 0.1 and 5.0 < rec[1] < r.length_m - 5.0]
        stop_point = planner.s_stop_line_m - planner.config.stop_line_margin_m
        assert stood and all(abs(rec[1] + 2.25 - stop_point) < 0.3 for rec in stood)
    lat = np.array([rec[2] for rec in log])
    v = np.array([rec[3] for rec in log])
    assert np.abs(lat).max() < 0.3
    assert v.max() == pytest.approx(V_MAX_MPS, abs=1e-6) and v.max() <= V_MAX_MPS + 1e-9
    # most of the way at the limit: it only slows for the turn, the stop sign and the stop at the end
    assert np.mean(v > V_MAX_MPS - 0.05) > (0.45 if rules else 0.6)
    assert abs(r.length_m - (log[-1][1] + 2.25)) < 1.0 and abs(ego.v) < 0.1
    assert len(log) * DT_S < r.length_m / V_MAX_MPS + (18.0 if rules else 12.0)


def test_stops_for_an_object_on_the_path_waits_and_resumes():
    r = default_route(1)
    car = parked_car_1()
    leaves_at = 600
    ego, log = drive(r, lambda k, ego: car[None] if k < leaves_at else NO_OBJECTS, steps=2000)
    before = [rec for rec in log if rec[0] < leaves_at]
    waiting = [rec for rec in before if rec[4].waiting]
    assert waiting, "it never waited"
    first_wait = waiting[0][0]
    # once stopped it stays stopped as long as the car stands, with the gap it keeps
    assert all(rec[4].waiting and abs(rec[3]) < 1e-9 for rec in before if rec[0] >= first_wait)
    assert before[-1][4].waited_s == pytest.approx((leaves_at - first_wait) * DT_S, abs=0.15)
    assert before[-1][4].blocking_object == 0
    s_stop = before[-1][1]
    x, y, h = r.point_at(s_stop)
    gap = front_gap(BicycleState(x, y, h, 0.0), car, r)
    assert 2.5 < gap < 3.5  # stop_gap_m = 3 m (the box's nearest point is its rear corner)
    # the car goes: it drives on to the end, and never waits again
    after = [rec for rec in log if rec[0] >= leaves_at]
    assert log[-1][4].done and not any(rec[4].blocked for rec in after)
    assert log[-1][4].waited_s == before[-1][4].waited_s


def test_ignores_an_object_beside_the_road():
    r = default_route(1)
    beside = parked_car_1()
    h = beside[5]
    beside[3] += 2.5 * math.sin(h)  # 2.5 m further right: on the sidewalk, clear of the corridor
    beside[4] -= 2.5 * math.cos(h)
    # on the other lane of the S2C road (C2S, whichever side the network drives on), driving south
    x, y, h = r.point_at(30.0)
    other = _lane_points("C2S_1")
    ox, oy = other[np.argmin(np.hypot(other[:, 0] - x, other[:, 1] - y))]
    oncoming = obj("car", ox, oy, yaw=h + math.pi)
    _, alone = drive(r)
    _, with_objects = drive(r, lambda k, ego: np.stack([beside, oncoming]))
    assert len(with_objects) == len(alone)
    assert not any(object_blocked(rec[4]) for rec in with_objects)
    np.testing.assert_allclose([rec[1] for rec in with_objects], [rec[1] for rec in alone])


def test_stops_for_a_pedestrian_on_the_crossing():
    r = default_route(1)
    lm = LaneMap.for_intersection(1)
    # the east arm's zebra crossing runs north-south at network x = 6 m; the right turn crosses it
    x_cross = 6.0 - lm.rsu_xy[0]
    s_cross = r.s_m[np.argmin(np.abs(r.centreline[:, 0] - x_cross) + 100 * (r.s_m < 60))]
    _, y_cross, _ = r.point_at(s_cross)
    standing = obj("pedestrian", x_cross, y_cross, yaw=math.pi / 2, length=0.3, width=0.5)
    ego, log = drive(r, lambda k, ego: standing[None], steps=400)
    assert log[-1][4].waiting and not log[-1][4].done
    assert front_gap(ego, standing, r) > 2.5

    # one walking across from the south kerb as the car comes: predicted into the corridor, it makes the
    # car brake until it has crossed, then lets it go
    def walker(k: int, ego: BicycleState) -> np.ndarray:
        t = k * DT_S
        return obj("pedestrian", x_cross, y_cross - 4.0 + 1.3 * max(0.0, t - 8.0), yaw=math.pi / 2, v=1.3,
                   length=0.3, width=0.5)[None]

    ego, log = drive(r, walker, steps=1500)
    blocked = [rec for rec in log if rec[4].blocked]
    assert blocked and log[-1][4].done
    assert min(rec[3] for rec in log if blocked[0][0] <= rec[0] <= blocked[-1][0] + 10) < V_MAX_MPS - 1.0
    # never within 1.5 m of the pedestrian (centre to the ego's box, roughly)
    for k, s, _lat, v, _status in log:
        p = walker(k + 1, ego)[0]
        ex, ey, _ = r.point_at(s)
        assert math.hypot(p[3] - ex, p[4] - ey) > 1.5 or abs(v) < 0.05


def test_follows_a_slower_car_ahead_and_ignores_a_follower_and_itself():
    r = default_route(1)

    def traffic(k: int, ego: BicycleState) -> np.ndarray:
        s_lead = 25.0 + 2.5 * k * DT_S  # a slower car ahead on the same path, 2.5 m/s
        lx, ly, lh = r.point_at(min(s_lead, 60.0))
        s_ego, _ = r.project(ego.x, ego.y)
        fx, fy, fh = r.point_at(s_ego - 8.0)  # a faster follower 8 m behind
        me = state_vector(ego, 4.5, 1.8, CATEGORY_CODE["car"])  # the RSU sees the ego too
        return np.stack([obj("car", lx, ly, lh, v=2.5 if s_lead < 60 else 0.0), obj("car", fx, fy, fh, v=8.0), me])

    ego, log = drive(r, traffic, steps=300, stop_when_done=False)
    blockers = {rec[4].blocking_object for rec in log if object_blocked(rec[4])}
    assert blockers == {0}
    for k, s, _lat, v, _status in log:
        lead = traffic(k + 1, BicycleState(*r.point_at(s), v))[0]
        s_lead, _ = r.project(lead[3], lead[4])
        assert s_lead - 2.25 - (s + 2.25) > 1.0  # never closer than 1 m bumper to bumper
    assert log[-1][4].waiting  # the leader stopped at s = 60 m: so does it, behind


def test_config_is_frozen_validated_and_complete():
    p = ConventionalPlanner(default_route(1), l_base_m=2.9, v_max_mps=4.0, lookahead_min_m=2.5)
    assert (p.config.l_base_m, p.config.v_max_mps, p.config.lookahead_min_m) == (2.9, 4.0, 2.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.config.v_max_mps = 9.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        ConventionalPlanner(default_route(1), lookahead_m=3.0)
    with pytest.raises(ValueError, match="decel_mps2"):
        PlannerConfig(decel_mps2=0.0)
    same = ConventionalPlanner.from_config(default_route(1), p.config)
    assert same.config == p.config
    with pytest.raises(ValueError, match=r"\(N, 9\)"):
        p.control(BicycleState(0, 0, 0, 0), np.zeros(9))


def test_reset_clears_the_waiting_time():
    r = default_route(1)
    car = parked_car_1()
    planner = ConventionalPlanner(r)
    drive(r, lambda k, ego: car[None], steps=400, planner=planner)
    assert planner.waiting and planner.waited_s > 1.0
    planner.reset()
    assert not planner.waiting and planner.waited_s == 0.0


def test_every_route_of_both_intersections_is_driven_on_its_centreline():
    for n in (1, 2):
        for r in LaneMap.for_intersection(n).all_routes:
            _, log = drive(r)
            assert log[-1][4].done, r.name
            assert max(abs(rec[2]) for rec in log) < 0.3, r.name
