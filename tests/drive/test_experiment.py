"""The HiL matrix (fast mode): end to end, resumable, one worker = two workers, the paired summary."""

from __future__ import annotations

import io
import json

import numpy as np
import pandas as pd
import pytest

from testbed.drive.experiment import MatrixSpec, format_summary, run_matrix, summarize
from testbed.errors import UserError
from tests.drive.seed_bundles import seed_bundle
from tests.waiting import wait_until

TIMING = ("wall_s", "inference_ms_mean", "inference_ms_max")
KPIS = ("normalized_reward", "mean_safety", "travel_time_s", "min_ttc_s", "collisions", "near_misses", "completed",
        "episode_seed", "start_frame_s")


def test_quick_matrix_end_to_end_and_resume(tmp_path):
    """Local #1 as a set of two training seeds (copies of the shipped bundle: they drive alike) and the
    planner, two starts: every seed runs every start, each paired with the planner's run there."""
    seeds = tmp_path / "agent" / "lambda-0.05"
    for s in (7, 3):
        seed_bundle(seeds / f"seed_{s}" / "bundle", s)
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=2, mode="fast",
                      agent_paths=(("local1", str(tmp_path / "agent")),))
    out = tmp_path / "m"
    df = run_matrix(spec, out, workers=1, progress=False)
    assert len(df) == 6 and set(df["agent"]) == {"local1", "conventional"} and (df["mode"] == "fast").all()
    assert sorted(df["train_seed"]) == [-1, -1, 3, 3, 7, 7]
    for col in ("normalized_reward", "mean_safety", "travel_time_s", "min_ttc_s", "collisions", "near_misses"):
        assert col in df
    by_seed = {s: d.set_index("run")[list(KPIS)] for s, d in df[df["agent"] == "local1"].groupby("train_seed")}
    pd.testing.assert_frame_equal(by_seed[3], by_seed[7])  # one policy, one start: one pass
    assert (out / "fig-route-1.png").stat().st_size > 10_000
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["agent"]) == ["local1", "local1"] and list(summary["density"]) == ["low", "pooled"]
    assert (summary["pairs"] == 4).all() and (summary["seeds"] == 2).all()
    # the protocol's records: the HiL world seed (disjoint from training's), the distinct starts, the verdict
    meta = json.loads((out / "matrix.json").read_text())
    assert meta["world_seed"]["hil"] == spec.seed >= 1000 and (df["world_seed"] == spec.seed).all()
    starts = meta["starts"]["route-1-low"]
    assert starts["distinct"] == 2 and len(set(starts["start_times_s"])) == 2
    assert sorted(set(df["episode_seed"])) == sorted(starts["episode_seeds"])
    assert meta["duplicates_removed"] == starts["duplicates_removed"] == len(starts["duplicates"])
    assert json.loads((out / "verdict.json").read_text())["claim"] in ("supported", "refuted", "undetermined")
    assert "power_runs_per_cell" in pd.read_csv(out / "power.csv")
    # resume: nothing to do again; a lost row (an interrupted test) is run again, the others are not
    cell = out / "cells" / "route-1-low.jsonl"
    lines = cell.read_text().splitlines()
    cell.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:10])  # the last row cut mid-line
    again = run_matrix(spec, out, workers=1, progress=False)
    pd.testing.assert_frame_equal(again.drop(columns=list(TIMING)), df.drop(columns=list(TIMING)))
    with pytest.raises(UserError, match="another matrix"):
        run_matrix(MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=3, mode="fast"), out,
                   progress=False)


def test_two_workers_give_the_kpis_of_one(tmp_path):
    spec = MatrixSpec(routes=(1,), densities=("low", "middle"), agents=("conventional",), runs=1, mode="fast")
    one = run_matrix(spec, tmp_path / "one", workers=1, progress=False)
    two = run_matrix(spec, tmp_path / "two", workers=2, progress=False)
    assert len(one) == 2
    pd.testing.assert_frame_equal(one.drop(columns=list(TIMING)), two.drop(columns=list(TIMING)))


def test_paired_summary_against_the_conventional_planner():
    rows = []
    rng = np.random.default_rng(0)
    for k in range(40):
        base = 0.6 + 0.05 * rng.standard_normal()
        for agent, safety, tt in (("conventional", base, 10.0 + k % 3), ("local1", base * 1.10, (10.0 + k % 3) * 0.9)):
            rows.append({"route": 1, "density": "low", "run": k, "agent": agent, "mean_safety": safety,
                         "travel_time_s": tt, "normalized_reward": safety, "completed": True, "collisions": 0})
    s = summarize(pd.DataFrame(rows)).set_index("density").loc["pooled"]
    assert s["safety_change_pct"] == pytest.approx(10.0, abs=1e-9)
    assert s["safety_ci_lo"] <= 10.0 <= s["safety_ci_hi"] and s["safety_ci_hi"] - s["safety_ci_lo"] < 1e-6 + 1.0
    assert s["travel_time_change_pct"] == pytest.approx(-10.0, abs=1e-9)
    assert s["paper_safety_pct"] == 5.8 and s["paper_travel_time_pct"] == -8.9


def test_bad_matrix_options_are_named():
    for kw, what in ((dict(routes=(3,)), "--routes"), (dict(densities=("rush",)), "--densities"),
                     (dict(agents=("local9",)), "--agents"), (dict(runs=0), "--runs"),
                     (dict(traffic="recorded", mode="fast"), "--traffic")):
        with pytest.raises(UserError, match=what):
            MatrixSpec(**kw)


def test_a_twin_variant_is_a_labelled_scenario_of_its_own():
    """The parked-long case (the parent's car standing 60-300 s) is its own scenario, not the standard cells'."""
    spec = MatrixSpec(routes=(1,), mode="fast", twin_variant="parked-long")
    assert spec.twin(1) == "intersection-1.parked-long" and spec.twin_label(1) == "intersection-1.parked-long"
    assert MatrixSpec.from_dict(spec.to_dict()) == spec
    standard = MatrixSpec(mode="fast")
    assert standard.twin(1) == 1 and "twin_variant" not in standard.to_dict()
    with pytest.raises(UserError, match=r"intersection-2\.parked-long\.yaml for route #2"):
        MatrixSpec(routes=(1, 2), mode="fast", twin_variant="parked-long")
    with pytest.raises(UserError, match="fast mode only"):
        MatrixSpec(routes=(1,), mode="networked", twin_variant="parked-long")
    from testbed.twin.traffic import load_twin_profile

    long, short = (load_twin_profile(n).traffic.parked.duration_s
                   for n in ("intersection-1.parked-long", "intersection-1"))
    assert long[0] >= 60.0 and short[1] <= 60.0  # the standard car leaves within a pass's 60 s cap


def test_ctrl_c_stops_both_workers_and_a_rerun_finishes(tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) with two workers: both stop
    after their current test, no queued cell starts, SUMO's temporary folders go, rows stay."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "m"
    argv = [sys.executable, "-m", "testbed.cli", "experiment", "hil", "--mode", "fast", "--routes", "1,2",
            "--densities", "low,middle", "--agents", "conventional", "--runs", "2", "--workers", "2",
            "--out", str(out), "--no-progress"]

    def rows() -> int:
        """Rows the matrix has written so far."""
        return sum(len(p.read_text().splitlines()) for p in (out / "cells").glob("*.jsonl")) \
            if (out / "cells").is_dir() else 0

    # a temporary folder of its own: SUMO's run folders of other runs on this host do not count
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    env = {**os.environ, "TMPDIR": str(tmpdir)}
    # started with SIGINT ignored, as a shell script's background job is: the matrix still stops on it
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env=env, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        # Ctrl-C once a row is measured (or the matrix is over early: then the return code below says so)
        wait_until(lambda: proc.poll() is not None or rows() >= 1, 120.0, "the matrix's first measured row",
                   poll_s=0.2)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stderr
    kept = rows()
    assert 1 <= kept < 8  # stopped early, what was measured is there
    assert sorted(p.name for p in tmpdir.glob("ldt-world-*")) == []  # SUMO's run folders removed
    out_ps = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert out_ps.stdout.strip() == ""
    spec = MatrixSpec(routes=(1, 2), densities=("low", "middle"), agents=("conventional",), runs=2, mode="fast")
    df = run_matrix(spec, out, workers=2, progress=False)
    assert len(df) == 8


def _timed_out_rows(local_pass: bool = True) -> pd.DataFrame:
    """Route 1, low density: local1 and the planner, four tests each, every pass timed out."""
    rows = []
    for k in range(4):
        for agent in ("conventional", "local1"):
            rows.append({"route": 1, "density": "low", "run": k, "agent": agent, "mean_safety": 0.6 + 0.01 * k,
                         "normalized_reward": 0.5 + 0.01 * k, "travel_time_s": 60.0, "completed": False,
                         "timed_out": True, "collisions": 0, "pass_started": local_pass or agent != "local1"})
    return pd.DataFrame(rows)


def test_a_summary_cell_without_a_completed_pass_says_why():
    """`ldt experiment hil --quick` whose passes all timed out: the travel-time cells say "0 of 4 completed: timed
    out", not a number (the old table printed inf/nan there); without a pass at all, the paired cells say so."""
    from testbed.drive.experiment import format_summary

    text = format_summary(summarize(_timed_out_rows(), n_boot=200))
    completion = text.split("\ncompletion (")[1].split("\npower:")[0]
    tt = [ln for ln in completion.splitlines() if ln.lstrip().startswith("1 local1")]
    assert len(tt) == 2
    for line in tt:
        assert line.count("0 of 4 completed: timed out") == 2, line  # local and conventional
        assert "no pair both completed" in line and "nan" not in line and "inf" not in line
    text = format_summary(summarize(_timed_out_rows(local_pass=False), n_boot=200))
    assert "no pass (0 of 4 tests)" in text and "no pair: local had no pass" in text
    assert "nan" not in text.split("power:")[0]


def test_a_matrix_grows_to_more_runs_and_keeps_the_runs_it_measured(tmp_path):
    """The power analysis asks for more runs: the same options with more --runs resume into the folder,
    measure only the new runs, and give the rows a fresh matrix of that size gives."""
    small = MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=2, mode="fast")
    big = MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=3, mode="fast")
    out = tmp_path / "m"
    first = run_matrix(small, out, workers=1, progress=False)
    cell = out / "cells" / "route-1-low.jsonl"
    measured = cell.read_text().splitlines()
    grown = run_matrix(big, out, workers=1, progress=False)
    assert len(first) == 2 and len(grown) == 3
    assert cell.read_text().splitlines()[:2] == measured  # the two runs were not run again
    fresh = run_matrix(big, tmp_path / "fresh", workers=1, progress=False)
    pd.testing.assert_frame_equal(grown.drop(columns=list(TIMING)), fresh.drop(columns=list(TIMING)))
    meta = json.loads((out / "matrix.json").read_text())
    assert meta["spec"]["runs"] == 3 and meta["grown_from_runs"] == [2]
    assert meta["starts"]["route-1-low"]["episode_seeds"] == \
        json.loads((tmp_path / "fresh" / "matrix.json").read_text())["starts"]["route-1-low"]["episode_seeds"]
    with pytest.raises(UserError, match="another matrix"):  # fewer runs is another matrix, not a part of it
        run_matrix(small, out, workers=1, progress=False)
    # growing searches the starts again: where the measured runs' starts are not found first (the traffic
    # changed), the new runs would not pair with them, and the matrix says so
    path = out / "cells" / "route-1-low.starts.json"
    d = json.loads(path.read_text())
    d["start_times_s"][0] += 1.0
    path.write_text(json.dumps(d))
    with pytest.raises(UserError, match="found other first starts"):
        run_matrix(MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=4, mode="fast"), out,
                   workers=1, progress=False)



def test_a_networked_pass_the_agent_did_not_drive_is_left_out_and_counted():
    """A networked local agent whose download failed leaves the CAV's planner to drive: that row holds the
    planner's pass under the agent's name (0 local steps) and must not be summarised as the agent's."""
    rows = []
    for k in range(20):
        fallback = k < 5
        conv = {"route": 1, "density": "low", "run": k, "mode": "networked", "agent": "conventional",
                "pass_started": True, "mean_safety": 0.9, "travel_time_s": 10.0, "normalized_reward": 0.8,
                "completed": True, "collisions": 0, "local_steps": 0}
        rows.append(conv)
        # the agent, when it drives: slower and always colliding; the planner's pass when it did not
        rows.append(conv | {"agent": "local1", "local_steps": 0, "download_ok": False,
                            "download_before_range": False} if fallback else
                    conv | {"agent": "local1", "local_steps": 80, "mean_safety": 0.6, "travel_time_s": 20.0,
                            "collisions": 1, "download_ok": True, "download_before_range": k != 7})
    df = pd.DataFrame(rows)
    df = pd.read_csv(io.StringIO(df.to_csv(index=False)))  # as results.csv gives them back: numpy's types
    summary = summarize(df, n_boot=200)
    s = summary.set_index("density").loc["pooled"]
    assert s["passes_local"] == 15 and s["pairs"] == 15 and s["collision_rate_local"] == 1.0
    assert s["not_driven_local"] == 5 and s["late_download_local"] == 1
    assert s["safety_change_pct"] == pytest.approx(-100 / 3, abs=1e-9)
    assert "5 pass(es) driven by the planner" in format_summary(summary)
