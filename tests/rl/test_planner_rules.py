"""The conventional planner's right of way, read from the built SUMO networks of both traffic sides.

Hand-made object arrays on the real networks: a priority vehicle with a short gap stops the ego
at the stop line, a long gap does not; a pedestrian on a crosswalk it crosses stops it there; a
vehicle on a movement that does not conflict does not; it waits behind a standing obstacle (at
the stop line when the obstacle blocks the junction's exit) and goes once it has gone.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from testbed.rl.baseline import ConventionalPlanner, PlannerConfig
from testbed.rl.kinematics import BicycleState, KinematicBicycle
from testbed.rl.lanes import LaneMap, Route
from testbed.rl.planner_rules import STOP_STATES, JunctionRules, Link
from testbed.twin.frame import CATEGORY_CODE
from testbed.twin.network import build_network
from testbed.twin.traffic import load_twin_profile

DT_S = 0.1
HALF_EGO_M = 2.25
SIDES = ("left", "right")


@cache
def world(side: str, n: int = 1) -> tuple[Route, JunctionRules]:
    """The default (right-turn) route and the junction's rules of intersection ``n`` driven on ``side``."""
    profile = load_twin_profile(f"intersection-{n}")
    net = build_network(profile.network, side)
    rsu = (profile.rsu.x_m, profile.rsu.y_m)
    return LaneMap(net, rsu, 3.5, intersection_number=n).default_route(), JunctionRules(net, rsu)


def obj(category: str, x: float, y: float, yaw: float, v: float = 0.0, length: float = 4.5,
        width: float = 1.8) -> np.ndarray:
    return np.array([CATEGORY_CODE[category], length, width, x, y, yaw, abs(v), v, 0.0])


def on_path(link: Link, u: float) -> tuple[float, float, float]:
    """(x, y, heading) at arc length ``u`` of a link's path (beyond its end, along the last tangent)."""
    p, s = link.path, link.s_m
    if u > s[-1]:
        d = p[-1] - p[-2]
        h = math.atan2(d[1], d[0])
        return p[-1, 0] + (u - s[-1]) * math.cos(h), p[-1, 1] + (u - s[-1]) * math.sin(h), h
    i = min(max(int(np.searchsorted(s, u)), 1), len(s) - 1)
    d = p[i] - p[i - 1]
    return float(np.interp(u, s, p[:, 0])), float(np.interp(u, s, p[:, 1])), math.atan2(d[1], d[0])


def car_on(link: Link, u_front: float, v: float) -> np.ndarray:
    x, y, h = on_path(link, u_front - HALF_EGO_M)
    return obj("car", x, y, h, v=v)


def drive(route: Route, planner: ConventionalPlanner, objects_at, s0: float, v0: float = 0.0, steps: int = 600):
    """Close the loop planner -> bicycle at 10 Hz from arc length ``s0``; per-step (k, s, v, status)."""
    x, y, h = route.point_at(s0)
    ego = BicycleState(x, y, h, v0)
    bike = KinematicBicycle()
    log = []
    for k in range(steps):
        v_r, delta = planner.control(ego, objects_at(k), DT_S)
        log.append((k, route.project(ego.x, ego.y)[0], ego.v, planner.status))
        ego = bike.step(ego, v_r, delta, DT_S)
        if planner.status.done:
            break
    return log


def at_stop_point(planner: ConventionalPlanner) -> float:
    """Arc length of the ego's midpoint standing at the stop point (front stop_line_margin_m before the line)."""
    return planner.s_stop_line_m - planner.config.stop_line_margin_m - HALF_EGO_M


def foe_link(rules: JunctionRules, ego: Link, from_prefix: str, direction: str) -> Link:
    links = [rules.links[j] for j in rules.yields_to(ego.index)]
    return next(f for f in links if f.kind == "vehicle" and f.from_lane.startswith(from_prefix)
                and f.direction == direction)


@pytest.mark.parametrize("side", SIDES)
def test_rules_come_from_the_network_of_either_side(side):
    route, rules = world(side)
    assert rules.lefthand == (side == "left")
    ego = rules.link_of(route)
    assert (ego.from_lane, ego.to_lane) == (route.lanes[0], route.lanes[-1])
    # intersection #1: stop signs on the north-south road, the ego comes from the south
    assert ego.state in STOP_STATES
    yields = [rules.links[j] for j in rules.yields_to(ego.index)]
    # the main road's straight traffic from the west has priority on both sides (it meets the ego's exit)
    assert any(f.from_lane.startswith("W2C") and f.direction == "s" for f in yields)
    # the right turn crosses the oncoming road (the opposite arm's straight traffic) only with left-hand traffic
    crosses_oncoming = any(f.from_lane.startswith("N2C") and f.direction == "s" for f in yields)
    assert crosses_oncoming == (side == "left")
    # and it gives way to pedestrians on the two crossings it passes, whose rows give way to nobody
    crossings = [f for f in yields if f.kind == "crossing"]
    assert len(crossings) == 2 and not any(rules.response[f.index].any() for f in crossings)
    # every conflict area lies inside the junction, past the stop line
    planner = ConventionalPlanner(route, rules=rules)
    assert {c.link.index for c in planner.conflicts} == {f.index for f in yields}
    assert all(c.ego_s_m[0] >= planner.s_stop_line_m - 2.0 for c in planner.conflicts)


@pytest.mark.parametrize("side", SIDES)
def test_stops_at_the_stop_line_for_a_short_gap_and_goes_after(side):
    route, rules = world(side)
    planner = ConventionalPlanner(route, rules=rules)
    foe = foe_link(rules, planner.link, "W2C", "s")
    conflict = next(c for c in planner.conflicts if c.link is foe)
    u_a, u_b = conflict.foe_u_m
    v = 5.0
    u0 = u_a - 2.0 * v  # its front reaches the conflict area in 2 s

    def objects(k: int) -> np.ndarray:
        return car_on(foe, u0 + v * k * DT_S, v)[None]

    log = drive(route, planner, objects, at_stop_point(planner))
    assert log[0][3].rule == "yield" and log[0][3].yield_link in rules.yields_to(planner.link.index)
    # it stands at the stop line until the car is about to pass (it may set off as the car crosses,
    # when the car will have cleared the area before the ego gets there) ...
    about = math.floor((u_a - u0) / v / DT_S) - 5
    assert all(abs(vv) < 0.05 and abs(s - at_stop_point(planner)) < 0.3 for k, s, vv, _ in log if k <= about)
    # ... and enters the conflict area at least clear_margin_s after the car's rear has left it
    left = math.ceil((u_b + 4.5 - u0) / v / DT_S)
    enters = next(k for k, s, _, _ in log if s + HALF_EGO_M >= conflict.ego_s_m[0])
    assert (enters - left) * DT_S >= planner.config.clear_margin_s - 0.1
    assert log[-1][3].done


@pytest.mark.parametrize("side", SIDES)
def test_takes_a_long_gap(side):
    route, rules = world(side)
    planner = ConventionalPlanner(route, rules=rules)
    foe = foe_link(rules, planner.link, "W2C", "s")
    conflict = next(c for c in planner.conflicts if c.link is foe)
    u_a = conflict.foe_u_m[0]
    v = 5.0
    u0 = u_a - 14.0 * v  # 14 s away: longer than the critical gap and the time the ego needs to clear

    def objects(k: int) -> np.ndarray:
        return car_on(foe, u0 + v * k * DT_S, v)[None]

    log = drive(route, planner, objects, at_stop_point(planner))
    assert all(st.rule != "yield" for *_, st in log)
    assert log[5][2] > 0.3  # it set off at once
    # the ego's rear had left its conflict area before the car's front got to it
    arrive = math.ceil((u_a - u0) / v / DT_S)
    assert log[-1][3].done and any(s - HALF_EGO_M > conflict.ego_s_m[1] for k, s, _, _ in log if k <= arrive)


@pytest.mark.parametrize("side", SIDES)
def test_yields_to_a_pedestrian_on_the_crosswalk_it_crosses(side):
    route, rules = world(side)
    planner = ConventionalPlanner(route, rules=rules)
    # the crossing at the exit (before the one at the entry the corridor alone stops it, 3 m short of a
    # pedestrian, which is before the stop line already)
    crossing = max((c for c in planner.conflicts if c.link.kind == "crossing"), key=lambda c: c.ego_s_m[0])
    assert crossing.ego_s_m[0] > planner.s_stop_line_m + planner.config.stop_gap_m
    link = crossing.link
    a, b = link.path[0], link.path[-1]
    axis = (b - a) / np.hypot(*(b - a))
    u_mid = 0.5 * sum(crossing.foe_u_m)
    leaves = 80

    def walker(k: int) -> np.ndarray:  # stands in the ego's way, then walks off along the crossing
        u = u_mid + 1.3 * max(0, k - leaves) * DT_S * (1 if u_mid > 0.5 * link.length_m else -1)
        p = a + u * axis
        heading = math.atan2(axis[1], axis[0]) + (0.0 if u_mid > 0.5 * link.length_m else math.pi)
        return obj("pedestrian", p[0], p[1], heading, v=1.3 if k > leaves else 0.0, length=0.3, width=0.5)[None]

    s0 = planner.s_stop_line_m - 25.0
    log = drive(route, planner, walker, s0, v0=5.0)
    stood = [rec for rec in log if rec[0] < leaves and abs(rec[2]) < 0.05]
    assert stood and all(rec[3].rule == "crosswalk" for rec in stood)
    assert abs(stood[-1][1] - at_stop_point(planner)) < 0.3  # at the stop line, not in the junction
    assert log[-1][3].done

    # the same pedestrian standing at the far kerb, away from the ego's lane, does not stop it
    far = 0.0 if u_mid > 0.5 * link.length_m else link.length_m
    assert abs(far - u_mid) > 3.0
    p = a + far * axis
    kerb = obj("pedestrian", p[0], p[1], 0.0, length=0.3, width=0.5)[None]
    planner.reset()
    log = drive(route, planner, lambda k: kerb, s0, v0=5.0)
    assert all(rec[3].rule != "crosswalk" for rec in log) and log[-1][3].done


@pytest.mark.parametrize("side", SIDES)
def test_does_not_yield_to_a_movement_that_does_not_conflict(side):
    route, rules = world(side)
    planner = ConventionalPlanner(route, rules=rules)
    ego = planner.link
    foe_lanes = {lane for j in rules.yields_to(ego.index) for lane in rules.links[j].lanes}
    # a car inside the junction on a movement of another arm that has no conflict with the ego's
    candidates = []
    for link in rules.links:
        if link.kind != "vehicle" or link.from_lane == ego.from_lane or rules.foes[ego.index, link.index]:
            continue
        u = 0.5 * (link.entry_s_m + link.length_m)
        x, y, h = on_path(link, u)
        if not (rules.match_lanes([x], [y], [h], math.pi / 4, 0.5, 0.3)[0] & foe_lanes):
            candidates.append((link, u))
    assert candidates

    def others(k: int) -> np.ndarray:  # each drives on along its movement at 3 m/s
        return np.stack([car_on(link, u + HALF_EGO_M + 3.0 * k * DT_S, 3.0) for link, u in candidates])

    log = drive(route, planner, others, at_stop_point(planner))
    assert all(rec[3].rule == "" for rec in log) and log[-1][3].done
    # it drives exactly as the planner without right of way does among the same cars (starting at the
    # stop point, standing, the stop sign is already served)
    blind = drive(route, ConventionalPlanner(route, rules=False), others, at_stop_point(planner))
    np.testing.assert_allclose([rec[1] for rec in log], [rec[1] for rec in blind])


@pytest.mark.parametrize("side", SIDES)
def test_waits_behind_a_standing_obstacle_and_goes_once_it_has_gone(side):
    route, rules = world(side)
    planner = ConventionalPlanner(route, rules=rules)
    gone = 100
    # on its approach lane, 20 m before the stop line: it stops 3 m behind it, then follows the route
    x, y, h = route.point_at(planner.s_stop_line_m - 20.0)
    ahead = obj("car", x, y, h)[None]
    log = drive(route, planner, lambda k: ahead if k < gone else np.zeros((0, 9)), planner.s_stop_line_m - 45.0,
                v0=5.0, steps=1200)
    waiting = [rec for rec in log if rec[0] < gone and rec[3].waiting]
    assert waiting and all(rec[3].blocking_object == 0 and rec[3].rule == "" for rec in waiting)
    assert all(rec[1] + HALF_EGO_M < planner.s_stop_line_m - 20.0 - HALF_EGO_M for rec in log if rec[0] < gone)
    assert log[-1][3].done

    # just past the junction's exit: standing behind it would leave the ego in the junction, so it
    # waits at the stop line instead, and goes once the car has gone
    x, y, h = route.point_at(planner.s_junction_exit_m + 1.0 + HALF_EGO_M)
    exit_car = obj("car", x, y, h)[None]
    planner.reset()
    log = drive(route, planner, lambda k: exit_car if k < gone else np.zeros((0, 9)), at_stop_point(planner) - 10.0,
                steps=1200)
    held = [rec for rec in log if gone - 20 <= rec[0] < gone]
    assert all(rec[3].rule == "exit_blocked" and abs(rec[1] - at_stop_point(planner)) < 0.3 for rec in held)
    assert log[-1][3].done


def test_priority_needs_no_network_knowledge_of_the_side_and_can_be_switched_off():
    route, rules = world("left")
    off = ConventionalPlanner(route, rules=rules, right_of_way=False)
    assert off.link is None and off.conflicts == []
    none = ConventionalPlanner(route, rules=False)
    assert none.rules is None
    with pytest.raises(ValueError, match="critical_gap_s"):
        PlannerConfig(critical_gap_s=-1.0)
    with pytest.raises(ValueError, match="lane_heading_tolerance_rad"):
        PlannerConfig(lane_heading_tolerance_rad=0.0)
