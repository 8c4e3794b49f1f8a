"""The twin's world: networks, seeded human traffic, ground-truth frames (SUMO through libsumo)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from testbed.errors import ProfileError
from testbed.twin import network as network_mod
from testbed.twin.frame import CATEGORY_CODE, DIRECTION_CODE, GroundTruthFrame
from testbed.twin.network import build_network, junction_centre
from testbed.twin.traffic import load_twin_profile, parse_twin_profile
from testbed.twin.world import SumoWorld, WorldError, density_class

PROFILES = Path(__file__).resolve().parents[2] / "profiles" / "twin"


def run_frames(intersection, density, seed, steps, end_s=None):
    with SumoWorld(intersection, density, seed=seed, end_s=end_s or steps / 10 + 1) as w:
        frames = [w.step() for _ in range(steps)]
        counts = np.array([w.objects_in_area(f) for f in frames])
        return w, frames, counts


# -- networks -------------------------------------------------------------------------------------


def test_network_builds_once_and_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("LDT_CACHE_DIR", str(tmp_path))
    path = build_network("intersection-1")
    assert path.is_file() and tmp_path in path.parents
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]

    def no_netconvert(*a, **k):
        raise AssertionError("netconvert ran again")

    monkeypatch.setattr(network_mod.subprocess, "run", no_netconvert)
    assert build_network("intersection-1") == path
    assert junction_centre(path) == (0.0, 0.0)


def test_unknown_network_is_refused():
    with pytest.raises(network_mod.NetworkError, match="intersection-1"):
        build_network("no-such-junction")


def test_the_two_networks_differ():
    import sumolib

    nets = {n: sumolib.net.readNet(str(build_network(f"intersection-{n}"))) for n in (1, 2)}
    info = {}
    for n, net in nets.items():
        centre = max(net.getNodes(), key=lambda nd: len(nd.getIncoming()))
        road_lanes = [sum(1 for lane in e.getLanes() if lane.allows("passenger")) for e in centre.getIncoming()]
        bearings = sorted(math.degrees(math.atan2(e.getFromNode().getCoord()[1], e.getFromNode().getCoord()[0])) % 360
                          for e in centre.getIncoming())
        gaps = [(b - a) for a, b in zip(bearings, bearings[1:] + [bearings[0] + 360])]
        info[n] = dict(type=centre.getType(), lanes=road_lanes, gaps=gaps,
                       speed=max(e.getSpeed() for e in centre.getIncoming()))
    assert info[1]["type"] == "priority_stop" and info[2]["type"] == "priority"  # both unsignalised
    assert info[1]["lanes"] == [1, 1, 1, 1] and info[2]["lanes"] == [2, 2, 2, 2]
    assert all(abs(g - 90) < 1 for g in info[1]["gaps"])  # orthogonal
    assert max(abs(g - 90) for g in info[2]["gaps"]) > 10  # skewed
    assert info[1]["speed"] == pytest.approx(20 / 3.6, abs=0.05) and info[2]["speed"] > info[1]["speed"]
    # zebra crossings on every arm of #1
    assert build_network("intersection-1").read_text().count('function="crossing"') == 4


# -- traffic --------------------------------------------------------------------------------------


def test_same_seed_same_frames_other_seed_differs():
    runs = [run_frames(1, "middle", seed, 300)[1] for seed in (5, 5, 6)]

    def same(a: list[GroundTruthFrame], b: list[GroundTruthFrame]) -> bool:
        return all(fa.sumo_id == fb.sumo_id and all(np.array_equal(getattr(fa, k), getattr(fb, k)) for k in
                                                    ("x", "y", "yaw", "v", "v_lat", "category", "true_direction"))
                   for fa, fb in zip(a, b))

    assert sum(len(f) for f in runs[0]) > 300
    assert same(runs[0], runs[1])
    assert not same(runs[0], runs[2])


# Each density's 10-minute run must spend most frames in its class. The profiles are calibrated
# with the class's mean count near the middle of its band (measured: >= 0.65 of frames in class
# for seeds 1-3); the bound (modal class, >= 50 %) leaves room for another seed's fluctuation.
@pytest.mark.parametrize("intersection", [1, 2])
def test_each_density_reaches_its_class(intersection):
    for density in ("low", "middle", "high"):
        _, _, counts = run_frames(intersection, density, 11, 6000)
        classes = [density_class(int(c)) for c in counts]
        share = {k: classes.count(k) / len(classes) for k in ("low", "middle", "high")}
        assert max(share, key=share.get) == density, (density, share)
        assert share[density] >= 0.5, (density, share)


def collect(intersection, density, seed, steps):
    """Per vehicle: first/last frame data, for movement and heading checks."""
    with SumoWorld(intersection, density, seed=seed, end_s=steps / 10 + 1) as w:
        seen: dict[str, dict] = {}
        last_frame = {}
        frames_with = {"pedestrian": 0, "bicycle": 0}
        for _ in range(steps):
            f = w.step()
            for name in frames_with:
                frames_with[name] += int(np.any(f.category == CATEGORY_CODE[name]))
            for i, sid in enumerate(f.sumo_id):
                rec = seen.setdefault(sid, dict(first_yaw=f.yaw[i], dirs=set(), first=f.frame))
                rec["last_yaw"] = f.yaw[i]
                rec["dirs"].add(int(f.true_direction[i]))
                last_frame[sid] = f.frame
        return w, seen, last_frame, frames_with


@pytest.mark.parametrize("intersection", [1, 2])
def test_every_movement_appears_and_true_direction_matches_route(intersection):
    w, seen, last_frame, _ = collect(intersection, "high", 4, 4000)
    routes = w.demand.route_of
    observed = {(routes[s][0], w.demand.movement_of[s]) for s in seen if s in routes}
    expected = {(m.incoming, m.movement) for m in w.layout.movements}
    assert len(expected) == 12 and observed == expected
    checked = 0
    for sid, rec in seen.items():
        if sid not in routes or rec["first"] == 0 or last_frame[sid] > 3990:  # a whole drive only
            continue
        assert rec["dirs"] == {DIRECTION_CODE[w.demand.movement_of[sid]]}
        turn = math.degrees((rec["last_yaw"] - rec["first_yaw"] + math.pi) % (2 * math.pi) - math.pi)
        want = {"straight": 0.0, "left": 90.0, "right": -90.0}[w.demand.movement_of[sid]]
        assert abs(turn - want) < 40, (sid, w.demand.movement_of[sid], turn)
        checked += 1
    assert checked > 50


def test_pedestrians_cyclists_and_parked_vehicle_at_intersection_1():
    with SumoWorld(1, "middle", seed=2, end_s=300) as w:
        rx, ry = w.intersection.rsu_xy
        peds_in_area = bikes = parked_frames = run = longest_run = 0
        parked_xy = None
        behind: dict[str, float] = {}
        passed = []
        for _ in range(3000):
            f = w.step()
            inside = (f.x - w.intersection.centre_rsu[0]) ** 2 + (f.y - w.intersection.centre_rsu[1]) ** 2 < 100
            peds_in_area += int(np.any(inside & (f.category == CATEGORY_CODE["pedestrian"])))
            bikes += int(np.any(f.category == CATEGORY_CODE["bicycle"]))
            if not f.parked.any():
                behind.clear()
                run = 0
                continue
            parked_frames += 1
            run += 1
            longest_run = max(longest_run, run)
            k = int(np.flatnonzero(f.parked)[0])
            assert f.sumo_id[k].startswith("parked.") and f.v[k] < 0.01
            assert f.true_direction[k] == DIRECTION_CODE["unknown"]
            parked_xy = (f.x[k] + rx, f.y[k] + ry)
            for i, sid in enumerate(f.sumo_id):
                if not sid.startswith("veh."):
                    continue
                x, y = f.x[i] + rx, f.y[i] + ry
                if abs(y - parked_xy[1]) < 4 and 0 < x < parked_xy[0] - 5:
                    behind[sid] = y
                elif sid in behind and x > parked_xy[0] + 5:
                    passed.append(sid)
                    behind.pop(sid)
                elif sid in behind and abs(x - parked_xy[0]) < 1:
                    # alongside the stopped car: swerved away from the kerb (north of the centreline in
                    # left-hand traffic, south in right-hand) by at least its width
                    assert (parked_xy[1] - y) * math.copysign(1.0, parked_xy[1]) > 1.8, (sid, y, parked_xy)
        assert peds_in_area > 100 and bikes > 100
        # a drop-off: stops of 10-40 s (the profile's duration_s), then the car drives on
        assert parked_frames > 300 and parked_xy is not None and longest_run <= 401
        assert 18 < parked_xy[0] < 27  # just past the junction on C2E
        assert len(passed) >= 2


def test_yaw_and_velocity_conventions():
    with SumoWorld(1, "middle", seed=1, end_s=200) as w:
        rx, ry = w.intersection.rsu_xy
        keep = 1.0 if w.profile.traffic_side == "left" else -1.0  # the side of the centreline lanes lie on
        prev = None
        east, north, checked = [], [], 0
        for _ in range(1500):
            f = w.step()
            for i, sid in enumerate(f.sumo_id):
                if not sid.startswith("veh.") or f.v[i] < 2:
                    continue
                x, y = f.x[i] + rx, f.y[i] + ry
                if x < -20 and 0 < keep * y < 3.5:  # on W2C, heading east
                    east.append(f.yaw[i])
                if y < -20 and 0 < -keep * x < 3.5:  # on S2C, heading north
                    north.append(f.yaw[i])
                if prev is not None and sid in prev and abs(f.v_lat[i]) < 0.05:
                    j = prev[sid]
                    dx, dy = (f.x[i] - j[0]) / 0.1, (f.y[i] - j[1]) / 0.1
                    speed = math.hypot(dx, dy)
                    if speed > 2 and abs(x) > 12 and abs(y) > -1:
                        # the position moves along the yaw at about v
                        off = abs(math.atan2(dy, dx) - f.yaw[i])
                        assert off < 0.1 or abs(off - 2 * math.pi) < 0.1
                        assert speed == pytest.approx(f.v[i], abs=0.6)
                        checked += 1
            prev = {sid: (f.x[i], f.y[i]) for i, sid in enumerate(f.sumo_id)}
        assert len(east) > 20 and len(north) > 20 and checked > 100
        assert np.allclose(east, 0.0, atol=0.1) and np.allclose(north, math.pi / 2, atol=0.1)
        assert np.all(np.abs(f.v - np.hypot(f.v_lon, f.v_lat)) < 1e-9)


def test_frame_basics_and_close_twice():
    w = SumoWorld(2, "mixed", seed=1, end_s=30)
    f = w.step()
    assert f.frame == 0 and f.t == 0.0 and len(f) > 0  # the warm-up already ran
    assert w.intersection.name == "intersection-2" and w.intersection.number == 2
    assert w.intersection.lane_width_m == pytest.approx(3.25)
    with pytest.raises(WorldError, match="already open"):
        SumoWorld(1, "low", seed=1)
    w.close()
    w.close()
    assert w.closed and w.run_dir is None
    with pytest.raises(WorldError, match="closed"):
        w.step()
    with SumoWorld(1, "low", seed=1, end_s=5) as w2:  # libsumo is free again
        assert w2.step().frame == 0


def test_traci_backend_gives_the_same_frames():
    _, a, _ = run_frames(1, "middle", 4, 100)
    with SumoWorld(1, "middle", seed=4, backend="traci", end_s=11) as w:
        b = [w.step() for _ in range(100)]
    assert [f.sumo_id for f in a] == [f.sumo_id for f in b]
    assert all(np.allclose(fa.x, fb.x) and np.allclose(fa.yaw, fb.yaw) for fa, fb in zip(a, b))


def test_sumo_start_failure_names_the_file(monkeypatch):
    import testbed.twin.world as world

    real = world.generate_demand

    def broken(*args, **kwargs):
        demand = real(*args, **kwargs)
        demand.path.write_text("<routes><vehicle id='x' depart='0' route='nowhere'/></routes>")
        return demand

    monkeypatch.setattr(world, "generate_demand", broken)
    with pytest.raises(WorldError, match=r"demand\.rou\.xml: .*nowhere") as err:
        SumoWorld(1, "low", seed=1)
    monkeypatch.undo()
    kept = Path(str(err.value).split(" and ")[1].split(":")[0])
    assert kept.is_file()
    import shutil

    shutil.rmtree(kept.parent)
    with SumoWorld(1, "low", seed=1, end_s=5) as w:  # nothing left open
        w.step()


# -- profiles -------------------------------------------------------------------------------------


def profile_data(n=1):
    return yaml.safe_load((PROFILES / f"intersection-{n}.yaml").read_text())


def test_shipped_profiles_load():
    for n in (1, 2):
        p = load_twin_profile(f"intersection-{n}")
        assert p.network == f"intersection-{n}" and set(p.traffic.densities) == {"low", "middle", "high"}


def test_profile_validation_errors():
    data = profile_data()
    data["perception"] = {}
    parse_twin_profile(data, "x.yaml")  # the perception section is another module's: accepted

    bad = profile_data()
    bad["colour"] = "red"
    with pytest.raises(ProfileError, match=r"x\.yaml: colour: unknown key; allowed here: .*perception"):
        parse_twin_profile(bad, "x.yaml")

    bad = profile_data()
    bad["traffic"]["densities"]["extreme"] = {"vehicles_per_h": 5000}
    with pytest.raises(ProfileError,
                       match=r"traffic\.densities\.extreme: unknown key; allowed here: low, middle, high"):
        parse_twin_profile(bad, "x.yaml")

    bad = profile_data()
    bad["traffic"]["mixed"]["cycle"] = ["low", "rush"]
    with pytest.raises(ProfileError, match=r"traffic\.mixed\.cycle"):
        parse_twin_profile(bad, "x.yaml")

    bad = profile_data()
    bad["traffic"]["drivers"]["normal"]["sigma"] = 1.5
    with pytest.raises(ProfileError,
                       match=r"traffic\.drivers\.normal\.sigma: 1\.5 is out of range; allowed: >= 0 and <= 1"):
        parse_twin_profile(bad, "x.yaml")

    bad = profile_data()
    bad["rsu"]["x_m"] = "corner"
    with pytest.raises(ProfileError, match=r"rsu\.x_m: expected a number"):
        parse_twin_profile(bad, "x.yaml")

    with pytest.raises(WorldError, match="allowed: low, middle, high, mixed"):
        SumoWorld(1, "extreme", seed=0)


def test_profile_edges_are_checked_against_the_network(tmp_path):
    data = profile_data()
    data["traffic"]["approaches"]["X2C"] = {"share": 0.1, "straight": 1.0}
    path = tmp_path / "broken.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ProfileError, match=r"broken\.yaml: traffic\.approaches\.X2C: not an edge into the junction"):
        SumoWorld(str(path), "low", seed=0)
