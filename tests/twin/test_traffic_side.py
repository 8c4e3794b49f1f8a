"""The twin in the paper's setting: left-hand networks (right-hand still selectable), an
unsignalised intersection #2, and a parked car that leaves within a pass (its long stay a
labelled variant)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from testbed.errors import ProfileError
from testbed.twin import network as network_mod
from testbed.twin.network import build_network, cached_network_path
from testbed.twin.traffic import generate_demand, load_twin_profile, parse_twin_profile, read_layout

PROFILES = Path(__file__).resolve().parents[2] / "profiles" / "twin"
SIDES = ("left", "right")


def net(n: int, side: str):
    import sumolib

    path = build_network(f"intersection-{n}", side)
    network = sumolib.net.readNet(str(path), withInternal=True)
    network.path = str(path)
    return network


def cross(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


# -- the side of the road -------------------------------------------------------------------------


def test_the_shipped_profiles_drive_on_the_left():
    for name in ("intersection-1", "intersection-2", "intersection-1.parked-long"):
        assert load_twin_profile(name).traffic_side == "left"


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("side", SIDES)
def test_every_road_lane_lies_on_its_sides_half_of_the_road(n, side):
    # an edge runs from node A to node B and its reverse back; the line A-B is the centreline.
    # Left-hand: every lane of a road lies left of it in its direction of travel (an eastbound
    # lane north of the centreline), right-hand: right of it.
    sign = 1.0 if side == "left" else -1.0
    for edge in net(n, side).getEdges(withInternal=False):
        (ax, ay), (bx, by) = edge.getFromNode().getCoord(), edge.getToNode().getCoord()
        for lane in edge.getLanes():
            for px, py in lane.getShape():
                assert sign * cross(bx - ax, by - ay, px - ax, py - ay) > 0, (n, side, lane.getID(), px, py)


def _path(net_, conn) -> list[tuple[float, float]]:
    """The connection's path through the junction: its internal lanes' shapes, end to end (a turn
    that waits inside the junction has two: SUMO chains them by the internal connections' via)."""
    import xml.etree.ElementTree as ET

    via_of = {}
    for c in ET.parse(net_.path).getroot().iter("connection"):
        if c.get("from", "").startswith(":") and c.get("via"):
            via_of[f"{c.get('from')}_{c.get('fromLane')}"] = c.get("via")
    points: list[tuple[float, float]] = []
    lane_id = conn.getViaLaneID()
    while lane_id:
        points += [tuple(p) for p in net_.getLane(lane_id).getShape()]
        lane_id = via_of.get(lane_id)
    return points


def _segments_cross(p: list, q: list) -> bool:
    def ccw(a, b, c):
        return cross(b[0] - a[0], b[1] - a[1], c[0] - a[0], c[1] - a[1])

    for a, b in zip(p, p[1:]):
        for c, d in zip(q, q[1:]):
            if ccw(a, b, c) * ccw(a, b, d) < 0 and ccw(c, d, a) * ccw(c, d, b) < 0:
                return True
    return False


def _connection(net_, src: str, dst: str):
    conns = [c for c in net_.getEdge(src).getConnections(net_.getEdge(dst))]
    assert conns, (src, dst)
    return conns[0]


@pytest.mark.parametrize("side", SIDES)
def test_route_1s_right_turn_crosses_the_oncoming_straight_only_in_left_hand_traffic(side):
    n1 = net(1, side)
    right = _connection(n1, "S2C", "C2E")
    oncoming = _connection(n1, "N2C", "C2S")
    assert right.getDirection() == "r" and oncoming.getDirection() == "s"
    assert _segments_cross(_path(n1, right), _path(n1, oncoming)) == (side == "left")
    # and SUMO knows the conflict: the right turn yields to the oncoming straight movement
    # (foe links of the junction) in left-hand traffic
    text = build_network("intersection-1", side).read_text()
    assert text.count('<junction id="C" type="priority_stop"') == 1


@pytest.mark.parametrize("side", SIDES)
def test_route_2s_right_turn_turns_from_the_lane_by_the_centreline(side):
    # intersection #2's approaches have two road lanes: the near-side turn leaves from the kerb lane (1),
    # the far-side turn, across the oncoming main road, from the inner lane (2)
    n2 = net(2, side)
    near, far = ("l", "r") if side == "left" else ("r", "l")
    for edge in ("W2C", "E2C", "N2C", "S2C"):
        for out, conns in n2.getEdge(edge).getOutgoing().items():
            for c in conns:
                if c.getDirection() == near:
                    assert c.getFromLane().getIndex() == 1, (side, edge, out.getID())
                elif c.getDirection() == far:
                    assert c.getFromLane().getIndex() == 2, (side, edge, out.getID())
    route2 = _connection(n2, "E2C", "C2N")
    assert route2.getDirection() == "r"  # the paper's right turn, on either side
    oncoming = _connection(n2, "W2C", "C2E")
    assert _segments_cross(_path(n2, route2), _path(n2, oncoming)) == (side == "left")


def test_drivers_keep_left_in_the_simulation():
    from testbed.twin.world import SumoWorld

    with SumoWorld(1, "middle", seed=4, end_s=61) as w:
        rx, ry = w.intersection.rsu_xy
        east = west = 0
        for _ in range(600):
            f = w.step()
            for i, sid in enumerate(f.sumo_id):
                x, y = f.x[i] + rx, f.y[i] + ry
                if not sid.startswith("veh.") or abs(x) < 15 or f.v[i] < 1.0:
                    continue  # in the junction, or standing
                if abs(f.yaw[i]) < 0.3:
                    assert y > 0, (sid, x, y)  # eastbound: north of the centreline
                    east += 1
                elif abs(abs(f.yaw[i]) - math.pi) < 0.3:
                    assert y < 0, (sid, x, y)
                    west += 1
        assert east > 50 and west > 50


def test_each_side_has_its_own_cache_entry(tmp_path, monkeypatch):
    monkeypatch.setenv("LDT_CACHE_DIR", str(tmp_path))
    left, right = (cached_network_path("intersection-2", side) for side in SIDES)
    assert left != right and "-left-" in str(left) and "-right-" in str(right)
    assert build_network("intersection-2") == left  # the default is the paper's side
    assert build_network("intersection-2", "right") == right
    assert left.is_file() and right.is_file() and left.read_bytes() != right.read_bytes()
    assert 'lefthand="true"' in left.read_text()[:4000]
    with pytest.raises(network_mod.NetworkError, match="allowed: left, right"):
        build_network("intersection-2", "middle")


def _profile_data(n: int = 1) -> dict:
    return yaml.safe_load((PROFILES / f"intersection-{n}.yaml").read_text())


def test_a_bad_traffic_side_is_refused_naming_the_key():
    data = _profile_data()
    data["traffic_side"] = "wrong"
    with pytest.raises(ProfileError, match=r"x\.yaml: traffic_side: 'wrong' is not allowed; allowed: left, right"):
        parse_twin_profile(data, "x.yaml")
    data["traffic_side"] = "right"
    assert parse_twin_profile(data, "x.yaml").traffic_side == "right"
    del data["traffic_side"]
    assert parse_twin_profile(data, "x.yaml").traffic_side == "left"


# -- junction control -----------------------------------------------------------------------------


@pytest.mark.parametrize("side", SIDES)
def test_intersection_2_is_a_priority_junction_without_a_light(side):
    text = build_network("intersection-2", side).read_text()
    assert "<tlLogic" not in text and 'type="traffic_light' not in text
    assert re.search(r'<junction id="C" type="priority"', text)
    n2 = net(2, side)
    main, minor = n2.getEdge("W2C"), n2.getEdge("N2C")
    assert main.getPriority() > minor.getPriority()
    # the main road's straight movement has right of way over the minor road's: the minor road's
    # straight link yields to it (SUMO's foe matrix: the request of the minor link lists it)
    centre = n2.getNode("C")
    links = {(c.getFrom().getID(), c.getTo().getID(), c.getFromLane().getIndex()): c.getJunctionIndex()
             for e in centre.getIncoming() for cs in e.getOutgoing().values() for c in cs}
    minor_link = links[("N2C", "C2S", 1)]
    main_link = links[("W2C", "C2E", 1)]
    response = {int(m.group(1)): m.group(2) for m in re.finditer(
        r'<request index="(\d+)"\s+response="([01]+)"', text.split('<junction id="C"')[1].split("</junction>")[0])}
    # response bits are written from the highest link index down to 0
    assert response[minor_link][::-1][main_link] == "1"
    assert response[main_link][::-1][minor_link] == "0"


# -- the parked car -------------------------------------------------------------------------------


def _stops(profile_name: str, seed: int) -> list[float]:
    import tempfile

    profile = load_twin_profile(profile_name)
    layout = read_layout(build_network(profile.network, profile.traffic_side))
    with tempfile.TemporaryDirectory() as d:
        demand = generate_demand(profile.traffic, layout, "middle", seed, Path(d), end_s=3600.0)
        text = demand.path.read_text()
    return [float(v) for v in re.findall(r'<vehicle id="parked\.\d+".*?duration="([\d.]+)"', text)]


def test_the_standard_parked_car_leaves_within_a_pass_and_the_long_one_is_a_variant():
    standard = load_twin_profile("intersection-1").traffic.parked
    long = load_twin_profile("intersection-1.parked-long")
    assert standard.duration_s == (10.0, 40.0) and standard.duration_s[1] < 60.0  # the pass cap
    assert long.variant == "parked-long" and long.name == "intersection-1"
    assert long.traffic.parked.duration_s == (60.0, 300.0)
    stops = np.array(_stops("intersection-1", 7))
    assert len(stops) > 20 and stops.min() >= 10.0 and stops.max() <= 40.0
    # uniform on [10, 40]: mean 25, sd 8.66; the mean of n draws lies within 4 sd / sqrt(n) of it
    assert abs(stops.mean() - 25.0) < 4 * 8.66 / math.sqrt(len(stops))
    long_stops = np.array(_stops("intersection-1.parked-long", 7))
    assert len(long_stops) > 5 and long_stops.min() >= 60.0 and long_stops.max() <= 300.0


def test_a_variant_profile_is_validated_after_the_merge(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: intersection-1\ntraffic:\n  parked:\n    duration_s: [40, 10]\n")
    with pytest.raises(ProfileError, match=r"bad\.yaml: traffic\.parked\.duration_s: expected \[min, max\]"):
        load_twin_profile(bad)
    loop = tmp_path / "loop.yaml"
    loop.write_text(f"base: {loop}\n")
    with pytest.raises(ProfileError, match="loop"):
        load_twin_profile(loop)
    side = tmp_path / "right.yaml"
    side.write_text("base: intersection-2\ntraffic_side: right\nvariant: right-hand\n")
    p = load_twin_profile(side)
    assert (p.name, p.traffic_side, p.variant) == ("intersection-2", "right", "right-hand")
    # and the world runs it on the right-hand network: westbound main-road traffic north of the centreline
    from testbed.twin.world import SumoWorld

    with SumoWorld(str(side), "middle", seed=1, end_s=31) as w:
        assert "intersection-2-right-" in str(w.net_path) and w.intersection.number == 2
        rx, ry = w.intersection.rsu_xy
        westbound = 0
        for _ in range(300):
            f = w.step()
            for i, sid in enumerate(f.sumo_id):
                x, y = f.x[i] + rx, f.y[i] + ry
                if sid.startswith("veh.") and x > 25 and f.v[i] > 1.0 and math.cos(f.yaw[i] - math.radians(200)) > 0.9:
                    # the main road runs at 20 deg east of C: north of the line through C means left of it
                    assert cross(math.cos(math.radians(20)), math.sin(math.radians(20)), x, y) > 0, (sid, x, y)
                    westbound += 1
        assert westbound > 20


# -- flow -----------------------------------------------------------------------------------------


def test_unsignalised_intersection_2_flows_at_high_density():
    # five minutes of #2 at high density: no vehicle removed by SUMO's stuck-vehicle breaker, none
    # standing for 2 minutes, nobody left waiting to enter, the throughput near the demand. With
    # pedestrian priority on #2's crossings (its first unsignalised form) this seed locks up within
    # these five minutes: a 208 s standstill and a teleport (docs/twin.md, "Junction control")
    from testbed.twin.flow import measure_flow

    flow = measure_flow(2, "high", seed=3, minutes=5.0)
    assert flow["teleports"] == 0 and flow["backlog_end"] == 0, flow
    assert flow["max_stop_s"] < 120.0, flow
    assert flow["throughput_per_h"] > 0.9 * flow["demand_per_h"], flow
    assert max(flow["shares"], key=flow["shares"].get) == "high", flow
