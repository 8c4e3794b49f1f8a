"""The lambda sweep: plan, resumable runs in worker processes, the 95 % t-interval, the plot."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pandas as pd
import pytest

from testbed.errors import UserError
from testbed.rl.sweep import (
    CONVERGED_POINTS,
    SweepSpec,
    check_training_world_seed,
    choose_seed,
    collect_curves,
    final_table,
    form_specs,
    plan_sweep,
    run_form_sweeps,
    run_one,
    run_sweep,
    seeds_of,
    select_lambda,
    selection_rows,
    summarize,
    sweep_folders,
    write_selection,
)
from tests.waiting import wait_until

#: these tests are about the sweep (plans, resume, stops), not the evaluation's traffic: among SUMO's
#: own drivers they need no 30-minute replay log of each evaluation seed recorded first (the replay
#: default is tested in tests/rl/test_eval_traffic.py)
REACTIVE_EVAL = ("--eval-traffic", "reactive")


def test_plan_names_one_folder_per_lambda_and_seed(tmp_path):
    runs = plan_sweep(SweepSpec(dataset="d.npz", out_dir=str(tmp_path), lambdas=(0.05, 2.5), seeds=(0, 1, 2)))
    assert [(r.lambda_, r.seed) for r in runs] == [(0.05, 0), (0.05, 1), (0.05, 2), (2.5, 0), (2.5, 1), (2.5, 2)]
    assert runs[0].folder == tmp_path / "lambda-0.05" / "seed_0"
    for bad in (dict(lambdas=()), dict(lambdas=(0.1, 0.1)), dict(lambdas=(-1.0,)), dict(seeds=(1, 1)), dict(jobs=0)):
        with pytest.raises(UserError):
            plan_sweep(SweepSpec(dataset="d.npz", out_dir=str(tmp_path), **bad))


def test_seeds_of():
    assert seeds_of(3) == (0, 1, 2)
    assert seeds_of("4") == (0, 1, 2, 3)
    assert seeds_of("5,7") == (5, 7)
    for bad in ("x", "0", "-2"):
        with pytest.raises(UserError):
            seeds_of(bad)


def _curves(per_seed: dict[int, list[tuple[float, float]]], lambda_: float = 0.05) -> pd.DataFrame:
    """Learning curves of one lambda: per seed, (collisions per episode, normalized reward) at steps 0, 10, ..."""
    return pd.DataFrame([{"lambda_sweep": lambda_, "seed": seed, "step": 10 * i, "collisions": c,
                          "normalized_reward": r} for seed, points in per_seed.items()
                         for i, (c, r) in enumerate(points)])


def test_seed_choice_counts_collisions_before_reward():
    # seed 0 has the best reward but clips something in 2 of 5 episodes at the end; seed 2 never collides
    late = CONVERGED_POINTS
    curves = _curves({0: [(0.0, 0.5)] + [(0.4, 0.90)] * late,
                      1: [(0.0, 0.5)] + [(0.2, 0.85)] * late,
                      2: [(0.6, 0.5)] + [(0.0, 0.70)] * late})  # its early collisions are not converged figures
    seed, per_seed = choose_seed(curves, 0.05)
    assert seed == 2
    assert per_seed.loc[0, "normalized_reward"] == pytest.approx(0.90)  # what reward alone would have picked
    assert per_seed.loc[2, "collisions"] == 0.0 and per_seed.loc[1, "collisions"] == pytest.approx(0.2)
    # equally few collisions: the reward decides; equal in both: the lowest seed, reproducibly
    tie = _curves({3: [(0.2, 0.6)] * late, 4: [(0.2, 0.8)] * late, 5: [(0.2, 0.8)] * late})
    assert choose_seed(tie, 0.05)[0] == 4
    # collision means that are equal up to summation order are a tie, not a win
    noisy = _curves({0: [(0.1, 0.5), (0.2, 0.5), (0.3, 0.5)], 1: [(0.3, 0.9), (0.2, 0.9), (0.1, 0.9)]})
    assert choose_seed(noisy, 0.05)[0] == 1


def test_seed_choice_needs_the_closed_loop_figures():
    curves = _curves({0: [(0.0, 0.5)], 1: [(0.0, 0.6)]})
    with pytest.raises(UserError, match="collisions"):
        choose_seed(curves.drop(columns="collisions"), 0.05)
    with pytest.raises(UserError, match="lambda 2.5"):
        choose_seed(curves, 2.5)
    with pytest.raises(UserError, match=r"seeds \[1\]"):
        choose_seed(curves.assign(collisions=[0.0, math.nan]), 0.05)


def test_train_command_bundles_the_seed_with_fewest_collisions(straight_dataset, tmp_path, capsys):
    """``ldt agents train`` over finished runs (read back, not retrained) bundles the collision-free
    seed, not the one with the best reward, and says why in selection.json."""
    from testbed.cli import main
    from testbed.rl.bundle import save_bundle
    from testbed.rl.td3bc import TD3BC, TD3BCConfig

    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(64, 36)).astype(np.float32), rng.normal(size=(64, 3)).astype(np.float32)
    runs = tmp_path / "runs"
    figures = {0: (0.4, 0.9), 1: (0.0, 0.7)}  # (collisions, reward) at every point
    for seed, (c, r) in figures.items():
        folder = runs / "lambda-0.05" / f"seed_{seed}"
        folder.mkdir(parents=True)
        _curves({seed: [(c, r)] * 3}).drop(columns=["lambda_sweep", "seed"]).to_csv(
            folder / "learning_curve.csv", index=False)
        save_bundle(folder / "bundle", TD3BC.from_dataset(TD3BCConfig(hidden_sizes=(8,)), obs, act, seed),
                    {"seed": seed})
    out = tmp_path / "agents" / "straight"
    out.parent.mkdir()
    assert main(["agents", "train", str(straight_dataset), "--seeds", "2", "--steps", "20", "--eval-every", "10",
                 "--episodes", "1", "--hidden", "8", "--out", str(out), "--runs", str(runs), *REACTIVE_EVAL]) == 0
    selection = json.loads((runs / "selection.json").read_text())
    assert selection["best_seed"] == 1
    assert selection["final_collisions_per_seed"] == {"0": pytest.approx(0.4), "1": 0.0}
    assert selection["final_normalized_reward_per_seed"]["0"] > selection["final_normalized_reward_per_seed"]["1"]
    capsys.readouterr()
    assert main(["agents", "show", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["manifest"]["seed"] == 1


def test_summary_is_the_t_interval_of_the_mean():
    curves = pd.DataFrame({"lambda_sweep": [0.5] * 3 + [1.0] * 2, "step": [0, 0, 0, 0, 0],
                           "seed": [0, 1, 2, 0, 1], "normalized_reward": [1.0, 2.0, 3.0, 0.5, 0.5]})
    s = summarize(curves).set_index("lambda")
    # mean 2, sd 1, n 3: half width t(0.975, 2) / sqrt(3) = 4.302653 / 1.732051
    assert s.loc[0.5, "mean"] == pytest.approx(2.0)
    assert s.loc[0.5, "ci95_high"] - 2.0 == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert s.loc[1.0, "ci95_low"] == pytest.approx(0.5) and s.loc[1.0, "seeds"] == 2
    with pytest.raises(UserError, match="normalized_reward"):
        summarize(curves.drop(columns="normalized_reward"))


def test_interval_covers_the_mean_at_the_nominal_rate():
    # 2,000 sweeps of 5 normal seeds: coverage of the true mean is binomial(2000, 0.95);
    # 99.9 % of such counts lie within +-3.29 sd = +-32 of 1900
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(2000):
        v = rng.normal(0.6, 0.1, 5)
        s = summarize(pd.DataFrame({"lambda_sweep": 0.05, "step": 0, "seed": range(5), "normalized_reward": v}))
        hits += bool(s["ci95_low"].iloc[0] <= 0.6 <= s["ci95_high"].iloc[0])
    assert abs(hits - 1900) <= 32


def test_sweep_in_both_forms_runs_resumes_selects_and_plots(straight_dataset, tmp_path):
    """A tiny sweep (2 forms x 2 lambdas x 1 seed, 20 steps, 1 episode): each form in its folder, the
    runs resumable, the lambda selection table beside the paper's and Fig. 7 with both forms; the
    evaluation's world seed (< 1000) in run.json, every curve row and the manifest."""
    spec = SweepSpec(dataset=str(straight_dataset), out_dir=str(tmp_path), lambdas=(0.05, 2.5), seeds=(0,),
                     steps=20, eval_every=10, episodes=1, jobs=2, eval_world_seed=7, eval_traffic="reactive")
    rows = run_form_sweeps(spec, ["normalized", "raw"], progress=False)
    assert [r["form"] for r in rows] == ["raw", "normalized"]  # raw first, whatever the order asked
    for form in ("raw", "normalized"):
        sub = tmp_path / form
        summary = pd.read_csv(sub / "sweep_summary.csv")
        assert sorted(summary["lambda"].unique()) == [0.05, 2.5] and sorted(summary["step"].unique()) == [0, 10, 20]
        for name in ("sweep.png", "sweep_summary.csv", "sweep_curves.csv", "sweep.json"):
            assert (sub / name).stat().st_size > 0
        run = json.loads((sub / "lambda-2.5" / "seed_0" / "run.json").read_text())
        assert run["td3bc"]["engine"] == "reference" and run["td3bc"]["form"] == form
        assert run["evaluation"]["eval_world_seed"] == 7 and run["evaluation"]["episode_seeds"] == [0]
        curve = pd.read_csv(sub / "lambda-2.5" / "seed_0" / "learning_curve.csv")
        assert (curve["eval_world_seed"] == 7).all()
        m = json.loads((sub / "lambda-2.5" / "seed_0" / "bundle" / "manifest.json").read_text())
        ev = m["evaluation"]
        assert m["lambda_form"] == form and ev["seeds"]["eval_world_seed"] == 7 and ev["eval_world_seed"] == 7
        assert ev["selection_world_seed"] == 7 and ev["dataset_world_seeds"] == [5]  # the fixture's recording
    for name in ("lambda_selection.csv", "lambda_selection.md", "fig7.png"):
        assert (tmp_path / name).stat().st_size > 0
    table = pd.read_csv(tmp_path / "lambda_selection.csv")
    assert set(table["selected_lambda"]) <= {0.05, 2.5} and (table["paper_lambda"] == 0.05).all()
    assert "| intersection-1 | raw |" in (tmp_path / "lambda_selection.md").read_text()
    curve = tmp_path / "raw" / "lambda-0.05" / "seed_0" / "learning_curve.csv"
    stamp = os.stat(curve).st_mtime_ns
    again = run_form_sweeps(spec, ["raw", "normalized"], progress=False)  # finished: read back, not retrained
    assert os.stat(curve).st_mtime_ns == stamp
    pd.testing.assert_frame_equal(pd.DataFrame(again), pd.DataFrame(rows))
    raw = SweepSpec(**{**spec.__dict__, "out_dir": str(tmp_path / "raw"), "form": "raw"})
    assert len(collect_curves(raw)) == 2 * 3
    assert list(final_table(summarize(collect_curves(raw)))["lambda"]) == [0.05, 2.5]
    # another evaluation seed is another run: refused, naming the field
    with pytest.raises(UserError, match="eval_world_seed is 7 there, 8 now"):
        run_one(SweepSpec(**{**raw.__dict__, "eval_world_seed": 8, "steps": 30}), plan_sweep(raw)[0],
                "intersection-1", "straight")


def _selection_curves(values: dict[float, list[float]]) -> pd.DataFrame:
    """Curves of several lambdas whose seeds sit at a constant reward (one value per seed)."""
    return pd.DataFrame([{"lambda_sweep": lam, "seed": s, "step": 10 * i, "normalized_reward": v}
                         for lam, per_seed in values.items() for s, v in enumerate(per_seed)
                         for i in range(CONVERGED_POINTS + 2)])


def test_lambda_selection_is_the_highest_converged_mean_with_its_interval():
    best, table = select_lambda(_selection_curves({0.05: [0.6, 0.7, 0.8], 0.5: [0.65, 0.75, 0.85], 2.5: [0.2] * 3}))
    assert best == 0.5
    assert table.loc[0.5, "mean"] == pytest.approx(0.75) and table.loc[0.5, "seeds"] == 3
    # sd 0.1, n 3: half width t(0.975, 2) * 0.1 / sqrt(3)
    assert table.loc[0.5, "ci95_high"] - 0.75 == pytest.approx(4.302653 * 0.1 / math.sqrt(3), rel=1e-6)
    # only the last CONVERGED_POINTS points count: an early lead does not win
    early = _selection_curves({0.05: [0.5], 0.1: [0.6]})
    early.loc[(early["lambda_sweep"] == 0.05) & (early["step"] == 0), "normalized_reward"] = 9.0
    assert select_lambda(early)[0] == 0.1
    # a tie goes to the smaller lambda
    assert select_lambda(_selection_curves({0.05: [0.5], 0.5: [0.5]}))[0] == 0.05


def test_selection_rows_put_ours_beside_the_papers(tmp_path):
    for inter, values in (("intersection-1", {0.05: [0.6, 0.61, 0.62], 0.5: [0.7, 0.71, 0.72]}),
                          ("intersection-2", {0.05: [0.3, 0.4, 0.5], 0.5: [0.45, 0.5, 0.55]})):
        folder = tmp_path / inter / "raw"
        folder.mkdir(parents=True)
        _selection_curves(values).to_csv(folder / "sweep_curves.csv", index=False)
        (folder / "sweep.json").write_text(json.dumps({"intersection": inter, "direction": "right",
                                                       "spec": {"form": "raw", "steps": 70, "episodes": 1}}))
    folders = [f for i in (1, 2) for f in sweep_folders(tmp_path / f"intersection-{i}")]
    rows = selection_rows(folders)
    one, two = rows
    assert (one["selected_lambda"], one["paper_lambda"], one["paper_within_selected_ci"]) == (0.5, 0.05, False)
    assert (two["selected_lambda"], two["paper_lambda"]) == (0.5, 0.5) and two["paper_within_selected_ci"]
    paths = write_selection(rows, tmp_path / "out", folders)
    md = paths["md"].read_text()
    assert "| intersection-1 | raw | 0.5 | 0.710 [" in md and "| intersection-2 | raw | 0.5 |" in md
    assert "the same lambda" in md.splitlines()[-1] and "| no |" in md
    assert paths["plot"].stat().st_size > 0
    with pytest.raises(UserError, match="holds no sweep"):
        sweep_folders(tmp_path)


def test_training_world_seeds_stay_below_the_hil_seeds(tmp_path):
    for bad in (1000, -1, 5000):
        with pytest.raises(UserError, match="seeds from 1000 on are the HiL matrix's"):
            plan_sweep(SweepSpec(dataset="d.npz", out_dir=str(tmp_path), eval_world_seed=bad))
    assert check_training_world_seed(999) == 999
    with pytest.raises(UserError, match="form"):
        form_specs(SweepSpec(dataset="d.npz", out_dir=str(tmp_path)), ["raw", "scaled"])


def _children(pid: int) -> list[int]:
    import subprocess

    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_sigterm_stops_every_worker_and_the_sweep_resumes(straight_dataset, tmp_path):
    """One worker, two runs: the pool has already queued seed 1 behind seed 0. It once caught the
    KeyboardInterrupt that SIGTERM raised in seed 0 as that run's result and started seed 1 in the same
    worker, which trained on while the sweep waited for it (a stopped `ldt agents train` went on)."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "testbed.cli", "agents", "sweep", str(straight_dataset), "--lambdas", "0.05",
            "--form", "raw", "--seeds", "2", "--steps", "300", "--eval-every", "50", "--episodes", "1",
            "--jobs", "1", "--out", str(out), "--json", *REACTIVE_EVAL]
    tmp = tmp_path / "tmp"  # the sweep's own temporary folders, to see that none stays
    tmp.mkdir()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "TMPDIR": str(tmp)})
    curve = out / "lambda-0.05" / "seed_0" / "learning_curve.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (curve.is_file() and len(curve.read_text().splitlines()) >= 3):
        assert proc.poll() is None, proc.stderr.read().decode()[-500:]
        time.sleep(0.2)
    workers = _children(proc.pid)
    assert workers, "the sweep started no worker processes"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    proc.stderr.close()
    wait_until(lambda: not [w for w in workers if _alive(w)], 10.0, "every worker to exit with the sweep",
               poll_s=0.05, detail=lambda: [w for w in workers if _alive(w)])
    assert not list(tmp.glob("ldt-world-*")), "the stopped worker left its evaluation world's SUMO folder"
    rows = len(curve.read_text().splitlines())
    assert rows >= 3
    assert not (out / "lambda-0.05" / "seed_1" / "learning_curve.csv").is_file(), "the queued run started"
    # the rerun continues from the checkpoints and finishes
    spec = SweepSpec(dataset=str(straight_dataset), out_dir=str(out), lambdas=(0.05,), seeds=(0, 1), steps=300,
                     eval_every=50, episodes=1, jobs=2, eval_traffic="reactive")
    summary = run_sweep(spec, progress=False)
    assert summary["step"].max() == 300 and (summary["seeds"] == 2).all()
