"""``ldt agents``: help, one-line errors, and small real runs of dataset, show and eval."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from testbed.cli import main


@pytest.mark.parametrize("args", [["agents"], ["agents", "dataset"], ["agents", "train"], ["agents", "sweep"],
                                  ["agents", "eval"], ["agents", "show"], ["agents", "bench"]])
def test_every_agents_command_has_help(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*args, "--help"])
    assert exc.value.code == 0
    assert "usage: ldt agents" in capsys.readouterr().out


def test_building_the_parser_loads_no_training_stack():
    """Every node process of a run builds the whole `ldt` parser before it starts; the parser once
    imported testbed.rl.sweep for the lambda grid's default, and with it pandas and the dataset code,
    seconds per node on a loaded host."""
    code = ("import sys; from testbed.cli import build_parser; build_parser(); "
            "print(' '.join(sorted(m for m in sys.modules if m in ('pandas', 'torch') "
            "or m.startswith(('testbed.rl.sweep', 'testbed.rl.dataset', 'testbed.rl.train')))))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert r.stdout.split() == []


def test_sweep_default_lambda_grid_is_the_sweep_modules(tmp_path, monkeypatch):
    """`--lambdas` left out means testbed.rl.sweep.DEFAULT_LAMBDAS (the parser no longer holds it)."""
    import testbed.rl.sweep as sweep

    seen = {}

    def fake_plan(spec):
        seen["lambdas"] = spec.lambdas
        raise SystemExit(0)

    monkeypatch.setattr(sweep, "plan_sweep", fake_plan)
    with pytest.raises(SystemExit):
        main(["agents", "sweep", str(tmp_path / "d.npz"), "--out", str(tmp_path / "o")])
    assert seen["lambdas"] == sweep.DEFAULT_LAMBDAS


@pytest.fixture(scope="module")
def log(short_log):
    return short_log


@pytest.fixture(scope="module")
def bundle(straight_dataset, tmp_path_factory):
    from testbed.rl.train import train

    return train(straight_dataset, tmp_path_factory.mktemp("bundle") / "run", steps=20, eval_every=10,
                 progress=False).bundle_path


def _one_line_error(capsys, expected: str) -> None:
    err = capsys.readouterr().err
    assert err.startswith("ldt: error: ") and expected in err and err.count("\n") == 1, err


def test_dataset_command_writes_and_summarises(log, tmp_path, capsys):
    out = tmp_path / "ds.npz"
    assert main(["agents", "dataset", str(log), "--intersection", "1", "--direction", "straight",
                 "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert out.is_file() and info["transitions"] > 0 and len(info["sha256"]) == 64


@pytest.mark.parametrize("extra, expected", [
    (["--condition", "weather"], "expected COLUMN=VALUE"),
    (["--reward", "no-such-reward"], "no-such-reward"),
])
def test_dataset_command_rejects_bad_input(log, tmp_path, capsys, extra, expected):
    args = ["agents", "dataset", str(log), "--intersection", "1", "--direction", "straight",
            "--out", str(tmp_path / "x.npz"), *extra]
    assert main(args) == 2
    _one_line_error(capsys, expected)


def test_dataset_command_rejects_missing_log_and_folder(log, tmp_path, capsys):
    assert main(["agents", "dataset", str(tmp_path / "none.parquet"), "--intersection", "1", "--direction", "right",
                 "--out", str(tmp_path / "x.npz")]) == 2
    _one_line_error(capsys, "none.parquet")
    assert main(["agents", "dataset", str(log), "--intersection", "1", "--direction", "right",
                 "--out", str(tmp_path / "no" / "x.npz")]) == 2
    _one_line_error(capsys, "does not exist")


def test_show_verifies_and_rejects_a_tampered_bundle(bundle, tmp_path, capsys):
    assert main(["agents", "show", str(bundle), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["verified"] and info["manifest"]["direction"] == "straight"
    bad = tmp_path / "bad"
    shutil.copytree(bundle, bad)
    data = bytearray((bad / "actor.safetensors").read_bytes())
    data[-5] ^= 0xFF
    (bad / "actor.safetensors").write_bytes(bytes(data))
    assert main(["agents", "show", str(bad)]) == 2
    _one_line_error(capsys, "actor.safetensors")


def test_eval_drives_the_conventional_planner_and_an_agent(bundle, capsys):
    assert main(["agents", "eval", "conventional", "--intersection", "1", "--direction", "straight",
                 "--episodes", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["episodes"] == 1 and -3.0 < res["normalized_reward"] <= 1.0
    assert main(["agents", "eval", str(bundle), "--intersection", "1", "--direction", "straight",
                 "--episodes", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1


def test_train_bundles_the_seed_with_fewest_collisions_then_best_reward(straight_dataset, tmp_path, capsys):
    out = tmp_path / "agents" / "straight"
    out.parent.mkdir()
    assert main(["agents", "train", str(straight_dataset), "--seeds", "2", "--steps", "20", "--eval-every", "10",
                 "--episodes", "1", "--hidden", "32,16,8", "--engine", "fast", "--out", str(out),
                 "--runs", str(tmp_path / "runs"), "--eval-traffic", "reactive"]) == 0  # no replay log to record
    selection = json.loads((tmp_path / "runs" / "selection.json").read_text())
    per_seed = {int(k): v for k, v in selection["final_normalized_reward_per_seed"].items()}
    collisions = {int(k): v for k, v in selection["final_collisions_per_seed"].items()}
    assert sorted(per_seed) == [0, 1]
    assert selection["best_seed"] == min(per_seed, key=lambda s: (round(collisions[s], 9), -per_seed[s], s))
    capsys.readouterr()
    assert main(["agents", "show", str(out), "--json"]) == 0
    manifest = json.loads(capsys.readouterr().out)["manifest"]
    assert manifest["seed"] == selection["best_seed"]
    # --hidden reaches the networks and the manifest: the bundle's actor has three hidden layers 32, 16, 8
    assert manifest["td3bc_config"]["hidden_sizes"] == [32, 16, 8]
    # --engine reaches every run and is recorded (the sweep test runs the default, the reference)
    assert manifest["td3bc_config"]["engine"] == selection["engine"] == "fast"
    for seed in (0, 1):
        run = json.loads((tmp_path / "runs" / "lambda-0.05" / f"seed_{seed}" / "run.json").read_text())
        assert run["td3bc"]["engine"] == "fast" and run["td3bc"]["hidden_sizes"] == [32, 16, 8]
    from testbed.rl.bundle import load_bundle

    weights = load_bundle(out).policy.weights
    assert [w.shape[-1] for w in weights[0::2]] == [32, 16, 8, 3]


@pytest.mark.parametrize("command", ["train", "sweep"])
@pytest.mark.parametrize("hidden, expected", [("256,x", "expected comma-separated layer widths"),
                                              ("256,0", "every layer width must be >= 1"),
                                              ("", "expected comma-separated layer widths")])
def test_train_and_sweep_refuse_a_bad_hidden(straight_dataset, tmp_path, capsys, command, hidden, expected):
    out = tmp_path / "out"
    assert main(["agents", command, str(straight_dataset), "--hidden", hidden, "--out", str(out)]) == 2
    _one_line_error(capsys, expected)
    assert not out.exists()
