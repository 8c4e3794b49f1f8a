"""Lane map and routes of both intersections, RSU frame (networks built by netconvert on first use)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sumolib

from testbed.errors import UserError
from testbed.rl.lanes import RESAMPLE_STEP_M, LaneMap, default_route
from testbed.twin.traffic import load_twin_profile, read_layout
from testbed.twin.world import intersection_geometry, intersection_info


@pytest.fixture(scope="module", params=[1, 2])
def lane_map(request) -> LaneMap:
    return LaneMap.for_intersection(request.param)


def sumo_lane(lane_map: LaneMap, lane_id: str) -> np.ndarray:
    """A lane's centreline, RSU frame, read independently of the lane map."""
    net = sumolib.net.readNet(str(lane_map.net_path), withInternal=True)
    return np.asarray(net.getLane(lane_id).getShape()) - np.asarray(lane_map.rsu_xy)


def test_cached_per_process_and_in_the_rsu_frame():
    assert LaneMap.for_intersection(1) is LaneMap.for_intersection("intersection-1")
    for n in (1, 2):
        net_path, rsu_xy, _ = intersection_geometry(n)
        lm = LaneMap.for_intersection(n)
        assert lm.rsu_xy == rsu_xy and lm.net_path == net_path
        assert lm.lane_width_m == intersection_info(load_twin_profile(f"intersection-{n}"), net_path).lane_width_m
    assert LaneMap.for_intersection(1).lane_width_m == 3.5
    # the junction centre (network origin) sits at minus the RSU position; the approach lane is half a
    # lane width off the road's axis, to the right in right-hand traffic and to the left in left-hand
    r = default_route(1)
    kerb = 1.75 if getattr(load_twin_profile("intersection-1"), "traffic_side", "right") == "right" else -1.75
    assert r.centreline[0] == pytest.approx((kerb - 9, -70 - 9))
    assert r.centreline[:, 0].min() > -9.0 - 1.75 - 1e-9


def test_routes_exist_for_every_movement(lane_map):
    layout = read_layout(lane_map.net_path)
    expected = {(m.incoming, m.outgoing, m.movement) for m in layout.movements}
    got = {(r.approach, r.exit, r.direction) for r in lane_map.all_routes}
    assert got == expected
    for direction in ("straight", "left", "right"):
        for r in lane_map.routes(direction):
            assert r.direction == direction
            assert lane_map.route(direction, r.approach) is r


def test_route_centreline_is_dense_and_follows_the_lanes(lane_map):
    for r in lane_map.all_routes:
        assert r.edges == [r.approach, r.exit]
        assert r.lanes[0].startswith(r.approach + "_") and r.lanes[-1].startswith(r.exit + "_")
        assert all(lane.startswith(":") for lane in r.lanes[1:-1]) and len(r.lanes) >= 3
        step = np.hypot(*np.diff(r.centreline, axis=0).T)
        assert step.max() <= RESAMPLE_STEP_M + 1e-9 and step.min() > 0.4
        first, last = sumo_lane(lane_map, r.lanes[0]), sumo_lane(lane_map, r.lanes[-1])
        assert r.centreline[0] == pytest.approx(first[0]) and r.centreline[-1] == pytest.approx(last[-1])
        shapes = [sumo_lane(lane_map, lane) for lane in r.lanes]
        assert r.length_m == pytest.approx(sum(np.hypot(*np.diff(s, axis=0).T).sum() for s in shapes), abs=0.2)
        assert r.length_m == pytest.approx(r.s_m[-1]) and r.centreline.shape == (len(r.s_m), 2)
        assert 0 < r.speed_limit_mps <= 11.12


def test_default_routes_are_the_right_turns():
    r1, r2 = default_route(1), default_route(2)
    assert (r1.approach, r1.exit, r1.direction) == ("S2C", "C2E", "right")
    assert (r2.approach, r2.exit, r2.direction) == ("E2C", "C2N", "right")
    assert LaneMap.for_intersection(1).route("right") is r1  # the default approach when none is named
    for r in (r1, r2):
        assert -110 < math.degrees(r.heading_change_rad) < -60
    assert r1.speed_limit_mps == pytest.approx(5.56)
    # route #1 runs past the car parked on C2E 12.5-17 m past the junction (kerbside, 1.45 m right)
    lm = LaneMap.for_intersection(1)
    c2e = sumo_lane(lm, "C2E_1")
    heading = np.arctan2(*(c2e[-1] - c2e[0])[::-1])
    parked = c2e[0] + 14.75 * np.array([math.cos(heading), math.sin(heading)]) \
        + 1.45 * np.array([math.sin(heading), -math.cos(heading)])
    s, lat = r1.project(*parked)
    assert lat == pytest.approx(-1.45, abs=1e-6) and 0 < s < r1.length_m


def test_unknown_direction_or_approach_is_a_user_error():
    lm = LaneMap.for_intersection(1)
    with pytest.raises(UserError, match="allowed: straight, left, right"):
        lm.route("u-turn")
    with pytest.raises(UserError, match="allowed: .*S2C"):
        lm.route("right", "X2C")
    with pytest.raises(UserError, match="allowed: straight, left, right"):
        lm.routes("Right")


def test_project_and_point_at_agree():
    r = default_route(2)
    s = np.linspace(0.0, r.length_m, 57)
    x, y, heading = r.point_at(s)
    s2, lat = r.project(x, y)
    np.testing.assert_allclose(s2, s, atol=2e-3)  # at the resampled polyline's corners: within 2 mm
    np.testing.assert_allclose(lat, 0.0, atol=1e-9)
    # 1.2 m to the left and right of the straight parts (the middle of the turn bends the normal)
    for d in (1.2, -0.7):
        for s0 in (20.0, r.length_m - 20.0):
            px, py, h = r.point_at(s0)
            s3, lat3 = r.project(px - d * math.sin(h), py + d * math.cos(h))
            assert (s3, lat3) == pytest.approx((s0, d), abs=1e-6)
    # past either end: along the end tangent
    px, py, h = r.point_at(-5.0)
    assert r.project(px, py) == pytest.approx((-5.0, 0.0), abs=1e-9)
    px, py, h = r.point_at(r.length_m + 7.0)
    assert r.project(px, py) == pytest.approx((r.length_m + 7.0, 0.0), abs=1e-9)
    assert type(r.point_at(3.0)[0]) is float
    assert r.project(np.zeros((2, 3)), 0.0)[0].shape == (2, 3)


def test_project_near_hint_restricts_the_search():
    r = default_route(1)
    x, y, _ = r.point_at(100.0)
    assert r.project(x, y, near_s_m=98.0)[0] == pytest.approx(100.0)
    s_far, lat_far = r.project(x, y, near_s_m=20.0, window_m=5.0)
    assert s_far < 27.0 and abs(lat_far) > 10  # the true distance to the window, never to a line


def test_lateral_offset_is_zero_on_every_route(lane_map):
    for r in lane_map.all_routes:
        off = lane_map.lateral_offset(r.centreline[:, 0], r.centreline[:, 1], r.heading)
        assert off.shape == (len(r.s_m),) and off.max() < 1e-6


@pytest.mark.parametrize("d", [0.3, 0.8, 1.5, -0.5, -1.2])
def test_lateral_offset_at_known_offsets(d):
    lm = LaneMap.for_intersection(1)
    r = default_route(1)
    s = np.array([10.0, 30.0, 50.0, 100.0, 120.0])  # straight parts of the approach and the exit
    x, y, h = r.point_at(s)
    off = lm.lateral_offset(x - d * np.sin(h), y + d * np.cos(h), h)
    np.testing.assert_allclose(off, abs(d), atol=1e-9)
    # a little yaw noise does not change the lane
    off2 = lm.lateral_offset(x - d * np.sin(h), y + d * np.cos(h), h + 0.5)
    np.testing.assert_allclose(off2, abs(d), atol=1e-9)


def test_direction_filter_picks_the_lane_of_the_heading():
    lm = LaneMap.for_intersection(1)
    east = sumo_lane(lm, "W2C_1")  # eastbound, y = -1.75 in the network
    west = sumo_lane(lm, "C2W_1")  # westbound, y = +1.75
    gap = abs(east[0, 1] - west[0, 1])
    x, y = -40.0 - lm.rsu_xy[0], east[0, 1]
    assert lm.lateral_offset(x, y, 0.0) == pytest.approx(0.0, abs=1e-9)
    assert lm.lateral_offset(x, y, math.pi) == pytest.approx(gap)  # wrong way: the westbound lane's distance
    assert lm.lateral_offset(x, y, math.radians(55)) == pytest.approx(0.0, abs=1e-9)  # within 60 deg
    # across the road: no lane runs north within reach, so the nearest lane of any direction
    assert lm.lateral_offset(x, y + 0.4, math.pi / 2) == pytest.approx(0.4)
    # the literal rule, without the reach: the nearest northbound lane is the crossing road, 40 m away
    far = LaneMap(lm.net_path, lm.rsu_xy, lm.lane_width_m, aligned_radius_m=math.inf)
    assert far.lateral_offset(x, y, math.pi / 2) > 30.0
    # in the junction, a right-turner heading south-east follows its own internal lane
    r = default_route(1)
    mid = np.searchsorted(r.s_m, 66.0)
    off, idx = lm.nearest_lane(r.centreline[mid, 0], r.centreline[mid, 1], r.heading[mid])
    assert off == pytest.approx(0.0, abs=1e-6) and lm.vehicle_lanes[int(idx)] in r.lanes


def test_lateral_offset_is_vectorised_and_defined_everywhere():
    lm = LaneMap.for_intersection(2)
    rng = np.random.default_rng(0)
    n = 100_000
    x, y, yaw = rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(-math.pi, math.pi, n)
    off = lm.lateral_offset(x, y, yaw)
    assert off.shape == (n,) and np.isfinite(off).all() and (off >= 0).all()
    idx = rng.choice(n, 50, replace=False)
    np.testing.assert_allclose([float(lm.lateral_offset(x[i], y[i], yaw[i])) for i in idx], off[idx])
    assert lm.lateral_offset(np.zeros((3, 4)), 0.0, 0.0).shape == (3, 4)
