"""train(): held-out split, improvement on a toy, resume == uninterrupted, config checks."""

from __future__ import annotations

import csv
import json
import os
import signal
from dataclasses import replace

import numpy as np
import pytest
import torch

from testbed.errors import UserError
from testbed.rl.bundle import load_bundle
from testbed.rl.dataset import Dataset
from testbed.rl.td3bc import TD3BCConfig
from testbed.rl.train import (
    BUNDLE_DIR,
    CHECKPOINT_FILE,
    CURVE_FILE,
    ENGINE_CLASSES,
    RUN_FILE,
    load_train_data,
    split_episodes,
    train,
    train_seeds,
)

# ---- a 1-D driving toy: keep the lane (offset d, m) at the speed limit (v, m/s)
DT, VMAX, T, OBS = 0.1, 10.0, 20, 36
SMALL = TD3BCConfig(hidden_sizes=(64, 64), batch_size=128)


def _reward(v, d):
    eff = np.where(v <= VMAX, v / VMAX, 1 - 2 * (v - VMAX) / VMAX)
    return eff - np.abs(d)


def _obs(d, v):
    o = np.zeros(OBS, np.float32)
    o[0], o[1] = d, v
    return o


def make_toy(path, episodes=60, seed=0):
    """Behaviour of mixed quality: per episode q ~ U(0, 1) sets how fast and how well
    the driver steers back to the lane centre (q = 1: ~9 m/s, 80 % correction per step)."""
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "episode")
    cols = {k: [] for k in keys}
    for e in range(episodes):
        q = rng.uniform(0, 1)
        d, v = rng.uniform(-1, 1), rng.uniform(2, 8)
        for t in range(T):
            vx = float(np.clip(3 + 6 * q + rng.normal(0, 0.7), 0, 12))
            vy = -q * d / DT * 0.8 + rng.normal(0, 1.0)
            d2, v2 = d + DT * vy, vx
            for k, val in (("observations", _obs(d, v)), ("actions", [vx, vy, rng.normal(0, 0.05)]),
                           ("rewards", _reward(v2, d2)), ("next_observations", _obs(d2, v2)), ("terminals", 0.0),
                           ("timeouts", float(t == T - 1)), ("episode", e)):
                cols[k].append(val)
            d, v = d2, v2
    arrays = {k: np.asarray(v, np.int64 if k == "episode" else np.float32) for k, v in cols.items()}
    n = len(arrays["rewards"])
    Dataset(**arrays, t=np.tile(np.arange(T) * DT, episodes), lateral_offset=np.zeros(n, np.float32),
            reward_terms=np.zeros((n, 3), np.float32),
            meta={"intersection": "toy", "direction": "straight", "conditions": {}}).save(path)
    return path, float(arrays["rewards"].mean())


def toy_evaluate(act, episodes=8, seed=123):
    """Mean reward per step of ``act`` in the toy from fixed starts (1.0 is the best)."""
    rng = np.random.default_rng(seed)
    total = 0.0
    for _ in range(episodes):
        d, v = rng.uniform(-1, 1), rng.uniform(2, 8)
        for _ in range(T):
            a = act(_obs(d, v))
            d, v = d + DT * float(a[1]), float(a[0])
            total += float(_reward(v, d))
    return {"normalized_reward": total / (episodes * T)}


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    path, behaviour = make_toy(tmp_path_factory.mktemp("toy") / "toy.npz")
    return path, behaviour


@pytest.fixture(autouse=True)
def _threads():
    prev = torch.get_num_threads()
    yield
    torch.set_num_threads(prev)


def _curve(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _no_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# ---- tests


def test_holdout_split_is_by_episode_and_seeded():
    episode = np.repeat(np.arange(50), 7)
    mask, held = split_episodes(episode, 0.1, seed=3)
    assert len(held) == 5
    assert not set(episode[mask]) & set(held)
    assert set(episode[mask]) | set(held) == set(range(50))
    mask2, held2 = split_episodes(episode, 0.1, seed=3)
    assert np.array_equal(held, held2) and np.array_equal(mask, mask2)
    assert not np.array_equal(split_episodes(episode, 0.1, seed=4)[1], held)
    assert len(split_episodes(np.zeros(5, np.int64), 0.5, 0)[1]) == 0  # one episode: nothing held out
    with pytest.raises(UserError):
        split_episodes(episode, 1.0, 0)


def test_training_improves_the_toy_policy_over_untrained_and_behaviour(toy, tmp_path):
    """On the reference engine, the default; TD3+BC's normalised form with its alpha 2.5."""
    path, behaviour = toy
    res = train(path, tmp_path / "run", lambda_=2.5, form="normalized", steps=1000, eval_every=250,
                evaluate=toy_evaluate, progress=False, config=SMALL, seed=0)
    rows = _curve(res.curve_path)
    assert [int(r["step"]) for r in rows] == [0, 250, 500, 750, 1000]
    first, last = float(rows[0]["normalized_reward"]), float(rows[-1]["normalized_reward"])
    # untrained ~ -0.2, behaviour ~ 0.44, trained ~ 0.95 (seeded, deterministic)
    assert last > first + 0.5
    assert last > behaviour + 0.2
    assert all(r["form"] == "normalized" and float(r["lambda"]) == 2.5 for r in rows)
    for k in ("critic_loss", "actor_loss", "lambda_eff", "mean_q", "holdout_action_mse", "holdout_td_mse"):
        assert np.isfinite(float(rows[-1][k])), k
    assert res.steps == 1000 and res.resumed_from == 0
    b = load_bundle(res.bundle_path)
    assert res.bundle_path == tmp_path / "run" / BUNDLE_DIR
    assert b.manifest["training_steps"] == 1000 and b.manifest["lambda_form"] == "normalized"
    assert b.manifest["dataset_sha256"] == load_train_data(path).sha256
    assert b.manifest["evaluation"]["normalized_reward"] == pytest.approx(last)
    assert b.manifest["intersection"] == "toy"
    assert toy_evaluate(b.act)["normalized_reward"] == pytest.approx(last)


def test_resume_gives_the_same_curve_as_an_uninterrupted_run(toy, tmp_path, monkeypatch):
    """On the fast engine (1,800 steps in all; train() does the same for either engine, and each
    engine's state round trip is tested in test_td3bc.py)."""
    path, _ = toy
    engine = "fast"
    kw = dict(lambda_=2.5, steps=600, eval_every=200, evaluate=toy_evaluate, progress=False,
              config=replace(SMALL, engine=engine), seed=1, threads=1, chunk_steps=50)
    full = train(path, tmp_path / "full", **kw)
    cls = ENGINE_CLASSES[engine]

    # interrupt 1: a SIGINT in the middle of the window 200..400 (after the 7th chunk, step 350)
    calls = {"n": 0}
    real = cls.train_steps

    def interrupting(self, buffer, n, read=True, workers=1):
        out = real(self, buffer, n, read, workers)
        calls["n"] += 1
        if calls["n"] == 7:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(cls, "train_steps", interrupting)
    with pytest.raises(KeyboardInterrupt):
        train(path, tmp_path / "cut", **kw)
    monkeypatch.setattr(cls, "train_steps", real)
    rows_at_cut = _curve(tmp_path / "cut" / CURVE_FILE)
    assert [int(r["step"]) for r in rows_at_cut] == [0, 200]  # what was written stays
    assert (tmp_path / "cut" / CHECKPOINT_FILE).exists()
    assert not (tmp_path / "cut" / BUNDLE_DIR).exists()

    # interrupt 2: at an evaluation (step 400)
    def evaluate_then_interrupt(act):
        out = toy_evaluate(act)
        if not hasattr(evaluate_then_interrupt, "done"):
            evaluate_then_interrupt.done = True
            os.kill(os.getpid(), signal.SIGINT)
        return out

    with pytest.raises(KeyboardInterrupt):
        train(path, tmp_path / "cut", **(kw | {"evaluate": evaluate_then_interrupt}))
    assert [int(r["step"]) for r in _curve(tmp_path / "cut" / CURVE_FILE)] == [0, 200, 400]

    # the fast engine's worker count may change between a run and its resume: same values
    res = train(path, tmp_path / "cut", **(kw | {"workers": 2}))
    assert res.resumed_from == 400
    assert _no_wall(_curve(res.curve_path)) == _no_wall(_curve(full.curve_path))
    a, b = load_bundle(full.bundle_path), load_bundle(res.bundle_path)
    obs = load_train_data(path).arrays["observations"][:50]
    np.testing.assert_array_equal(a.act(obs), b.act(obs))

    # a finished run reruns as a no-op that rewrites the bundle
    again = train(path, tmp_path / "cut", **kw)
    assert again.resumed_from == 600 and len(_curve(again.curve_path)) == 4


def test_a_different_config_in_out_dir_is_refused_naming_the_field(toy, tmp_path):
    path, _ = toy
    kw = dict(steps=100, eval_every=100, progress=False, config=SMALL)
    train(path, tmp_path / "run", lambda_=0.05, **kw)
    with pytest.raises(UserError, match=r"td3bc\.lambda_ is 0\.05 there, 0\.5 now"):
        train(path, tmp_path / "run", lambda_=0.5, **kw)
    with pytest.raises(UserError, match=r"td3bc\.form is 'raw' there, 'normalized' now"):
        train(path, tmp_path / "run", lambda_=0.05, form="normalized", **kw)
    with pytest.raises(UserError, match=r"seed is 0 there, 1 now"):
        train(path, tmp_path / "run", lambda_=0.05, seed=1, **kw)
    with pytest.raises(UserError, match=r"td3bc\.engine is 'reference' there, 'fast' now"):
        train(path, tmp_path / "run", lambda_=0.05, **(kw | {"config": replace(SMALL, engine="fast")}))
    # critics follow the actor's widths by default: both fields differ, either may be named first
    with pytest.raises(UserError, match=r"td3bc\.(critic_)?hidden_sizes is \[64, 64\] there, \[64, 32\] now"):
        train(path, tmp_path / "run", lambda_=0.05, **(kw | {"config": replace(SMALL, hidden_sizes=(64, 32))}))
    with pytest.raises(UserError, match="already holds a run"):
        train(path, tmp_path / "run", lambda_=0.05, resume=False, **kw)
    res = train(path, tmp_path / "run", lambda_=0.05, **(kw | {"steps": 200}))  # steps may grow
    assert res.resumed_from == 100 and res.steps == 200


@pytest.mark.parametrize("engine", ["reference", "fast"])
def test_the_engine_is_recorded_in_the_run_and_the_bundle(toy, tmp_path, engine):
    path, _ = toy
    res = train(path, tmp_path / "run", steps=20, eval_every=20, progress=False, config=replace(SMALL, engine=engine))
    assert json.loads((res.out_dir / RUN_FILE).read_text())["td3bc"]["engine"] == engine
    assert load_bundle(res.bundle_path).manifest["td3bc_config"]["engine"] == engine
    assert type(res.config) is TD3BCConfig and res.config.engine == engine


def test_a_run_from_before_the_engine_field_resumes_as_the_fast_engine(toy, tmp_path):
    """run.json and the checkpoint of a run written before TD3BCConfig had ``engine`` (the fast
    engine trained those) continue with engine "fast" and refuse "reference"."""
    from safetensors import safe_open
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    path, _ = toy
    kw = dict(eval_every=20, progress=False)
    train(path, tmp_path / "run", steps=20, config=replace(SMALL, engine="fast"), **kw)

    def strip(run: dict) -> dict:
        return run | {"td3bc": {k: v for k, v in run["td3bc"].items() if k != "engine"}}

    run_path, ckpt = tmp_path / "run" / RUN_FILE, tmp_path / "run" / CHECKPOINT_FILE
    run_path.write_text(json.dumps(strip(json.loads(run_path.read_text()))))
    with safe_open(str(ckpt), framework="pt") as f:
        meta = f.metadata()
    meta["run"] = json.dumps(strip(json.loads(meta["run"])), sort_keys=True)
    ckpt.write_bytes(st_save(st_load(ckpt.read_bytes()), metadata=meta))
    with pytest.raises(UserError, match=r"td3bc\.engine is 'fast' there, 'reference' now"):
        train(path, tmp_path / "run", steps=40, config=SMALL, **kw)
    res = train(path, tmp_path / "run", steps=40, config=replace(SMALL, engine="fast"), **kw)
    assert res.resumed_from == 20 and res.steps == 40


def test_the_raw_form_is_the_default_and_is_recorded(toy, tmp_path):
    """The paper's Eq. 9 as printed (lambda * Q - (pi - a)^2) unless told otherwise: the form and lambda
    are in every curve row and in the bundle's manifest."""
    path, _ = toy
    res = train(path, tmp_path / "raw", lambda_=0.5, steps=100, eval_every=50, progress=False,
                config=replace(SMALL, form="normalized"))  # the train() argument wins over the config's
    rows = _curve(res.curve_path)
    assert {r["form"] for r in rows} == {"raw"} and {float(r["lambda"]) for r in rows} == {0.5}
    assert float(rows[-1]["lambda_eff"]) == pytest.approx(0.5)
    m = load_bundle(res.bundle_path).manifest
    assert m["lambda_form"] == "raw" and m["lambda"] == 0.5 and m["td3bc_config"]["form"] == "raw"
    assert TD3BCConfig().form == "raw"


def test_missing_or_bad_dataset_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no such dataset"):
        train(tmp_path / "nope.npz", tmp_path / "out", progress=False)
    bad = tmp_path / "bad.npz"
    np.savez(bad, observations=np.zeros((4, 36), np.float32))
    with pytest.raises(UserError, match="missing key"):
        train(bad, tmp_path / "out", progress=False)
    notzip = tmp_path / "text.npz"
    notzip.write_text("hello")
    with pytest.raises(UserError, match="not a transition dataset"):
        train(notzip, tmp_path / "out", progress=False)
    obj = tmp_path / "obj.npz"
    np.savez(obj, observations=np.array([{"a": 1}], dtype=object))
    with pytest.raises(UserError):
        load_train_data(obj)


def test_train_seeds_one_folder_per_seed(toy, tmp_path):
    path, _ = toy
    results = train_seeds(path, tmp_path / "seeds", seeds=[0, 1], steps=60, eval_every=30, progress=False, config=SMALL)
    assert [r.seed for r in results] == [0, 1]
    assert [r.out_dir.name for r in results] == ["seed_0", "seed_1"]
    a, b = (load_bundle(r.bundle_path) for r in results)
    assert a.manifest["seed"] == 0 and b.manifest["seed"] == 1
    obs = load_train_data(path).arrays["observations"][:5]
    assert not np.array_equal(a.act(obs), b.act(obs))
    named = train_seeds(path, tmp_path / "seeds2", seeds=[2], steps=30, eval_every=30, progress=False, config=SMALL,
                        bundle_path=tmp_path / "agents" / "toy")
    assert named[0].bundle_path == tmp_path / "agents" / "toy-seed2"
    load_bundle(named[0].bundle_path)


def test_checkpoint_holds_no_pickle(toy, tmp_path):
    path, _ = toy
    res = train(path, tmp_path / "run", steps=30, eval_every=30, progress=False, config=SMALL)
    head = res.checkpoint_path.read_bytes()[:8]
    n = int.from_bytes(head, "little")
    header = json.loads(res.checkpoint_path.read_bytes()[8 : 8 + n])  # safetensors: JSON header + raw tensors
    assert "__metadata__" in header and any(k.startswith("adam.critic.") for k in header)
    for p in res.out_dir.rglob("*"):
        assert p.suffix not in {".pt", ".pth", ".pkl", ".pickle", ".ckpt"}


# ---- critics narrower than the actor (TD3BCConfig.critic_hidden_sizes, --critic-hidden)


def test_critic_widths_are_recorded_and_part_of_the_runs_config(toy, tmp_path):
    path, _ = toy
    kw = dict(eval_every=20, progress=False)
    res = train(path, tmp_path / "run", steps=20, config=replace(SMALL, critic_hidden_sizes=(16, 16)), **kw)
    assert json.loads((res.out_dir / RUN_FILE).read_text())["td3bc"]["critic_hidden_sizes"] == [16, 16]
    agent = load_bundle(res.bundle_path, load_critic=False)
    assert agent.manifest["td3bc_config"]["critic_hidden_sizes"] == [16, 16]
    assert agent.manifest["network"]["hidden_sizes"] == [64, 64]  # the shipped actor keeps its widths
    assert res.config.critic_widths == (16, 16)
    with pytest.raises(UserError, match=r"td3bc\.critic_hidden_sizes is \[16, 16\] there, \[64, 64\] now"):
        train(path, tmp_path / "run", steps=40, config=SMALL, **kw)


def test_a_run_from_before_the_critic_field_resumes_with_critics_as_wide_as_the_actor(toy, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    path, _ = toy
    kw = dict(eval_every=20, progress=False)
    train(path, tmp_path / "run", steps=20, config=SMALL, **kw)

    def strip(run: dict) -> dict:
        return run | {"td3bc": {k: v for k, v in run["td3bc"].items() if k != "critic_hidden_sizes"}}

    run_path, ckpt = tmp_path / "run" / RUN_FILE, tmp_path / "run" / CHECKPOINT_FILE
    run_path.write_text(json.dumps(strip(json.loads(run_path.read_text()))))
    with safe_open(str(ckpt), framework="pt") as f:
        meta = f.metadata()
    meta["run"] = json.dumps(strip(json.loads(meta["run"])), sort_keys=True)
    ckpt.write_bytes(st_save(st_load(ckpt.read_bytes()), metadata=meta))
    with pytest.raises(UserError, match=r"td3bc\.critic_hidden_sizes is \[64, 64\] there, \[16, 16\] now"):
        train(path, tmp_path / "run", steps=40, config=replace(SMALL, critic_hidden_sizes=(16, 16)), **kw)
    res = train(path, tmp_path / "run", steps=40, config=SMALL, **kw)
    assert res.resumed_from == 20 and res.steps == 40


@pytest.mark.parametrize("command", ["train", "sweep"])
@pytest.mark.parametrize("extra, expected", [
    (["--critic-hidden", "256,x"], "--critic-hidden '256,x': expected comma-separated layer widths"),
    (["--critic-hidden", "0"], "--critic-hidden '0': every layer width must be >= 1"),
    (["--hidden", "64,64", "--critic-hidden", "16", "--engine", "fast"],
     "--critic-hidden 16: the fast engine trains critics as wide as the actor (--hidden 64,64); "
     "use --engine reference"),
])
def test_train_and_sweep_check_critic_hidden_before_any_folder(toy, tmp_path, capsys, command, extra, expected):
    from testbed.cli import main

    path, _ = toy
    out = tmp_path / "out"
    assert main(["agents", command, str(path), *extra, "--out", str(out), "--runs", str(tmp_path / "runs")]
                if command == "train" else ["agents", command, str(path), *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ldt: error: ") and expected in err and err.count("\n") == 1, err
    assert not out.exists() and not (tmp_path / "runs").exists()
