"""The training-time evaluation drives among replayed traffic by default (the paper's HiL), reactive on request."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

import testbed.rl.env as env_mod
from testbed.cli import build_parser
from testbed.errors import UserError
from testbed.rl import sweep as sweep_mod
from testbed.rl.env import DEFAULT_EVAL_TRAFFIC, EnvError, evaluate_policy
from testbed.twin.replay import TRAFFIC_MODES
from tests.rl.test_env_replay import SHORT, block_log, follow_route


def test_the_defaults_agree_and_are_the_papers_hil():
    assert DEFAULT_EVAL_TRAFFIC == sweep_mod.EVAL_TRAFFIC == "replay"
    assert set(sweep_mod.EVAL_TRAFFIC_MODES) == set(TRAFFIC_MODES)
    parser = build_parser()
    for sub in ("train", "sweep"):
        args = parser.parse_args(["agents", sub, "d.npz", "--out", "x"])
        assert args.eval_traffic == sweep_mod.EVAL_TRAFFIC
        assert parser.parse_args(["agents", sub, "d.npz", "--out", "x", "--eval-traffic", "reactive"]
                                 ).eval_traffic == "reactive"
    assert sweep_mod.SweepSpec("d.npz", "out").evaluation_seeds()["traffic"] == "replay"


def test_evaluate_policy_replays_the_world_seeds_log(tmp_path, monkeypatch):
    """Without an env, evaluate_policy builds a replay world on the cached log of its world seed."""
    log = block_log(tmp_path / "log.parquet", stream=True)
    asked = []

    def fake_log(intersection, seed, *a, **k):
        asked.append((intersection, seed))
        return log

    monkeypatch.setattr(env_mod, "ensure_replay_log", fake_log)
    try:
        res = evaluate_policy(follow_route(5.0), 1, episodes=2, seed=3, density="mixed", config=SHORT)
        assert asked == [(1, 3)]
        assert res["traffic"] == "replay"
        assert [e["traffic"] for e in res["episodes_detail"]] == ["replay", "replay"]
        again = evaluate_policy(follow_route(5.0), 1, episodes=2, seed=3, density="mixed", config=SHORT,
                                traffic="replay")
        assert asked == [(1, 3)] and again["normalized_reward"] == res["normalized_reward"]  # the env is kept
        with pytest.raises(EnvError, match="traffic 'recorded'"):
            evaluate_policy(follow_route(5.0), 1, episodes=1, seed=3, config=SHORT, traffic="recorded")
        assert len(env_mod._CACHE) == 1  # the refusal came before the cached world closed
    finally:
        env_mod.close_cached_envs()


def test_the_sweep_evaluates_on_its_traffic_and_records_it(tmp_path, monkeypatch):
    """run_one passes the spec's traffic to every evaluation and records it with the seeds."""
    calls, recorded = [], {}

    def fake_evaluate(act, intersection, **kw):
        calls.append(kw)
        return {"normalized_reward": 0.5, "collisions": 0.0, "traffic": kw["traffic"]}

    def fake_train(dataset, folder, evaluate=None, run_fields=None, manifest_fields=None, **kw):
        figures = evaluate(lambda obs: obs)
        recorded.update(run=run_fields, manifest=manifest_fields)
        return SimpleNamespace(final=figures)

    monkeypatch.setattr(env_mod, "evaluate_policy", fake_evaluate)
    monkeypatch.setattr("testbed.rl.train.train", fake_train)
    for traffic in ("replay", "reactive"):
        spec = sweep_mod.SweepSpec("d.npz", str(tmp_path), lambdas=(0.05,), seeds=(0,), eval_traffic=traffic)
        run = sweep_mod.plan_sweep(spec)[0]
        sweep_mod.run_one(spec, run, "intersection-1", "right")
        assert calls[-1]["traffic"] == traffic and calls[-1]["seed"] == 0
        assert recorded["run"]["evaluation"]["traffic"] == traffic
        assert recorded["manifest"]["evaluation"]["seeds"]["traffic"] == traffic
    with pytest.raises(UserError, match="evaluation traffic 'live'"):
        sweep_mod.plan_sweep(sweep_mod.SweepSpec("d.npz", str(tmp_path), eval_traffic="live"))
