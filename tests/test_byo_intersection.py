"""Issue 19's done-when, first sentence: your own intersection, from a map to an agent on a chosen route.

A third intersection, imported from an OSM file this test writes (a small four-arm junction with a
signal and a zebra crossing, right-hand traffic), is recorded with demand from counts, a dataset is
built from the recording, an agent is trained briefly on a chosen route (``--route S2C-right``) and
evaluated there; the agent is refused on another approach. Every step is the ``ldt`` command a user
types, with ``--twin DIR``.

The dataset is the chosen route's (``agents dataset --route S2C-right``), and ``agents train`` takes the
route and the twin folder from it, so the bundle names the approach without a ``--route`` or
``--twin`` at training.

The same imported twin then goes where only the shipped intersections went: a scenario RSU names it
(``twin: DIR``), the plan carries its network, profile, RSU pose, sensor range and routes, the world
node opens SUMO on its network with its counts' demand, the RSU's agent choice finds an agent trained
there, and the experiment runs a route in it (``--twin 1=DIR``). These checks are cheap (no real-time
run); the real ``ldt run`` on the imported twin, with an agent trained there, is
``test_ldt_run_drives_an_imported_twin_end_to_end`` (``@pytest.mark.slow``: ``pytest -m slow``).

Cost: the one end-to-end test of the chain, so it is in the default run and made cheap: one minute
recorded (half a minute holds no complete right turn), 20 training steps of the smallest net (hidden
8), one evaluation episode, and the training run in this process rather than a spawned worker (the
sweep's own tests cover the worker). Measured figures are in the report of the change that brought it
into the default run; the import's netconvert (~5-12 s cold) is most of what is left.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from testbed.cli import main
from testbed.errors import ProfileError, UserError

LAT0, LON0 = 48.137, 11.575  # a residential crossing; no driving_side tag: right-hand by default


def write_osm(path: Path) -> Path:
    """Four 120 m arms of a residential street (30 km/h, sidewalks) meeting at a signalised node, and a
    zebra crossing 12 m down the south arm."""
    m_lat = 111_320.0
    m_lon = m_lat * math.cos(math.radians(LAT0))
    nodes = {1: (0, 0), 2: (0, 120), 3: (120, 0), 4: (0, -120), 5: (-120, 0), 6: (0, -12)}
    tags = {1: {"highway": "traffic_signals"}, 6: {"highway": "crossing", "crossing": "zebra"}}
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="ldt-testbed test">']
    for i, (x, y) in nodes.items():
        lat, lon = LAT0 + y / m_lat, LON0 + x / m_lon
        t = tags.get(i, {})
        lines.append(f'  <node id="{i}" lat="{lat:.7f}" lon="{lon:.7f}" version="1"' + (">" if t else "/>"))
        if t:
            lines += [f'    <tag k="{k}" v="{v}"/>' for k, v in t.items()] + ["  </node>"]
    for w, nds in {10: [2, 1], 11: [1, 3], 12: [1, 6, 4], 13: [5, 1]}.items():
        lines.append(f'  <way id="{w}" version="1">')
        lines += [f'    <nd ref="{n}"/>' for n in nds]
        lines += [f'    <tag k="{k}" v="{v}"/>' for k, v in
                  {"highway": "residential", "maxspeed": "30", "sidewalk": "both", "name": "Teststrasse"}.items()]
        lines.append("  </way>")
    path.write_text("\n".join(lines + ["</osm>", ""]), encoding="utf-8")
    return path


class _Phases:
    """Wall time per step, printed (pytest -s) to see where the test's time goes."""

    def __init__(self) -> None:
        import time

        self.clock, self.last = time.perf_counter, time.perf_counter()

    def mark(self, name: str) -> None:
        now = self.clock()
        print(f"[byo] {name}: {now - self.last:.1f} s", file=sys.__stderr__)
        self.last = now


#: the training's evaluation among SUMO's own drivers: the default, replayed traffic, first records a
#: 30-minute log of the twin (~20 s here), and what these tests check (the chain's data and refusals)
#: does not depend on the evaluation's traffic (tests/rl/test_eval_traffic.py checks the replay)
REACTIVE_EVAL = ("--eval-traffic", "reactive")

@pytest.fixture
def inline_training(monkeypatch):
    """The training run in this process, not a spawned worker: a worker pays its own torch import and
    start (~10-20 s here), which the sweep's own tests (tests/rl/test_sweep*.py) already cover; what
    this test checks is the chain's data and refusals, which do not depend on the process it trains in."""
    import testbed.rl.sweep as sweep

    real = sweep.make_executor

    def inline(kind, workers, address=None, **local):
        return real(kind, workers, address, **{**local, "pool": "inline"})

    monkeypatch.setattr(sweep, "make_executor", inline)


#: the counts the twin is imported with: most traffic on the route the agent learns, every movement into C2E;
#: ``levels`` scale it per density (the recording at high, the slow run's traffic at low)
COUNTS = {"counts": {"S2C-right": {"car": 1200}, "W2C-straight": {"car": 200}, "N2C-left": {"car": 100}},
          "pedestrians_per_h": 100, "levels": {"low": 0.1, "middle": 0.5, "high": 1.0}}


def import_twin(folder: Path) -> Path:
    """``ldt twin import`` of ``write_osm``'s junction with ``COUNTS`` into ``folder/twin``."""
    osm = write_osm(folder / "junction.osm")
    counts = folder / "counts.yaml"
    counts.write_text(yaml.safe_dump(COUNTS))
    twin = folder / "twin"
    assert main(["twin", "import", str(osm), "--out", str(twin), "--counts", str(counts), "--json"]) == 0
    return twin


@pytest.fixture(scope="module")
def twin_dir(tmp_path_factory) -> Path:
    """One import for the module's tests (netconvert: most of what the cheap checks cost)."""
    return import_twin(tmp_path_factory.mktemp("byo"))


def test_a_map_becomes_a_twin_a_recording_a_dataset_and_an_agent_on_a_chosen_route(twin_dir, tmp_path, capsys,
                                                                                   inline_training):
    T = _Phases()
    twin = twin_dir
    discovered = yaml.safe_load((twin / "discovered.yaml").read_text())
    text = json.dumps(discovered)
    assert "S2C-right" in text and "signal" in text and "cross" in text
    capsys.readouterr()
    T.mark("import")

    log = tmp_path / "rec.parquet"
    assert main(["twin", "record", "--twin", str(twin), "--density", "high", "--minutes", "1", "--out", str(log),
                 "--json"]) == 0
    ds = tmp_path / "s2c-right.npz"  # the chosen route's dataset: its tracks are the egos, the rest is traffic
    capsys.readouterr()
    T.mark("record")
    assert main(["agents", "dataset", str(log), "--twin", str(twin), "--route", "S2C-right", "--out", str(ds),
                 "--json"]) == 0
    built = json.loads(capsys.readouterr().out)
    assert built["route"] == "S2C-right" and built["episodes"] >= 1
    from testbed.rl.dataset import load_dataset

    meta = load_dataset(ds).meta
    assert (meta["approach"], meta["twin"]) == ("S2C", str(twin.resolve()))
    T.mark("dataset")

    # the route and the twin folder come from the dataset: no --route, no --twin
    agent = tmp_path / "agent"
    assert main(["agents", "train", str(ds), "--seeds", "1", "--steps", "20", "--eval-every", "20", "--episodes",
                 "1", "--jobs", "1", "--hidden", "8", "--density", "low", "--out", str(agent),
                 "--runs", str(tmp_path / "runs"), *REACTIVE_EVAL]) == 0
    T.mark("train")
    manifest = json.loads((agent / "manifest.json").read_text())
    assert (manifest["intersection"], manifest["route"], manifest["approach"]) == ("twin", "S2C-right", "S2C")
    assert manifest["traffic_side"] == "right"
    capsys.readouterr()

    assert main(["agents", "eval", str(agent), "--twin", str(twin), "--route", "S2C-right", "--episodes", "1",
                 "--density", "low", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["route"] == "S2C-right" and res["episodes"] == 1 and math.isfinite(res["normalized_reward"])
    T.mark("eval")

    # the same agent on another approach of its twin is refused before any world starts
    assert main(["agents", "eval", str(agent), "--twin", str(twin), "--route", "E2C-right", "--episodes", "1"]) != 0
    assert "was trained for route S2C-right" in capsys.readouterr().err


# ----------------------------------------------------------------------------- ldt run and the experiment
# on the imported twin: the plan, the world's SUMO, the agent choice (cheap: nothing runs in real time)


def write_scenario(path: Path, rsus: list[dict], cavs: list[dict], **top) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({"name": "byo", "rsus": rsus, "cavs": cavs, **top}))
    return path


@pytest.fixture(scope="module")
def planned(twin_dir, tmp_path_factory):
    """A scenario beside the twin folder, naming it by a relative path, and the run's plan."""
    from testbed.nodes.orchestrator import make_plan
    from testbed.runs.scenario import load_scenario

    folder = tmp_path_factory.mktemp("scn")
    scn = write_scenario(folder / "mine.yaml",  # the twin by a path relative to the scenario file's folder
                         [{"id": "rsu-a", "twin": os.path.relpath(twin_dir, folder), "density": "low"}],
                         [{"id": "cav-1", "rsu": "rsu-a", "route": "S2C-right"},
                          {"id": "cav-2", "rsu": "rsu-a", "direction": "left"}])
    s = load_scenario(scn)
    return s, make_plan(s, tmp_path_factory.mktemp("run"))


def test_a_scenario_rsu_on_an_imported_twin_plans_its_network_pose_range_and_routes(twin_dir, planned):
    from testbed.runs.plan import Plan
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import profile_network

    scn, plan = planned
    folder = twin_dir.resolve()
    assert scn.rsus[0].twin == str(folder)
    # route: names approach and movement; a movement alone gets the twin's first approach that has it
    assert [(c.direction, c.approach) for c in scn.cavs] == [("right", "S2C"), ("left", "E2C")]
    rsu = plan.rsus["rsu-a"]
    t, profile = rsu.twin, load_twin_profile(folder)
    assert t.folder == str(folder)
    assert t.profile == rsu.intersection == plan.cavs["cav-1"].intersection == str(folder / "twin.yaml")
    assert t.name == profile.name == rsu.twin_id == "twin"  # what an agent trained there names
    assert Path(t.network) == profile_network(profile) and Path(t.network).is_file()
    assert t.rsu_xy == (profile.rsu.x_m, profile.rsu.y_m) and t.sensor_range_m == profile.rsu.sensor_range_m
    from testbed.nodes.rsu_logic import rsu_map_origin

    assert rsu_map_origin(rsu.intersection) == t.rsu_xy  # the RSU frame's origin every node uses
    assert (t.traffic_side, t.calibration, Path(t.demand).name) == ("right", "intersection-1", "demand.yaml")
    assert {"S2C-right", "E2C-left", "W2C-straight"} <= set(t.routes)
    assert Plan.from_json(plan.to_json()) == plan  # the typed boundary carries it to the nodes


def test_a_shipped_twin_folder_plans_as_its_number(tmp_path):
    from testbed.runs.scenario import load_scenario
    from testbed.twin.folder import shipped_twin_folder

    scn = load_scenario(write_scenario(tmp_path / "s.yaml", [{"id": "r", "twin": str(shipped_twin_folder(2))}],
                                       [{"id": "c", "rsu": "r"}]))
    assert (scn.rsus[0].intersection, scn.rsus[0].twin, scn.cavs[0].approach) == (2, None, None)


@pytest.mark.parametrize("rsu, cav, key, says", [
    ({"twin": "nowhere"}, {}, "rsus[0].twin", "does not exist"),
    ({"twin": "."}, {}, "rsus[0].twin", "has no twin.yaml"),
    ({"twin": "TWIN", "intersection": 1}, {}, "rsus[0].twin", "give intersection or twin, not both"),
    ({"twin": "TWIN"}, {"route": "S2C-uturn"}, "cavs[0].route", "allowed: E2C-left"),
    ({"twin": "TWIN"}, {"approach": "X2C"}, "cavs[0].approach", "allowed: E2C, N2C, S2C, W2C"),
    ({"twin": "TWIN"}, {"route": "S2C-right", "direction": "right"}, "cavs[0].route", "not both"),
    ({"intersection": 1}, {"route": "S2C-uturn"}, "cavs[0].route", "is not a route of intersection 1"),
])
def test_a_bad_twin_or_route_is_refused_on_load_naming_the_key(twin_dir, tmp_path, rsu, cav, key, says):
    from testbed.runs.scenario import load_scenario

    rsu = {k: (str(twin_dir) if v == "TWIN" else v) for k, v in rsu.items()}
    path = write_scenario(tmp_path / "s.yaml", [{"id": "r", **rsu}], [{"id": "c", "rsu": "r", **cav}])
    with pytest.raises(ProfileError) as err:
        load_scenario(path)
    assert f"{path}: {key}:" in str(err.value) and says in str(err.value)


def test_one_rsu_per_imported_twin(twin_dir, tmp_path):
    from testbed.runs.scenario import load_scenario

    path = write_scenario(tmp_path / "s.yaml", [{"id": "a", "twin": str(twin_dir)}, {"id": "b", "twin": str(twin_dir)}],
                          [{"id": "c", "rsu": "a"}])
    with pytest.raises(ProfileError, match=r"rsus\[1\]\.twin: twin .* has an RSU already"):
        load_scenario(path)


def test_the_world_node_drives_the_twins_network_with_its_counts(planned):
    from testbed.nodes.world_node import cav_route, open_world

    _, plan = planned
    t = plan.rsus["rsu-a"].twin
    world = open_world(plan, "rsu-a")
    try:
        argv = world.argv
        assert argv[argv.index("--net-file") + 1] == t.network
        assert argv[argv.index("--route-files") + 1] == str(world.demand.path)
        cars = [v for v in ET.parse(world.demand.path).getroot().iter("vehicle") if v.get("type", "").startswith("car")]
        assert cars  # the counts' movements only: S2C-right, W2C-straight, N2C-left, all out on C2E
        ends = {(r.get("edges").split()[0].split(".")[0], r.get("edges").split()[-1].split(".")[0])
                for v in cars for r in v.iter("route")}
        assert ends <= {("S2C", "C2E"), ("W2C", "C2E"), ("N2C", "C2E")}
        assert world.intersection.sensor_range_m == t.sensor_range_m
        assert world.step() is not None
    finally:
        world.close()
    route = cav_route(plan.cavs["cav-2"].intersection, "left", plan.cavs["cav-2"].approach)
    assert (route.approach, route.direction) == ("E2C", "left")
    changed = dataclasses.replace(plan, rsus={"rsu-a": dataclasses.replace(
        plan.rsus["rsu-a"], twin=dataclasses.replace(t, profile_sha256="0" * 64))})
    with pytest.raises(UserError, match="changed since the run was planned"):
        open_world(changed, "rsu-a")


def test_the_rsu_and_cav_choose_the_agent_whose_manifest_names_this_twin(planned):
    from testbed.bundles.manifest import route_problem
    from testbed.bundles.store import choose_target

    _, plan = planned
    rsu = plan.rsus["rsu-a"]
    mine = {"intersection": "twin", "direction": "right", "approach": "S2C", "traffic_side": "right"}
    shipped = {"intersection": "intersection-1", "direction": "right", "approach": "S2C", "traffic_side": "left"}
    both = {"twin-S2C-right": mine, "intersection-1-right": shipped}
    assert choose_target(both, (rsu.twin_id, "right", "S2C"), traffic_side="right") == "twin-S2C-right"
    assert choose_target({"intersection-1-right": shipped}, (rsu.twin_id, "right", "S2C")) is None
    # the profile path the nodes pass on is not what a manifest names: by it, no agent would ever be chosen
    assert choose_target(both, (rsu.intersection, "right", "S2C")) is None
    # a mismatched agent is refused as at a shipped twin: another movement, or another approach of its own twin
    assert "left movement" in route_problem(mine, "left", "E2C", rsu.twin_id)
    assert "trained for route" in route_problem(mine, "right", "E2C", rsu.twin_id)


def test_the_experiment_runs_a_route_in_a_twin_folder(twin_dir, tmp_path):
    from testbed.drive.commands import _twin_dirs
    from testbed.drive.experiment import MatrixSpec, on_own_twin
    from testbed.drive.networked import load_base, pass_scenario
    from testbed.runs.scenario import parse_scenario

    folder = twin_dir.resolve()
    kw = dict(mode="networked", routes=(1,), densities=("low",), agents=("conventional",), runs=1)
    spec = MatrixSpec(**kw, twins=_twin_dirs([str(twin_dir)]), route_keys=((1, "S2C-right"),))
    assert spec.twins == ((1, str(folder)),) and spec.twin(1) == str(folder / "twin.yaml")
    assert spec.route_of(1).key == "S2C-right" and spec.twin_label(1) == "twin"
    assert spec.routes_driven() == {"#1 twin S2C-right": ("twin", "right", "S2C")}
    assert MatrixSpec.from_dict(spec.to_dict()) == spec
    base, _ = load_base(None)
    data = on_own_twin(pass_scenario(base, 1, "low", "conventional", 0, spec.seed, None, "reactive", "S2C-right"),
                       spec, 1)
    scn = parse_scenario(data)
    assert scn.rsus[0].twin == str(folder) and (scn.cavs[0].direction, scn.cavs[0].approach) == ("right", "S2C")
    without_key = MatrixSpec(**kw, twins=((1, str(twin_dir)),))  # no --route: the twin's first right turn
    assert without_key.route_of(1).key == "E2C-right"
    with pytest.raises(UserError, match=r"--twin 2=.*one twin folder per route"):
        MatrixSpec(**kw, twins=((2, str(twin_dir)),))
    with pytest.raises(UserError, match=r"--twin 1=.*not a twin folder"):
        MatrixSpec(**kw, twins=((1, str(tmp_path)),))
    with pytest.raises(UserError, match="expected N=DIR"):
        _twin_dirs(["one=" + str(twin_dir)])


def test_a_networked_test_serves_an_agent_bundle_of_ones_own(twin_dir, tmp_path):
    """``--agent local1=BUNDLE`` in the networked mode: the test's RSU serves that bundle (its folder's
    parent), and its CAV asks for it by name; before, --agent was the fast mode's only, so a twin of one's
    own could be run networked with the shipped agents alone (and a right-hand twin refuses them)."""
    import shutil

    from testbed.config import REPO_ROOT
    from testbed.drive.experiment import MatrixSpec, on_own_twin, with_agent_bundle
    from testbed.drive.networked import load_base, pass_scenario
    from testbed.runs.scenario import parse_scenario
    from tests.drive.seed_bundles import seed_bundle

    mine = tmp_path / "bundles" / "mine-S2C-right"  # a real bundle, copied: the scenario only names it
    shutil.copytree(REPO_ROOT / "agents" / "intersection-1-right", mine)
    kw = dict(mode="networked", routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=1,
              twins=((1, str(twin_dir)),), route_keys=((1, "S2C-right"),))
    spec = MatrixSpec(**kw, agent_paths=(("local1", str(mine)),))
    base, _ = load_base(None)
    data = pass_scenario(base, 1, "low", "local1", 0, spec.seed, None, "reactive", "S2C-right")
    scn = parse_scenario(with_agent_bundle(on_own_twin(data, spec, 1), spec, "local1"))
    assert (scn.rsus[0].agents, scn.cavs[0].agent) == (str(mine.parent), "mine-S2C-right")
    assert with_agent_bundle(data, spec, "conventional") == data
    # a folder of two seeds' bundles: each seed's test has its RSU serve that seed's bundle
    seed_bundle(mine.parent / "mine-2", 2)
    seeds = MatrixSpec(**kw, agent_paths=(("local1", str(mine.parent)),))
    served = set()
    for b in seeds.bundles_of("local1"):
        got = parse_scenario(with_agent_bundle(on_own_twin(data, seeds, 1), seeds, "local1", b.train_seed))
        served.add((got.rsus[0].agents, got.cavs[0].agent))
    assert served == {(str(mine.parent), "mine-S2C-right"), (str(mine.parent), "mine-2")}


def test_every_command_that_takes_intersection_takes_twin():
    import argparse

    from testbed.cli import build_parser

    seen, missing = [], []

    def walk(parser: argparse.ArgumentParser, path: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, f"{path} {name}")
        opts = {o for a in parser._actions for o in a.option_strings}
        if "--intersection" in opts or "--route" in opts and "--routes" in opts or path.endswith("poc"):
            seen.append(path)
            if "--twin" not in opts:
                missing.append(path)

    walk(build_parser(), "ldt")
    assert len(seen) >= 12 and "ldt experiment hil" in seen and "ldt experiment poc" in seen
    assert not missing, f"without --twin: {missing}"


# ----------------------------------------------------------------------------- the real run (slow)


@pytest.mark.slow
def test_ldt_run_drives_an_imported_twin_end_to_end(tmp_path, capsys, inline_training):
    """``ldt run`` of a scenario whose RSU watches the imported twin, with an agent trained there: the run
    completes, the world is the twin's SUMO, the RSU serves that agent, the CAV downloads, verifies and
    drives with it through the local range. Slow (a minute of recording and training, then a real-time
    run): ``pytest -m slow``."""
    from testbed.runs.reader import open_run

    T = _Phases()
    twin = import_twin(tmp_path)
    log, ds = tmp_path / "rec.parquet", tmp_path / "ds.npz"
    assert main(["twin", "record", "--twin", str(twin), "--density", "high", "--minutes", "1", "--out", str(log),
                 "--json"]) == 0
    assert main(["agents", "dataset", str(log), "--twin", str(twin), "--route", "S2C-right", "--out", str(ds),
                 "--json"]) == 0
    agents = tmp_path / "agents"  # the RSU's bundle folder: this twin's agent only
    agents.mkdir()
    assert main(["agents", "train", str(ds), "--seeds", "1", "--steps", "20", "--eval-every", "20", "--episodes",
                 "1", "--jobs", "1", "--hidden", "8", "--density", "low", "--out", str(agents / "twin-S2C-right"),
                 "--runs", str(tmp_path / "runs"), *REACTIVE_EVAL]) == 0
    T.mark("chain")
    scn = write_scenario(tmp_path / "scn" / "byo.yaml",
                         [{"id": "rsu-a", "twin": "../twin", "density": "low", "agents": str(agents)}],
                         [{"id": "cav-1", "rsu": "rsu-a", "route": "S2C-right", "drive": "closed",
                           "start_before_m": 40.0}],
                         duration_s=40, warmup_s=10, drive={"end_after_pass_s": 1.0})
    run_dir = tmp_path / "run"
    capsys.readouterr()
    rc = main(["run", str(scn), "--out", str(run_dir), "--no-progress", "--json"])
    T.mark("ldt run")
    out = json.loads(capsys.readouterr().out)
    print(json.dumps({k: out["summary"].get(k) for k in ("world", "passes", "downloads")}, default=str),
          file=sys.__stderr__)
    assert rc == 0 and out["status"] == "completed"
    run = open_run(run_dir)
    assert run.plan.rsus["rsu-a"].twin.folder == str(twin.resolve())
    world_log = (run_dir / "logs" / "world-rsu-a.log").read_text()
    assert f"SUMO twin of twin twin ({twin.resolve()})" in world_log
    # the cloud's plan names the twin by its profile path; the RSU prefetched the agent its manifest names
    assert "cloud plan: prefetched ['twin-S2C-right']" in (run_dir / "logs" / "rsu-a.log").read_text()
    downloads = run.table("downloads")
    assert list(downloads["name"]) == ["twin-S2C-right"] and bool(downloads["ok"].iloc[0]), downloads.to_dict("records")
    passes = run.table("passes")
    # the pass itself: the local agent drives it when CP is fresh (a stalled RSU on a loaded host leaves the
    # planner driving: local_steps is printed, not asserted)
    assert bool(passes["started"].iloc[0]) and passes["ended_by"].iloc[0] != "never reached the local range"
    print(f"[byo] pass: {passes.iloc[0][['ended_by', 'local_steps', 'travel_time_s']].to_dict()}",
          file=sys.__stderr__)
