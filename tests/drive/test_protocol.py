"""The HiL matrix's protocol: seeds disjoint from training, distinct starts, seed sets, completion, the verdict."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed.bundles.manifest import manifest_sha256
from testbed.drive.experiment import MatrixSpec, run_matrix, summarize, with_agent_bundle
from testbed.drive.protocol import (
    HIL_SEED_MIN,
    check_traffic_sides,
    check_world_seed,
    distinct_starts,
    recorded_world_seeds,
    resolve_agent,
    verdict,
)
from testbed.errors import UserError
from tests.drive.seed_bundles import seed_bundle


def test_distinct_starts_skip_duplicates_and_count_them():
    """Seeds 3 and 4 start on one frame (as route #1 middle's runs 3 and 4 did at 158.3 s), and so do 6 and
    2: both later ones are skipped, counted, and seeds 10 and 11 make up the 10 starts."""
    key = {k: float(100 + k) for k in range(40)}
    key[4], key[6] = key[3], key[2]
    asked = []

    def keys(seeds):
        asked.append(list(seeds))
        return {k: key[k] for k in seeds}

    got = distinct_starts(10, keys)
    assert got.episode_seeds == (0, 1, 2, 3, 5, 7, 8, 9, 10, 11)
    assert got.duplicates == ((4, 103.0, 3), (6, 102.0, 2)) and got.searched == 12
    assert len(set(got.start_keys)) == 10
    assert asked == [list(range(10)), list(range(10, 20))]  # a batch, then more
    d = got.to_dict()
    assert d["duplicates_removed"] == 2 and d["distinct"] == 10
    # a world with fewer distinct starts than runs: the search stops, and says how many it found
    few = distinct_starts(5, lambda seeds: {k: float(k % 3) for k in seeds}, max_seeds=20)
    assert few.episode_seeds == (0, 1, 2) and few.searched == 20 and len(few.duplicates) == 17


def test_hil_seeds_are_disjoint_from_training_seeds(tmp_path):
    with pytest.raises(UserError, match=f"world seeds >= {HIL_SEED_MIN}"):
        MatrixSpec(seed=0, mode="fast")
    assert MatrixSpec(mode="fast").seed == 1000
    # a bundle whose manifest records the world seeds its training used (any key naming a world_seed)
    m = {"seed": 3, "world_seeds": {"dataset": [0, 1], "evaluation": 0}, "evaluation": {"eval_world_seed": 1000}}
    assert recorded_world_seeds(m) == {0, 1, 1000}  # the training seed "seed" is not a world seed
    # evaluation emptied: the shipped bundle's own figures name the world seeds of its training (0, 11, ...)
    b = seed_bundle(tmp_path / "b", 3, notes="", world_seeds={"evaluation": [1000, 1001]}, evaluation={})
    bundles = {"local1": resolve_agent("local1", b)}
    assert bundles["local1"][0].world_seeds == (1000, 1001)
    with pytest.raises(UserError, match="records world seed 1001"):
        check_world_seed(1001, bundles)
    check_world_seed(1002, bundles)
    out = tmp_path / "m"
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=1, mode="fast",
                      seed=1000, agent_paths=(("local1", str(b)),))
    with pytest.raises(UserError, match="records world seed 1000"):
        run_matrix(spec, out, progress=False)
    assert not out.exists()  # refused before anything was written


def test_a_folder_of_seed_bundles_is_one_agent(tmp_path, monkeypatch):
    runs = tmp_path / "runs" / "lambda-0.05"
    for s in (4, 1):
        seed_bundle(runs / f"seed_{s}" / "bundle", s)
    got = resolve_agent("local1", tmp_path / "runs")
    assert [b.train_seed for b in got] == [1, 4]
    # --agent local1=runs: relative to where the command runs, not to the repository
    monkeypatch.chdir(tmp_path)
    spec = MatrixSpec(mode="fast", agents=("local1",), agent_paths=(("local1", "runs"),))
    assert [b.train_seed for b in spec.bundles()["local1"]] == [1, 4]
    assert MatrixSpec.from_dict(spec.to_dict()) == spec
    bad = tmp_path / "mixed"
    seed_bundle(bad / "a", 1)
    seed_bundle(bad / "b", 1)
    with pytest.raises(UserError, match="distinct training seed"):
        resolve_agent("local1", bad)
    shutil.rmtree(bad / "b")
    seed_bundle(bad / "b", 2, **{"lambda": 0.5})
    with pytest.raises(UserError, match="mix lambdas"):
        resolve_agent("local1", bad)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no agent bundle"):
        resolve_agent("local1", tmp_path / "empty")
    # networked: each test's RSU serves its seed's bundle (the matrix: tests/drive/test_networked.py)
    spec = MatrixSpec(agent_paths=(("local1", str(tmp_path / "runs")),))
    base = {"rsus": [{}], "cavs": [{}]}
    for b in spec.bundles_of("local1"):
        data = with_agent_bundle(base, spec, "local1", b.train_seed)
        assert Path(data["rsus"][0]["agents"]) / data["cavs"][0]["agent"] == Path(b.path)
    with pytest.raises(UserError, match="no bundle of training seed 9"):
        with_agent_bundle(base, spec, "local1", 9)
    with pytest.raises(UserError, match="local<N>"):
        MatrixSpec(mode="fast", agents=("mine",), agent_paths=(("mine", str(tmp_path / "runs")),))
    # the matrix with a seed set: tests/drive/test_experiment.py's quick matrix


def _rows(agent, run, density="low", **kw):
    row = {"route": 1, "density": density, "run": run, "agent": agent, "mode": "networked", "experiment": "hil",
           "mean_safety": 0.9, "normalized_reward": 0.8, "travel_time_s": 5.0, "completed": True, "timed_out": False,
           "collisions": 0, "near_misses": 0, "min_ttc_s": 3.0, "pass_started": True}
    return row | kw


def test_completion_is_over_tests_with_a_pass_and_travel_time_keeps_every_pass():
    """Four starts; at run 3 nobody reached the range (no pass: excluded from completion and counted, not a
    failure of both agents). The planner times out at run 2 (60 s): the old comparison over pairs where both
    completed loses it; the Kaplan-Meier median keeps it as censored."""
    rows = [_rows("local1", k, travel_time_s=4.0) for k in range(3)]
    rows += [_rows("conventional", 0, travel_time_s=6.0), _rows("conventional", 1, travel_time_s=7.0),
             _rows("conventional", 2, travel_time_s=60.0, completed=False, timed_out=True)]
    rows += [_rows(a, 3, pass_started=False, completed=False, mean_safety=None, travel_time_s=None,
                   normalized_reward=None) for a in ("local1", "conventional")]
    s = summarize(pd.DataFrame(rows)).set_index("density").loc["pooled"]
    assert s["completed_local"] == 1.0 and s["completed_conventional"] == pytest.approx(2 / 3)
    assert s["no_pass_local"] == 1 and s["no_pass_conventional"] == 1 and s["passes_local"] == 3
    assert s["pairs"] == 3 and s["travel_time_pairs"] == 2
    assert s["km_median_local"] == 4.0 and s["km_median_conventional"] == 7.0  # 6, 7, 60+: S(7) = 1/3
    assert s["censor_cap_s"] == 60.0 and s["logrank_z"] > 0  # the local agent completes sooner
    # the old rule (a no-pass test counts against every agent) would give 3/4 and 2/4


def test_in_replay_the_recordings_objects_running_into_the_ego_are_counted_apart():
    """The replayed recording cannot brake: a waiting planner rear-ended by it has a passive collision,
    counted and shown, but not in the collision rate the verdict reads. Reactive traffic: every collision."""
    rows = []
    for traffic in ("replay", "reactive"):
        rows += [_rows("conventional", k, traffic=traffic, collisions=1, passive_collisions=1) for k in range(4)]
        rows += [_rows("local1", k, traffic=traffic, collisions=int(k == 0), passive_collisions=0) for k in range(4)]
    df = pd.DataFrame(rows)
    replay = summarize(df[df["traffic"] == "replay"]).set_index("density").loc["pooled"]
    assert replay["collision_rate_conventional"] == 0.0 and replay["collision_rate_local"] == 0.25
    assert replay["collisions_conventional"] == 4 and replay["passive_collisions_conventional"] == 4
    reactive = summarize(df[df["traffic"] == "reactive"]).set_index("density").loc["pooled"]
    assert reactive["collision_rate_conventional"] == 1.0 and reactive["collision_rate_diff"] == -0.75


def _summary(route, agent, safety=(1.0, 2.0), coll=(-0.1, 0.0), p=0.01, z=2.5):
    return {"route": route, "agent": agent, "density": "pooled", "safety_ci_lo": safety[0],
            "safety_ci_hi": safety[1], "collision_rate_diff_ci_lo": coll[0], "collision_rate_diff_ci_hi": coll[1],
            "logrank_p": p, "logrank_z": z}


ROUTE_I = {1: 1, 2: 2}


def test_the_verdict_follows_its_rule():
    worse = {"safety": (-3.0, -1.0)}
    none_ = {"safety": (-1.0, 1.0), "p": 0.4, "z": 0.5}
    # both local agents safer and faster at their own intersection, not at the other: supported
    v = verdict([_summary(1, "local1"), _summary(2, "local1", **none_), _summary(2, "local2"),
                 _summary(1, "local2", **none_)], ROUTE_I)
    assert v["claim"] == "supported" and v["agents"]["local1"]["result"] == "supported"
    # local2 less safe at its own intersection: refuted, whatever local1 shows
    v = verdict([_summary(1, "local1"), _summary(2, "local1", **none_), _summary(2, "local2", **worse),
                 _summary(1, "local2", **none_)], ROUTE_I)
    assert v["claim"] == "refuted" and "less safe" in v["agents"]["local2"]["why"][0]
    # more collisions counts as less safe even with a higher safety reward (waiting scores r_safety = 1)
    v = verdict([_summary(1, "local1", coll=(0.02, 0.2)), _summary(2, "local1", **none_)], ROUTE_I)
    assert v["agents"]["local1"]["result"] == "refuted"
    # safer and faster at the other intersection too: "only there" is refuted
    v = verdict([_summary(1, "local1"), _summary(2, "local1")], ROUTE_I)
    assert v["agents"]["local1"]["result"] == "refuted"
    # significantly slower at its own intersection: refuted
    v = verdict([_summary(1, "local1", z=-3.0), _summary(2, "local1", **none_)], ROUTE_I)
    assert v["agents"]["local1"]["result"] == "refuted"
    # nothing significant, or the other intersection missing: undetermined
    v = verdict([_summary(1, "local1", **none_), _summary(2, "local1", **none_)], ROUTE_I)
    assert v["claim"] == "undetermined"
    v = verdict([_summary(1, "local1")], ROUTE_I)
    assert v["claim"] == "undetermined" and "not measured" in v["agents"]["local1"]["why"][0]
    # nan figures (too few pairs) never count as significant
    v = verdict([_summary(1, "local1", safety=(np.nan, np.nan), p=np.nan, z=np.nan),
                 _summary(2, "local1", **none_)], ROUTE_I)
    assert v["claim"] == "undetermined"


def test_an_agent_of_the_other_traffic_side_is_refused_before_the_matrix(tmp_path):
    """A networked CAV refuses a bundle of the other side and drives the planner instead: its rows would be
    the planner's under the agent's name. The matrix refuses it up front, in both modes, naming the bundle."""
    right = seed_bundle(tmp_path / "right", 3, traffic_side="right")
    unsided = seed_bundle(tmp_path / "none", 4)
    m = json.loads((unsided / "manifest.json").read_text())
    del m["traffic_side"]
    m["manifest_sha256"] = manifest_sha256(m)
    (unsided / "manifest.json").write_text(json.dumps(m, indent=2, sort_keys=True))
    for bundle, why in ((right, "was trained for right-hand traffic"), (unsided, "names no traffic side")):
        out = tmp_path / f"m-{bundle.name}"
        spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=1, mode="fast",
                          agent_paths=(("local1", str(bundle)),))
        assert spec.traffic_sides() == {"intersection-1": "left"}
        with pytest.raises(UserError, match=f"agent local1: bundle .*{bundle.name} {why}.*; the twin "
                                            "intersection-1 drives on the left"):
            run_matrix(spec, out, progress=False)
        assert not out.exists()
    # the shipped agents are of the default twins' side: the standard matrix takes them
    spec = MatrixSpec(mode="fast", agents=("local1", "local2", "conventional"))
    check_traffic_sides(spec.bundles(), spec.traffic_sides())
    left = {"local1": resolve_agent("local1", seed_bundle(tmp_path / "left", 5, traffic_side="left"))}
    check_traffic_sides(left, {"intersection-1": "left", "intersection-2": "left"})  # the side asked: no refusal


@pytest.mark.parametrize("argv", [["poc"], ["hil", "--quick"], ["hil", "--quick", "--mode", "fast"]])
def test_poc_and_the_quick_matrix_run_the_agent_they_are_given(tmp_path, monkeypatch, argv):
    """--agent once went unread by ``hil --quick`` (the shipped agent ran instead) and did not exist for
    ``poc``: both now take it into the spec."""
    import testbed.drive.commands as commands
    from testbed.cli import main

    bundle = seed_bundle(tmp_path / "b", 3)
    specs: list = []
    monkeypatch.setattr(commands, "_run", lambda spec, args: specs.append(spec) or 0)
    assert main(["experiment", *argv, "--agent", f"local1={bundle}", "--out", str(tmp_path / "m")]) == 0
    assert specs[0].agent_paths == (("local1", str(bundle.resolve())),)
    assert main(["experiment", *argv, "--agent", "local1", "--out", str(tmp_path / "m")]) == 2  # NAME=PATH asked
