"""The networked experiment: real-time passes over the links, measured by the world on ground truth.

Each ``ldt run`` here is a real-time pass (8-25 s of drive); the matrix test runs two of them.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest
from scipy.stats import binom

from testbed.drive.experiment import POC, MatrixSpec, load_results, run_matrix, summarize
from testbed.drive.networked import load_base, pass_scenario
from testbed.errors import ProfileError, UserError
from testbed.nodes.orchestrator import run_scenario
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table


def test_quick_networked_matrix_end_to_end_and_resume(tmp_path):
    """Local #1 and the conventional planner through route #1 at low density, in real time."""
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=1, max_pass_s=8.0)
    df = run_matrix(spec, tmp_path, progress=False)
    assert len(df) == 2 and (df["mode"] == "networked").all() and (df["run_status"] == "completed").all()
    rows = {r["agent"]: r for r in df.to_dict(orient="records")}
    local, conv = rows["local1"], rows["conventional"]
    # the agent arrived over the links, verified, before the ego reached 15 m, and then drove
    assert local["agent_bundle"] == "intersection-1-right" and local["download_ok"] and local["download_before_range"]
    assert local["pass_started"] and local["steps"] > 10
    # inside 15 m the agent drives every step whose CP is fresh; the CAV steps ~93 ms after the last CP
    # arrived (the world's phase), so each lost CP datagram costs one step on the planner. wifi-5ghz
    # loses 2.7 % in Gilbert-Elliott bursts of ~2 (profiles/links/wifi-5ghz.yaml): at most the 99.9 %
    # quantile of Binomial(steps, 2 x 2.7 %), the doubling covering the bursts' overdispersion
    allowed = int(binom.ppf(0.999, local["steps"], 2 * 0.027))
    assert local["local_steps"] >= local["steps"] - allowed, (local["local_steps"], local["steps"], allowed)
    # the conventional planner: no download, never the agent
    assert conv["local_steps"] == 0 and pd.isna(conv["download_ok"]) and conv["pass_started"]
    for r in (local, conv):
        assert r["start_density_class"] == "low" and r["start_matched"]
        assert r["cp_sent"] >= r["steps"] - 1 and r["cp_received"] <= r["cp_sent"]
        # wifi-5ghz loses ~2.5 % of CP datagrams; a session that opens deaf costs ~4 more (docs/nodes.md)
        assert r["cp_pdr"] >= 0.75
        assert 5.0 < r["cp_latency_ms_p50"] < 12.0  # the link's ~6.6 ms plus the middleware's own
        assert r["inference_ms_p99"] > 0 and r["control_misses"] <= 2
        assert r["collisions"] == 0 and r["drive_collisions"] == 0
    # the pass ends by leaving the range or at the 8 s cap (whether this agent completes at this start is the
    # agent's business, not the pipeline's: tests do not depend on the shipped agents driving well)
    for r in (local, conv):
        assert r["completed"] or r["timed_out"] or r["ended_by"] == "left the range", r["ended_by"]
        assert 0 < r["travel_time_s"] <= 8.0 + 0.11
    # run k of both agents met the same traffic; the search is the fast mode's (same seeded time, same
    # density rule), each mode waiting for its own start spot to be free: both starts lie in the search's
    # window, a few seconds apart either way (seed 1000: 196.2 s networked, 198.8 s fast)
    starts = []
    for r in (local, conv):
        (p,) = read_table(r["run_dir"], "passes").to_dict(orient="records")
        starts.append((p["start_start_time_s"], p["start_objects_in_area"]))
    from testbed.rl.env import LocalDrivingEnv, start_search

    (episode,) = json.loads((tmp_path / "cells" / "route-1-low.starts.json").read_text())["episode_seeds"]
    assert local["episode_seed"] == conv["episode_seed"] == episode and local["world_seed"] == spec.seed >= 1000
    with LocalDrivingEnv(1, density="low", seed=spec.seed) as env:
        fast = env.start_info(episode)
        t0, wanted = start_search(spec.seed, episode, "low", env.world.profile.traffic, env.config, env.dt)
    assert starts[0] == starts[1] and wanted == "low"
    for t in (fast["start_time_s"], starts[0][0]):
        assert t0 <= t <= t0 + env.config.max_start_search_s + 0.11, (t0, t)
    assert (tmp_path / "fig-route-1.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "matrix.json").read_text())["mode"].startswith("networked")
    # resume: nothing left to run, no new run folder
    before = sorted(p.name for p in (tmp_path / "runs").iterdir())
    again = run_matrix(spec, tmp_path, progress=False)
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == before and len(again) == 2


def _stopped_car_scenario(**over) -> dict:
    data = {
        "name": "stopped-car", "seed": 3, "duration_s": 11.0, "warmup_s": 5.0,
        "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
        "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 45.0, "drive": "closed",
                  "agent": "none", "stopped_car_m": 30.0}],
        "cp": {"probe_seconds": 0.0},
    }
    data.update(over)
    return data


def test_a_collision_is_detected_and_counted(tmp_path):
    """A broken-down car 30 m ahead: the planner stops behind it; a CAV process frozen (SIGSTOP) for
    3 s at 20 km/h leaves the ego on its last command, and it runs into the car."""
    calm = run_scenario(parse_scenario(_stopped_car_scenario(), "calm.yaml"), tmp_path / "calm", progress=False)
    assert calm.status == "completed", calm.error
    (p,) = calm.summary["passes"]
    assert p["drive_collisions"] == 0 and calm.summary["world"]["ego_collision_partners"] == []
    ticks = read_table(calm.run_dir, "world_ticks").sort_values("frame")
    assert ticks["v_r"].iloc[-20:].max() <= 0.5  # it waits behind the car (the planner may inch, 0.15 m/s)

    crash = run_scenario(parse_scenario(_stopped_car_scenario(
        faults=[{"kind": "stall", "at_s": 4.0, "node": "cav-1", "duration_s": 3.0}]), "crash.yaml"),
        tmp_path / "crash", progress=False)
    assert crash.status == "completed", crash.error
    (p,) = crash.summary["passes"]
    assert p["drive_collisions"] == 1 and p["drive_collided_with"] == "cav-1.stopped-car"
    assert "cav-1.stopped-car" in crash.summary["world"]["ego_collision_partners"]  # SUMO saw it too
    assert crash.summary["world"]["control_deadline_misses"] >= 20  # the 3 s stall: 30 steps held


def test_the_scenario_can_force_an_agent_or_none(tmp_path):
    base, _ = load_base()
    data = pass_scenario(base, 1, "low", "local2", 4, seed=0)
    assert data["cavs"][0]["agent"] == "intersection-2-right" and data["cavs"][0]["episode"] == 4
    assert data["rsus"][0]["intersection"] == 1 and data["drive"]["end_after_pass_s"] == 1.0
    assert pass_scenario(base, 2, "high", "conventional", 0, seed=0)["cavs"][0]["agent"] == "none"
    replay = pass_scenario(base, 1, "low", "local1", 0, seed=1000, traffic="replay")
    assert replay["rsus"][0]["traffic"] == "replay" and "traffic" not in data["rsus"][0]
    assert parse_scenario(replay).rsus[0].traffic == "replay"
    parse_scenario(data)
    bad = pass_scenario(base, 1, "low", "local1", 0, seed=0)
    bad["cavs"][0]["agent"] = "intersection-9-left"
    with pytest.raises(UserError, match=r"cavs\[0\]\.agent.*intersection-9-left"):
        run_scenario(parse_scenario(bad, "bad.yaml"), tmp_path / "bad", progress=False)
    scripted = _stopped_car_scenario()
    scripted["cavs"][0]["drive"] = "scripted"
    with pytest.raises(ProfileError, match=r"cavs\[0\]\.stopped_car_m.*closed-loop"):
        parse_scenario(scripted, "s.yaml")
    with pytest.raises(ProfileError, match=r"drive\.max_pas"):
        parse_scenario(_stopped_car_scenario(drive={"max_pas_s": 3}), "s.yaml")


def test_a_networked_test_meets_the_fast_modes_world_seed(tmp_path):
    """The RSU's twin takes the matrix's world seed, not the scenario seed x 1000 (which made seed 1000's
    networked traffic seed 1,000,000's: its start 60.2 s against the fast mode's 198.8 s)."""
    from testbed.nodes.orchestrator import make_plan

    base, _ = load_base()
    data = pass_scenario(base, 1, "low", "local1", 0, seed=1000)
    plan = make_plan(parse_scenario(data), tmp_path)
    assert [r.seed for r in plan.rsus.values()] == [1000]
    del data["rsus"][0]["world_seed"]  # a scenario without it keeps the old derivation
    assert [r.seed for r in make_plan(parse_scenario(data), tmp_path / "b").rsus.values()] == [1000 * 1000]
    data["rsus"][0]["world_seed"] = -1
    with pytest.raises(ProfileError, match=r"rsus\[0\]\.world_seed"):
        parse_scenario(data, "w.yaml")


def test_poc_is_the_papers_nine_field_tests():
    spec = MatrixSpec(mode="networked", experiment="poc", **POC)
    assert spec.n_tests == 9 and spec.routes == (1,)
    rows = [{"route": 1, "density": d, "run": 0, "agent": a, "mode": "networked", "experiment": "poc",
             "mean_safety": 0.9, "travel_time_s": 5.0, "normalized_reward": 0.8, "completed": True, "collisions": 0}
            for d in ("low", "middle", "high") for a in POC["agents"]]
    s = summarize(pd.DataFrame(rows))
    s = s[s["density"] == "pooled"].set_index("agent")
    assert s.loc["local1", "paper_safety_pct"] == 9.3 and s.loc["local1", "paper_travel_time_pct"] == -14.6
    assert s.loc["local1", "mode"] == "networked"
    with pytest.raises(UserError, match="networked mode only"):
        MatrixSpec(mode="fast", max_pass_s=5.0)


def test_a_failed_test_is_logged_the_matrix_goes_on_and_the_next_call_runs_it(tmp_path, monkeypatch):
    import testbed.drive.networked as networked

    calls = []

    def fake_run(data, run_dir, cancel=None):
        agent = data["cavs"][0]["agent"]
        calls.append(agent)
        run_dir.mkdir(parents=True)
        if agent == "none" and len(calls) <= 2:
            raise UserError("cav-1 died (code -9) during the run")
        return {"pass_started": True, "normalized_reward": 0.8, "mean_safety": 0.9, "mean_effi": 0.5,
                "mean_dev": 0.9, "travel_time_s": 4.0, "min_ttc_s": 2.0, "collisions": 0, "near_misses": 0,
                "completed": True, "timed_out": False}

    monkeypatch.setattr(networked, "run_test", fake_run)
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=1)
    with pytest.raises(UserError, match=r"1 test\(s\) failed.*route-1-low-conventional-0.*died"):
        run_matrix(spec, tmp_path, progress=False)
    failed = (tmp_path / "cells" / "route-1-low.failed.jsonl").read_text().splitlines()
    assert len(failed) == 1 and json.loads(failed[0])["agent"] == "conventional"
    assert len(pd.read_csv(tmp_path / "results.csv")) == 1  # what was measured is kept
    df = run_matrix(spec, tmp_path, progress=False)  # runs only the failed test
    assert calls == ["intersection-1-right", "none", "none"] and len(df) == 2
    kept = {p.name for p in (tmp_path / "runs").iterdir()}  # the failed run's folder is kept aside
    assert "route-1-low-conventional-0" in kept and len(kept) == 3
    assert any(k.startswith("route-1-low-conventional-0.incomplete-") for k in kept)  # no run.json: a fake run


def test_every_training_seed_of_a_networked_agent_runs_the_matrix(tmp_path, monkeypatch):
    """A folder of seed bundles in the networked mode: each seed's tests have their RSU serve that seed's
    bundle, are named by it, and the summary's bootstrap sees the seeds (the issue's "every trained seed
    runs through the matrix"; before, a networked matrix took one bundle only)."""
    import testbed.drive.networked as networked
    from tests.drive.seed_bundles import seed_bundle

    seeds = tmp_path / "agent" / "lambda-0.05"
    for s in (3, 7):
        seed_bundle(seeds / f"seed_{s}" / "bundle", s)
    served = {}

    def fake_run(data, run_dir, cancel=None):
        run_dir.mkdir(parents=True)
        served[run_dir.name] = (data["rsus"][0].get("agents"), data["cavs"][0]["agent"])
        return {"pass_started": True, "normalized_reward": 0.8, "mean_safety": 0.9, "mean_effi": 0.5,
                "mean_dev": 0.9, "travel_time_s": 4.0, "min_ttc_s": 2.0, "collisions": 0, "near_misses": 0,
                "completed": True, "timed_out": False, "local_steps": 0 if data["cavs"][0]["agent"] == "none" else 40}

    monkeypatch.setattr(networked, "run_test", fake_run)
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=1,
                      agent_paths=(("local1", str(tmp_path / "agent")),))
    df = run_matrix(spec, tmp_path / "m", progress=False)
    assert sorted(df["train_seed"]) == [-1, 3, 7]
    assert served["route-1-low-local1-seed3-0"] == (str(seeds / "seed_3"), "bundle")
    assert served["route-1-low-local1-seed7-0"] == (str(seeds / "seed_7"), "bundle")
    assert served["route-1-low-conventional-0"][1] == "none" and len(served) == 3
    summary = pd.read_csv(tmp_path / "m" / "summary.csv").set_index("density")
    assert summary.loc["pooled", "seeds"] == 2 and summary.loc["pooled", "pairs"] == 2
    run_matrix(spec, tmp_path / "m", progress=False)  # resumed: every seed's test is done
    assert len(served) == 3


def test_a_networked_row_keeps_the_passive_collisions_the_summary_counts_apart(tmp_path, caplog):
    """The world's pass row counts the collisions where an object drove into the ego (``passive_collisions``),
    but the networked row dropped them: in replayed traffic the summary then counted a recorded car running
    into the waiting planner as the planner's collision, which the fast mode does not (networked, 2026-12-22:
    the planner at #2 had 7 passes with a collision, 1 with one it drove into)."""
    from testbed.drive.networked import pass_row
    from testbed.runs import schema as S
    from tests.runs.test_measure import SEC, T0, build_run, write

    run = build_run(tmp_path / "run")
    write(run, S.PASSES, "world-rsu-1", [{
        S.CAV: "cav-1", S.RSU: "rsu-1", S.STARTED: True, S.ENDED_BY: "left the range", S.ENTER_FRAME: 30,
        S.ENTER_RUN_T: 3.0, S.ENTER_WALL_NS: T0 + 3 * SEC, S.EXIT_FRAME: 35, S.EXIT_RUN_T: 3.5,
        S.EXIT_WALL_NS: T0 + 3 * SEC + SEC // 2, S.COLLISIONS: 2, S.PASSIVE_COLLISIONS: 2, S.COLLIDED_WITH: "a,b",
        S.LOCAL_STEPS: 0, S.CONTROL_MISSES: 0, S.DRIVE_COLLISIONS: 2, S.DRIVE_COLLIDED_WITH: "a,b",
        S.START_EPISODE: None, S.START_START_TIME_S: 5.0, S.START_OBJECTS_IN_AREA: None,
        S.START_DENSITY_CLASS: None, S.START_MATCHED: None}])
    row = pass_row(run)
    assert row["collisions"] == 2 and row["passive_collisions"] == 2
    rows = [{"route": 1, "density": "low", "run": 0, "mode": "networked", "traffic": "replay", "agent": a,
             "pass_started": True, "mean_safety": 0.9, "normalized_reward": 0.8, "travel_time_s": 5.0,
             "completed": True, "local_steps": 0 if a == "conventional" else 40,
             "collisions": row["collisions"] if a == "conventional" else 0,
             "passive_collisions": row["passive_collisions"] if a == "conventional" else 0}
            for a in ("conventional", "local1")]
    s = summarize(pd.DataFrame(rows), n_boot=100).set_index("density").loc["pooled"]
    assert s["collision_rate_conventional"] == 0.0 and s["passive_collisions_conventional"] == 2
    # a row written before the fix has no passive count: it is read back from the test's run folder
    old = {k: v for k, v in rows[0].items() if k != "passive_collisions"} | {"run_dir": str(run)}
    (tmp_path / "m" / "cells").mkdir(parents=True)
    (tmp_path / "m" / "cells" / "route-1-low.jsonl").write_text(json.dumps(old) + "\n")
    assert load_results(tmp_path / "m")["passive_collisions"].tolist() == [2]
    # without its run folder the count is unknown: said, not taken as 0 silently
    (tmp_path / "m" / "cells" / "route-1-low.jsonl").write_text(json.dumps(old | {"run_dir": "gone"}) + "\n")
    with caplog.at_level("WARNING", logger="testbed.drive.experiment"):
        assert "passive_collisions" not in load_results(tmp_path / "m")
    assert "1 networked replay row(s) with a collision have no passive_collisions" in caplog.text


def test_a_bad_base_scenario_or_worker_count_writes_nothing(tmp_path):
    out = tmp_path / "matrix"
    with pytest.raises((UserError, ProfileError), match="nope.yaml"):
        run_matrix(MatrixSpec(runs=1, base=str(tmp_path / "nope.yaml")), out, progress=False)
    with pytest.raises(UserError, match="--workers 9"):
        run_matrix(MatrixSpec(runs=1), out, workers=9, progress=False)
    assert not out.exists()
