"""TD3+BC: the fast implementation against a straight port of sfujim/TD3_BC, and its parts."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from testbed.errors import UserError
from testbed.rl.td3bc import (
    Batch,
    bf16_native,
    Normalizer,
    NumpyPolicy,
    TD3BC,
    TD3BCConfig,
    actor_param_shapes,
    critic_param_shapes,
)

S, A = 36, 3


@pytest.fixture(autouse=True)
def _one_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def _data(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    obs = (rng.standard_normal((n, S)) * 3 + 1).astype(np.float32)
    act = np.stack([rng.uniform(0, 8, n), rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n)], 1).astype(np.float32)
    return obs, act


def _batch(gen, B=256):
    return Batch(
        observations=torch.randn(B, S, generator=gen),
        actions=torch.rand(B, A, generator=gen) * 2 - 1,
        rewards=torch.randn(B, 1, generator=gen),
        next_observations=torch.randn(B, S, generator=gen),
        not_done=(torch.rand(B, 1, generator=gen) > 0.1).float(),
    )


def _agent(form="normalized", lam=2.5, **kw):
    obs, act = _data()
    return TD3BC.from_dataset(TD3BCConfig(form=form, lambda_=lam, **kw), obs, act, seed=0)


# ---- a straight port of sfujim/TD3_BC (TD3_BC.py), max_action 1, for comparison


class RefActor(nn.Module):
    def __init__(self, s, a, h=256):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(s, h), nn.Linear(h, h), nn.Linear(h, a)

    def forward(self, x):
        return torch.tanh(self.l3(F.relu(self.l2(F.relu(self.l1(x))))))


class RefCritic(nn.Module):
    def __init__(self, s, a, h=256):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(s + a, h), nn.Linear(h, h), nn.Linear(h, 1)
        self.l4, self.l5, self.l6 = nn.Linear(s + a, h), nn.Linear(h, h), nn.Linear(h, 1)

    def forward(self, x, a):
        sa = torch.cat([x, a], 1)
        q1 = self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))
        q2 = self.l6(F.relu(self.l5(F.relu(self.l4(sa)))))
        return q1, q2

    def Q1(self, x, a):
        sa = torch.cat([x, a], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))


class RefTD3BC:
    def __init__(self, agent: TD3BC, alpha: float, form: str):
        self.actor, self.critic = RefActor(S, A), RefCritic(S, A)
        with torch.no_grad():
            P = agent.actor
            for lin, (w, b) in zip([self.actor.l1, self.actor.l2, self.actor.l3], [(P[0], P[1]), (P[2], P[3]), (P[4], P[5])]):
                lin.weight.copy_(w.t())
                lin.bias.copy_(b)
            C = agent.critic
            for k, lins in enumerate([[self.critic.l1, self.critic.l2, self.critic.l3], [self.critic.l4, self.critic.l5, self.critic.l6]]):
                for j, lin in enumerate(lins):
                    lin.weight.copy_(C[2 * j][k].t())
                    lin.bias.copy_(C[2 * j + 1][k, 0])
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.alpha, self.form, self.total_it = alpha, form, 0

    def train(self, b: Batch, noise: torch.Tensor) -> dict:
        self.total_it += 1
        out = {}
        with torch.no_grad():
            noise = noise.clamp(-0.5, 0.5)
            next_action = (self.actor_target(b.next_observations) + noise).clamp(-1, 1)
            t1, t2 = self.critic_target(b.next_observations, next_action)
            target_q = b.rewards + b.not_done * 0.99 * torch.min(t1, t2)
        c1, c2 = self.critic(b.observations, b.actions)
        critic_loss = F.mse_loss(c1, target_q) + F.mse_loss(c2, target_q)
        out["critic_loss"] = critic_loss.item()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        if self.total_it % 2 == 0:
            pi = self.actor(b.observations)
            q = self.critic.Q1(b.observations, pi)
            lmbda = self.alpha / q.abs().mean().detach() if self.form == "normalized" else self.alpha
            actor_loss = -lmbda * q.mean() + F.mse_loss(pi, b.actions)
            out["actor_loss"], out["lambda_eff"] = actor_loss.item(), float(lmbda)
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            for p, t in zip(self.critic.parameters(), self.critic_target.parameters()):
                t.data.copy_(0.005 * p.data + 0.995 * t.data)
            for p, t in zip(self.actor.parameters(), self.actor_target.parameters()):
                t.data.copy_(0.005 * p.data + 0.995 * t.data)
        return out


# ---- tests


def test_parameter_counts_match_the_reference():
    cfg = TD3BCConfig()
    n_actor = sum(int(np.prod(s)) for _, s in actor_param_shapes(cfg))
    n_critic = sum(int(np.prod(s)) for _, s in critic_param_shapes(cfg))
    assert n_actor == sum(p.numel() for p in RefActor(S, A).parameters()) == 76_035
    assert n_critic == sum(p.numel() for p in RefCritic(S, A).parameters()) == 152_578


def test_update_changes_weights_and_losses_are_finite():
    ag = _agent()
    gen = torch.Generator().manual_seed(1)
    actor0, critic0 = ag.actor_flat.clone(), ag.critic_flat.clone()
    out1 = ag.update(_batch(gen))
    out2 = ag.update(_batch(gen))
    assert not torch.equal(ag.critic_flat, critic0)
    assert not torch.equal(ag.actor_flat, actor0)
    for k in ("critic_loss", "mean_q"):
        assert np.isfinite(out1[k]) and np.isfinite(out2[k])
    for k in ("actor_loss", "lambda_eff", "bc_mse"):
        assert np.isnan(out1[k]) and np.isfinite(out2[k])  # first step: no actor update yet
    assert (out1["actor_updated"], out2["actor_updated"]) == (0.0, 1.0)


def test_ensemble_critic_equals_two_separate_critics():
    ag = _agent()
    ref = RefTD3BC(ag, 2.5, "normalized")
    gen = torch.Generator().manual_seed(2)
    s, a = torch.randn(300, S, generator=gen), torch.rand(300, A, generator=gen) * 2 - 1
    q = ag.critic_q(s, a)
    q1, q2 = ref.critic(s, a)
    torch.testing.assert_close(q[0], q1, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(q[1], q2, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ag.policy(s), ref.actor(s), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("form", ["normalized", "raw"])
def test_updates_match_the_reference_port(form):
    """Six steps (three actor updates) of ours and of the sfujim port, same batches and noise:
    losses, lambda_eff, weights and target weights agree to float32 rounding."""
    ag = _agent(form=form)
    ref = RefTD3BC(ag, 2.5, form)
    gen = torch.Generator().manual_seed(5)
    for _ in range(6):
        b = _batch(gen)
        noise = torch.randn(256, A, generator=gen) * 0.2
        mine, theirs = ag.update(b, noise=noise), ref.train(b, noise)
        for k, v in theirs.items():
            assert mine[k] == pytest.approx(v, rel=1e-4, abs=1e-5), k
    # Adam divides by sqrt(v): weights whose gradients are ~0 can differ by float noise times lr
    close = lambda x, y: torch.testing.assert_close(x, y, rtol=1e-4, atol=5e-5)  # noqa: E731
    close(ag.actor[0], ref.actor.l1.weight.t())
    close(ag.actor[4], ref.actor.l3.weight.t())
    close(ag.critic[2][1], ref.critic.l5.weight.t())
    close(ag.critic[4][0], ref.critic.l3.weight.t())
    close(ag.critic_target[0][0], ref.critic_target.l1.weight.t())
    close(ag.actor_target[2], ref.actor_target.l2.weight.t())


def test_target_policy_smoothing_noise_is_clipped():
    ag = _agent()
    gen = torch.Generator().manual_seed(3)
    b = _batch(gen)
    pi2 = ag.policy(b.next_observations, target=True)
    ag.update(b, noise=torch.full((256, A), 100.0))  # far beyond the clip
    a2 = ag._s2a2[:, S:]
    torch.testing.assert_close(a2, (pi2 + 0.5).clamp(-1, 1))
    # drawn noise: N(0, 0.2) clipped at 0.5; std of 768 draws within 0.03 (SE ~0.005)
    ag.update(_batch(gen))
    nz = ag._noise
    assert nz.abs().max() <= 0.5
    assert float(nz.std()) == pytest.approx(0.2, abs=0.03)
    assert float(ag._s2a2[:, S:].abs().max()) <= 1.0


def test_actor_and_targets_update_only_every_policy_freq_steps():
    ag = _agent(policy_freq=3)
    gen = torch.Generator().manual_seed(4)
    a0, at0, ct0 = ag.actor_flat.clone(), ag.actor_target_flat.clone(), ag.critic_target_flat.clone()
    for _ in range(2):
        ag.update(_batch(gen))
        assert torch.equal(ag.actor_flat, a0)
        assert torch.equal(ag.actor_target_flat, at0)
        assert torch.equal(ag.critic_target_flat, ct0)
    critic_before = ag.critic_flat.clone()
    actor_before = ag.actor_flat.clone()
    ag.update(_batch(gen))
    assert not torch.equal(ag.actor_flat, a0)
    # soft update: theta' = tau * theta + (1 - tau) * theta'
    torch.testing.assert_close(ag.actor_target_flat, 0.995 * at0 + 0.005 * ag.actor_flat)
    torch.testing.assert_close(ag.critic_target_flat, 0.995 * ct0 + 0.005 * ag.critic_flat)
    assert not torch.equal(ag.critic_flat, critic_before)
    assert not torch.equal(ag.actor_flat, actor_before)


@pytest.mark.parametrize("form", ["normalized", "raw"])
def test_lambda_eff(form):
    lam = 0.05
    ag = _agent(form=form, lam=lam)
    gen = torch.Generator().manual_seed(6)
    ag.update(_batch(gen))
    b = _batch(gen)
    actor_before = ag.actor_flat.clone()
    out = ag.update(b)
    # recompute with the pre-update actor and the (already updated) critic
    probe = _agent(form=form, lam=lam)
    probe.actor_flat.copy_(actor_before)
    probe.critic_flat.copy_(ag.critic_flat)
    q1 = probe.critic_q(b.observations, probe.policy(b.observations))[0]
    want = lam / float(q1.abs().mean()) if form == "normalized" else lam
    assert out["lambda_eff"] == pytest.approx(want, rel=1e-5)
    bc = float(((probe.policy(b.observations) - b.actions) ** 2).mean())
    assert out["bc_mse"] == pytest.approx(bc, rel=1e-5)
    assert out["actor_loss"] == pytest.approx(-want * float(q1.mean()) + bc, rel=1e-4, abs=1e-6)


def test_normalisation_round_trip_and_act_in_physical_units():
    obs, act = _data()
    for scaling in ("minmax", "quantile"):
        cfg = TD3BCConfig(action_scaling=scaling)
        norm = Normalizer.fit(obs, act, cfg)
        np.testing.assert_allclose(norm.obs_std, obs.std(0) + 1e-3, rtol=1e-5)
        np.testing.assert_allclose(norm.encode(obs).mean(0), 0, atol=1e-4)
        scaled = norm.scale(act)
        assert scaled.min() >= -1 and scaled.max() <= 1
        if scaling == "minmax":
            np.testing.assert_allclose(scaled.min(0), -1, atol=1e-6)
            np.testing.assert_allclose(scaled.max(0), 1, atol=1e-6)
            np.testing.assert_allclose(norm.unscale(scaled), act, rtol=1e-5, atol=1e-5)
    # a constant action dimension does not divide by zero
    const = act.copy()
    const[:, 2] = 0.25
    n2 = Normalizer.fit(obs, const, TD3BCConfig())
    np.testing.assert_allclose(n2.unscale(n2.scale(const)), const, atol=1e-6)
    # act() = unscale(tanh(MLP(encode(obs)))) for one observation and for a batch
    ag = _agent()
    x = torch.from_numpy(ag.norm.encode(obs[:5]))
    want = ag.norm.unscale(ag.policy(x).numpy())
    np.testing.assert_allclose(ag.act(obs[:5]), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ag.act(obs[3]), want[3], rtol=1e-5, atol=1e-5)
    lo, hi = ag.norm.act_low, ag.norm.act_high
    out = ag.act(obs)
    assert (out >= lo - 1e-5).all() and (out <= hi + 1e-5).all()


def test_state_dict_round_trip_continues_identically():
    obs, act = _data()
    a1 = TD3BC.from_dataset(TD3BCConfig(hidden_sizes=(32, 32), batch_size=32), obs, act, seed=7)
    buf = a1.make_buffer(obs, act, np.zeros(len(obs)), obs, np.zeros(len(obs)))
    a1.train_steps(buf, 5)
    sd = a1.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    a2 = TD3BC.from_dataset(TD3BCConfig(hidden_sizes=(32, 32), batch_size=32), obs, act, seed=99)
    a2.load_state_dict(sd)
    r1, r2 = a1.train_steps(buf, 7), a2.train_steps(buf, 7)
    assert r1 == r2
    assert torch.equal(a1.actor_flat, a2.actor_flat) and torch.equal(a1.critic_flat, a2.critic_flat)
    with pytest.raises(UserError, match="missing"):
        a2.load_state_dict({k: v for k, v in sd.items() if k != "actor.flat"})


def test_train_steps_is_seeded_and_chunking_does_not_matter():
    obs, act = _data()
    cfg = TD3BCConfig(hidden_sizes=(32, 32), batch_size=64)
    runs = []
    for chunks in ([12], [5, 7], [1] * 12):
        ag = TD3BC.from_dataset(cfg, obs, act, seed=3)
        buf = ag.make_buffer(obs, act, np.ones(len(obs)), obs, np.zeros(len(obs)))
        for n in chunks:
            ag.train_steps(buf, n, read=False)
        runs.append((ag.actor_flat.clone(), ag.read_stats()))
    for w, st in runs[1:]:
        assert torch.equal(w, runs[0][0])
        assert st == pytest.approx(runs[0][1], rel=1e-6)


def _assert_two_workers_same_as_one(cfg: TD3BCConfig) -> None:
    """Nine steps with one worker and with two from the same seed: the same stats and every tensor equal."""
    obs, act = _data()
    runs = []
    for workers in (1, 2):
        ag = TD3BC.from_dataset(cfg, obs, act, seed=11)
        buf = ag.make_buffer(obs, act, np.ones(len(obs)), obs, np.zeros(len(obs)))
        st = ag.train_steps(buf, 9, workers=workers)
        runs.append((ag.state_dict(), st))
    (sd1, st1), (sd2, st2) = runs
    assert st1 == st2
    for k in sd1:
        assert torch.equal(sd1[k], sd2[k]), (cfg.hidden_sizes, cfg.matmul_precision, k)


def test_two_workers_give_the_same_values_as_one():
    cfg = TD3BCConfig(hidden_sizes=(64, 64, 64), batch_size=64)  # three hidden layers: the split paths
    _assert_two_workers_same_as_one(cfg)
    obs, act = _data()
    ag = TD3BC.from_dataset(cfg, obs, act, seed=11)
    buf = ag.make_buffer(obs, act, np.ones(len(obs)), obs, np.zeros(len(obs)))
    with pytest.raises(UserError, match="workers"):
        ag.train_steps(buf, 1, workers=3)


def test_bf16_products_track_fp32_and_restore_the_global_setting():
    matmul = getattr(getattr(torch.backends, "mkldnn", None), "matmul", None)
    if matmul is None or not hasattr(matmul, "fp32_precision"):
        pytest.skip("this torch has no mkldnn matmul precision setting")
    before = matmul.fp32_precision
    outs = {}
    for prec in ("fp32", "bf16"):
        ag = _agent(matmul_precision=prec)
        gen = torch.Generator().manual_seed(8)
        for _ in range(4):
            outs[prec] = ag.update(_batch(gen), noise=torch.zeros(256, A))
    assert matmul.fp32_precision == before
    for k in ("critic_loss", "actor_loss", "lambda_eff"):
        assert outs["bf16"][k] == pytest.approx(outs["fp32"][k], rel=0.05), k


def _bf16_and_fp32(**kw):
    return {prec: _agent(matmul_precision=prec, **kw) for prec in ("fp32", "bf16")}


def test_bf16_losses_track_fp32_over_200_steps():
    """Same start, same 200 batches and noise: the mixed-precision losses follow fp32.
    Tolerance: per 50-step window, the means of critic loss, actor loss, lambda_eff
    and mean Q within 5 % (observed here: critic loss 1e-4, the others under 2 %)."""
    ags = _bf16_and_fp32()
    assert torch.equal(ags["fp32"].critic_flat, ags["bf16"].critic_flat)
    gen = torch.Generator().manual_seed(21)
    rows = {"fp32": [], "bf16": []}
    for _ in range(200):
        b = _batch(gen)
        noise = torch.randn(256, A, generator=gen) * 0.2
        for prec, ag in ags.items():
            rows[prec].append(ag.update(b, noise=noise))
    for lo in range(0, 200, 50):
        for k in ("critic_loss", "actor_loss", "lambda_eff", "mean_q"):
            m = {p: np.nanmean([r[k] for r in rows[p][lo : lo + 50]]) for p in rows}
            assert m["bf16"] == pytest.approx(m["fp32"], rel=0.05, abs=1e-3), (lo, k, m)
    # the parameters themselves stay close too (float32 masters, Adam in float32)
    rel = float((ags["bf16"].critic_flat - ags["fp32"].critic_flat).norm() / ags["fp32"].critic_flat.norm())
    assert rel < 0.05, rel  # observed ~0.017 (Adam's sign-like steps amplify tiny differences)


def test_bf16_weight_copies_are_refreshed_after_every_step():
    ag = _agent(matmul_precision="bf16", policy_freq=2)
    gen = torch.Generator().manual_seed(22)

    def fresh() -> None:
        for name in ("actor", "critic", "actor_target", "critic_target"):
            want = getattr(ag, f"{name}_flat").to(torch.bfloat16)
            assert torch.equal(getattr(ag, f"{name}_bf"), want), (ag.total_it, name)

    fresh()
    for _ in range(5):
        before = ag.critic_bf.clone()
        ag.update(_batch(gen))
        fresh()
        assert not torch.equal(ag.critic_bf, before)  # moved with the masters
    obs, act = _data()
    buf = ag.make_buffer(obs, act, np.ones(len(obs)), obs, np.zeros(len(obs)))
    for n in (1, 2, 3):
        ag.train_steps(buf, n)
        fresh()
    # loading a state re-casts the copies from the loaded masters
    other = _agent(matmul_precision="bf16")
    other.load_state_dict(ag.state_dict())
    assert torch.equal(other.critic_bf, ag.critic_bf) and torch.equal(other.actor_target_bf, ag.actor_target_bf)


def test_bf16_two_workers_give_the_same_values_as_one():
    for hidden in ((256, 256), (64, 64, 64)):
        _assert_two_workers_same_as_one(TD3BCConfig(hidden_sizes=hidden, batch_size=64, matmul_precision="bf16"))


@pytest.mark.skipif(not bf16_native(), reason="no bf16 hardware here: emulated, the 800 steps take minutes "
                    "(test_bf16_losses_track_fp32_over_200_steps still checks the arithmetic)")
def test_bf16_training_reaches_the_fp32_evaluation_on_the_toy(tmp_path):
    """The 1-D driving toy of test_train.py: 800 steps (256 x 256, batch 256) in each
    precision from the same seed; the evaluations agree within 0.1 normalised reward
    (observed: 0.966 vs 0.958) and both beat the behaviour policy (0.44) clearly."""
    from testbed.rl.train import load_dataset_arrays
    from tests.rl.test_train import make_toy, toy_evaluate

    path, behaviour = make_toy(tmp_path / "toy.npz")
    d = load_dataset_arrays(path)
    scores = {}
    for prec in ("fp32", "bf16"):
        cfg = TD3BCConfig(matmul_precision=prec)
        ag = TD3BC.from_dataset(cfg, d["observations"], d["actions"], seed=0)
        buf = ag.make_buffer(d["observations"], d["actions"], d["rewards"], d["next_observations"], d["terminals"])
        ag.train_steps(buf, 800)
        scores[prec] = toy_evaluate(ag.act)["normalized_reward"]
    assert scores["bf16"] == pytest.approx(scores["fp32"], abs=0.1), scores
    assert min(scores.values()) > behaviour + 0.2, (scores, behaviour)


def test_config_is_validated():
    with pytest.raises(UserError, match="form"):
        TD3BCConfig(form="sometimes")
    with pytest.raises(UserError, match="tau"):
        TD3BCConfig(tau=0)
    with pytest.raises(UserError, match="unknown keys"):
        TD3BCConfig.from_dict({"alpha": 2.5})
    cfg = TD3BCConfig(lambda_=0.5, form="raw")
    assert TD3BCConfig.from_dict(cfg.to_dict()) == cfg


def test_numpy_policy_single_observation_is_fast():
    ag = _agent()
    pol = NumpyPolicy.from_tensors(ag.actor_tensors())
    obs, _ = _data(200)
    for o in obs[:50]:
        pol.act(o)
    import time

    ts = []
    for o in obs:
        t = time.perf_counter_ns()
        pol.act(o)
        ts.append(time.perf_counter_ns() - t)
    # the budget is 1 ms for encode + policy + decode; the policy alone takes ~20 us here
    assert np.percentile(ts, 99) < 1_000_000


def test_bench_smoke():
    from testbed.rl.bench import format_table, run_bench

    res = run_bench(steps=3, warmup=1, repeat=1, variants=(("fp32", 1, 1),), include_d3rlpy=False,
                    inference_calls=50, synthetic_size=2000)
    row = res["rows"][0]
    assert row["kind"] == "ours" and row["steps_per_s"] > 0 and row["ratio_vs_d3rlpy"] is None
    assert res["inference"]["p99_us"] > 0
    text = format_table(res)
    assert "ours fp32, 1 worker, 1 thread" in text and "p99" in text
    ceilings = [r for r in res["rows"] if r["kind"] == "ceiling"]
    assert [r["threads"] for r in ceilings] == [1, 2]
    assert all(r["steps_per_s"] > 0 and r["macs_per_step"] == pytest.approx(215.4e6, rel=1e-3) for r in ceilings)
    assert "ceiling: products alone, 2 threads" in text


def test_bench_skips_bf16_where_the_cpu_would_emulate_it(monkeypatch):
    import testbed.rl.bench as bench

    monkeypatch.setattr(bench, "bf16_native", lambda: False)
    res = bench.run_bench(steps=2, warmup=0, repeat=1, variants=(("bf16", 1, 1),), include_d3rlpy=False,
                          ceiling_threads=(), inference_calls=20, synthetic_size=2000)
    (row,) = res["rows"]
    assert row["kind"] == "ours" and "no bf16 hardware" in row["skipped"] and "steps_per_s" not in row
    assert res["inference"]["p99_us"] > 0  # measured on an fp32 agent made for it
    assert "no bf16 hardware" in bench.format_table(res)
