"""TD3+BC: the reference engine (autograd), the fast engine held equal to it, and their parts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from testbed.errors import UserError
from testbed.rl.td3bc import (
    TD3BC,
    Batch,
    Normalizer,
    NumpyPolicy,
    TD3BCConfig,
    actor_param_shapes,
    critic_param_shapes,
)
from testbed.rl.td3bc_fast import TD3BCFast, bf16_native
from testbed.rl.train import make_agent

S, A = 36, 3
ENGINES = ("reference", "fast")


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


def _agent(form="normalized", lam=2.5, engine="fast", seed=0, **kw):
    obs, act = _data()
    cfg = TD3BCConfig(form=form, lambda_=lam, engine=engine, **kw)
    return make_agent(cfg, Normalizer.fit(obs, act, cfg), seed=seed)


def _weights(ag) -> dict[str, torch.Tensor]:
    """Actor and critics in the bundle layout, whichever engine."""
    return ag.actor_tensors() | ag.critic_tensors()


def _target_weights(ag) -> dict[str, torch.Tensor]:
    """The target networks in the bundle layout, whichever engine."""
    if isinstance(ag, TD3BCFast):
        return {n: t.clone() for (n, _), t in zip(ag._a_shapes + ag._c_shapes, ag.actor_target + ag.critic_target)}
    twin = TD3BC(ag.cfg, ag.norm)
    twin.actor.load_state_dict(ag.actor_target.state_dict())
    twin.critics.load_state_dict(ag.critics_target.state_dict())
    return {k: v for k, v in _weights(twin).items() if not k.startswith("norm.")}


def _flat(ag, which: str) -> torch.Tensor:
    """All parameters of one network ("actor", "critic", "actor_target", "critic_target") as one vector."""
    if isinstance(ag, TD3BCFast):
        return getattr(ag, f"{which}_flat").clone()
    module = {"actor": ag.actor, "critic": ag.critics, "actor_target": ag.actor_target,
              "critic_target": ag.critics_target}[which]
    return torch.cat([p.detach().flatten() for p in module.parameters()])


# ---- the two engines


def test_parameter_counts_are_the_published_networks():
    """sfujim/TD3_BC's networks at 36 -> 256 -> 256 -> 3: 76,035 actor and 2 x 76,289 critic parameters."""
    cfg = TD3BCConfig()
    ref = _agent(engine="reference")
    n_actor = sum(int(np.prod(s)) for _, s in actor_param_shapes(cfg))
    n_critic = sum(int(np.prod(s)) for _, s in critic_param_shapes(cfg))
    assert n_actor == sum(p.numel() for p in ref.actor.parameters()) == 76_035
    assert n_critic == sum(p.numel() for p in ref.critics.parameters()) == 152_578
    assert _flat(_agent(engine="fast"), "actor").numel() == n_actor
    assert _flat(_agent(engine="fast"), "critic").numel() == n_critic


def test_each_engine_refuses_a_config_naming_the_other():
    obs, act = _data()
    with pytest.raises(UserError, match="engine 'fast'"):
        TD3BC.from_dataset(TD3BCConfig(engine="fast"), obs, act)
    with pytest.raises(UserError, match="engine 'reference'"):
        TD3BCFast.from_dataset(TD3BCConfig(), obs, act)
    with pytest.raises(UserError, match="bf16.*engine 'fast'"):
        TD3BCConfig(matmul_precision="bf16")
    with pytest.raises(UserError, match="engine 'turbo' is not one of"):
        TD3BCConfig(engine="turbo")
    with pytest.raises(UserError, match="workers"):
        ref = _agent(engine="reference")
        ref.train_steps(ref.make_buffer(obs, act, np.zeros(len(obs)), obs, np.zeros(len(obs))), 1, workers=2)


@pytest.mark.parametrize("hidden", [(256, 256), (64, 32, 48)])
def test_same_seed_same_initial_networks(hidden):
    ref = _agent(engine="reference", hidden_sizes=hidden, seed=4)
    fast = _agent(engine="fast", hidden_sizes=hidden, seed=4)
    wr, wf = _weights(ref), _weights(fast)
    assert sorted(wr) == sorted(wf)
    for k in wr:
        assert torch.equal(wr[k], wf[k]), k
    gen = torch.Generator().manual_seed(2)
    s, a = torch.randn(300, S, generator=gen), torch.rand(300, A, generator=gen) * 2 - 1
    torch.testing.assert_close(fast.critic_q(s, a), ref.critic_q(s, a), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.critic_q(s, a, target=True), ref.critic_q(s, a, target=True), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.policy(s), ref.policy(s), rtol=1e-5, atol=1e-6)
    obs, _ = _data(20)
    np.testing.assert_allclose(fast.act(obs), ref.act(obs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fast.act(obs[3]), ref.act(obs[3]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("form", ["normalized", "raw"])
@pytest.mark.parametrize("hidden", [(256, 256), (64, 64, 64)])
def test_updates_match_the_reference(form, hidden):
    """Six steps (three actor updates) of the fast engine and of the reference, same batches and
    noise: losses, lambda_eff, weights and target weights agree to float32 rounding."""
    ref = _agent(form=form, engine="reference", hidden_sizes=hidden)
    fast = _agent(form=form, engine="fast", hidden_sizes=hidden)
    gen = torch.Generator().manual_seed(5)
    for _ in range(6):
        b = _batch(gen)
        noise = torch.randn(256, A, generator=gen) * 0.2
        mine, theirs = fast.update(b, noise=noise), ref.update(b, noise=noise)
        assert sorted(mine) == sorted(theirs)
        for k, v in theirs.items():
            assert mine[k] == pytest.approx(v, rel=1e-4, abs=1e-5, nan_ok=True), k
    # Adam divides by sqrt(v): weights whose gradients are ~0 can differ by float noise times lr
    close = lambda x, y: torch.testing.assert_close(x, y, rtol=1e-4, atol=5e-5)  # noqa: E731
    wr, wf = _weights(ref), _weights(fast)
    for k in wr:
        close(wf[k], wr[k])
    tr, tf = _target_weights(ref), _target_weights(fast)
    assert sorted(tr) == sorted(tf)
    for k in tr:
        close(tf[k], tr[k])


def test_train_steps_draw_the_same_batches_and_noise_in_both_engines():
    """From one seed, both engines sample the same indices and smoothing noise from their own
    generator: 12 steps of train_steps end in the same figures and weights (to rounding)."""
    obs, act = _data()
    rew = np.random.default_rng(1).standard_normal(len(obs)).astype(np.float32)
    term = (np.arange(len(obs)) % 50 == 49).astype(np.float32)
    out = {}
    for engine in ENGINES:
        ag = _agent(engine=engine, hidden_sizes=(64, 64), batch_size=64, seed=9)
        buf = ag.make_buffer(obs, act, rew, np.roll(obs, -1, 0), term)
        out[engine] = (ag.train_steps(buf, 12), _weights(ag))
    (st_r, w_r), (st_f, w_f) = out["reference"], out["fast"]
    assert st_f == pytest.approx(st_r, rel=1e-4, abs=1e-6)
    for k in w_r:
        torch.testing.assert_close(w_f[k], w_r[k], rtol=1e-4, atol=5e-5)


@pytest.mark.parametrize("engine", ENGINES)
def test_update_changes_weights_and_losses_are_finite(engine):
    ag = _agent(engine=engine)
    gen = torch.Generator().manual_seed(1)
    actor0, critic0 = _flat(ag, "actor"), _flat(ag, "critic")
    out1 = ag.update(_batch(gen))
    critic1 = _flat(ag, "critic")
    assert torch.equal(_flat(ag, "actor"), actor0)  # first step: critics only
    out2 = ag.update(_batch(gen))
    assert not torch.equal(critic1, critic0)
    assert not torch.equal(_flat(ag, "actor"), actor0)
    for k in ("critic_loss", "mean_q"):
        assert np.isfinite(out1[k]) and np.isfinite(out2[k])
    for k in ("actor_loss", "lambda_eff", "bc_mse"):
        assert np.isnan(out1[k]) and np.isfinite(out2[k])  # first step: no actor update yet
    assert (out1["actor_updated"], out2["actor_updated"]) == (0.0, 1.0)


def test_target_policy_smoothing_noise_is_clipped():
    """The fast engine's a' buffer (the reference's clip is held equal by the tests above)."""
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


@pytest.mark.parametrize("engine", ENGINES)
def test_actor_and_targets_update_only_every_policy_freq_steps(engine):
    ag = _agent(policy_freq=3, engine=engine)
    gen = torch.Generator().manual_seed(4)
    a0, at0, ct0 = _flat(ag, "actor"), _flat(ag, "actor_target"), _flat(ag, "critic_target")
    for _ in range(2):
        ag.update(_batch(gen))
        assert torch.equal(_flat(ag, "actor"), a0)
        assert torch.equal(_flat(ag, "actor_target"), at0)
        assert torch.equal(_flat(ag, "critic_target"), ct0)
    critic_before = _flat(ag, "critic")
    ag.update(_batch(gen))
    assert not torch.equal(_flat(ag, "actor"), a0)
    # soft update: theta' = tau * theta + (1 - tau) * theta'
    torch.testing.assert_close(_flat(ag, "actor_target"), 0.995 * at0 + 0.005 * _flat(ag, "actor"))
    torch.testing.assert_close(_flat(ag, "critic_target"), 0.995 * ct0 + 0.005 * _flat(ag, "critic"))
    assert not torch.equal(_flat(ag, "critic"), critic_before)


@pytest.mark.parametrize("form", ["normalized", "raw"])
@pytest.mark.parametrize("engine", ENGINES)
def test_lambda_eff(form, engine):
    lam = 0.05
    ag = _agent(form=form, lam=lam, engine=engine)
    gen = torch.Generator().manual_seed(6)
    ag.update(_batch(gen))
    b = _batch(gen)
    before = ag.state_dict()
    out = ag.update(b)
    # recompute with the pre-update actor and the (already updated) critics
    probe = _agent(form=form, lam=lam, engine=engine)
    probe.load_state_dict(before)
    if engine == "fast":
        probe.critic_flat.copy_(ag.critic_flat)
    else:
        probe.critics.load_state_dict(ag.critics.state_dict())
    q1 = probe.critic_q(b.observations, probe.policy(b.observations))[0]
    want = lam / float(q1.abs().mean()) if form == "normalized" else lam
    assert out["lambda_eff"] == pytest.approx(want, rel=1e-5)
    bc = float(((probe.policy(b.observations) - b.actions) ** 2).mean())
    assert out["bc_mse"] == pytest.approx(bc, rel=1e-5)
    assert out["actor_loss"] == pytest.approx(-want * float(q1.mean()) + bc, rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("engine", ENGINES)
def test_normalisation_round_trip_and_act_in_physical_units(engine):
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
    ag = _agent(engine=engine)
    x = torch.from_numpy(ag.norm.encode(obs[:5]))
    want = ag.norm.unscale(ag.policy(x).numpy())
    np.testing.assert_allclose(ag.act(obs[:5]), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ag.act(obs[3]), want[3], rtol=1e-5, atol=1e-5)
    lo, hi = ag.norm.act_low, ag.norm.act_high
    out = ag.act(obs)
    assert (out >= lo - 1e-5).all() and (out <= hi + 1e-5).all()


@pytest.mark.parametrize("engine", ENGINES)
def test_state_dict_round_trip_continues_identically(engine):
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    obs, act = _data()
    a1 = _agent(engine=engine, hidden_sizes=(32, 32), batch_size=32, seed=7)
    buf = a1.make_buffer(obs, act, np.zeros(len(obs)), obs, np.zeros(len(obs)))
    a1.train_steps(buf, 5, read=False)  # the running figures travel too
    sd = st_load(st_save(a1.state_dict()))  # through safetensors, as a checkpoint
    a2 = _agent(engine=engine, hidden_sizes=(32, 32), batch_size=32, seed=99)
    a2.load_state_dict(sd)
    r1, r2 = a1.train_steps(buf, 7), a2.train_steps(buf, 7)
    assert r1 == r2
    for which in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(_flat(a1, which), _flat(a2, which)), which
    first = sorted(sd)[0]
    with pytest.raises(UserError, match="missing"):
        a2.load_state_dict({k: v for k, v in sd.items() if k != first})


@pytest.mark.parametrize("engine", ENGINES)
def test_train_steps_is_seeded_and_chunking_does_not_matter(engine):
    obs, act = _data()
    runs = []
    for chunks in ([12], [5, 7], [1] * 12):
        ag = _agent(engine=engine, hidden_sizes=(32, 32), batch_size=64, seed=3)
        buf = ag.make_buffer(obs, act, np.ones(len(obs)), obs, np.zeros(len(obs)))
        for n in chunks:
            ag.train_steps(buf, n, read=False)
        runs.append((_flat(ag, "actor"), ag.read_stats()))
    for w, st in runs[1:]:
        assert torch.equal(w, runs[0][0])
        assert st == pytest.approx(runs[0][1], rel=1e-6)


def _assert_two_workers_same_as_one(cfg: TD3BCConfig) -> None:
    """Nine steps with one worker and with two from the same seed: the same stats and every tensor equal."""
    obs, act = _data()
    runs = []
    for workers in (1, 2):
        ag = TD3BCFast.from_dataset(cfg, obs, act, seed=11)
        buf = ag.make_buffer(obs, act, np.ones(len(obs)), obs, np.zeros(len(obs)))
        st = ag.train_steps(buf, 9, workers=workers)
        runs.append((ag.state_dict(), st))
    (sd1, st1), (sd2, st2) = runs
    assert st1 == st2
    for k in sd1:
        assert torch.equal(sd1[k], sd2[k]), (cfg.hidden_sizes, cfg.matmul_precision, k)


def test_two_workers_give_the_same_values_as_one():
    cfg = TD3BCConfig(hidden_sizes=(64, 64, 64), batch_size=64, engine="fast")  # three hidden layers: the split paths
    _assert_two_workers_same_as_one(cfg)
    obs, act = _data()
    ag = TD3BCFast.from_dataset(cfg, obs, act, seed=11)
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
        _assert_two_workers_same_as_one(TD3BCConfig(hidden_sizes=hidden, batch_size=64, matmul_precision="bf16",
                                                    engine="fast"))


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
        cfg = TD3BCConfig(matmul_precision=prec, engine="fast")
        ag = TD3BCFast.from_dataset(cfg, d["observations"], d["actions"], seed=0)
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


@pytest.mark.parametrize("engine", ENGINES)
def test_numpy_policy_is_the_agents_actor(engine):
    """The CAV's numpy actor (from the bundle tensors) acts as the agent does, for one observation
    (preallocated row buffers; its time is a host figure of ``ldt agents bench``, docs/agents.md)
    and for a batch; a returned action is not overwritten by the next call."""
    ag = _agent(engine=engine)
    pol = NumpyPolicy.from_tensors(ag.actor_tensors())
    obs, _ = _data(50)
    first = pol.act(obs[0])
    kept = first.copy()
    singles = np.stack([pol.act(o) for o in obs])
    np.testing.assert_array_equal(first, kept)
    np.testing.assert_allclose(singles, ag.act(obs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pol.act(obs), ag.act(obs), rtol=1e-5, atol=1e-5)


def test_bench_smoke():
    from testbed.rl.bench import format_table, run_bench

    res = run_bench(steps=3, warmup=1, repeat=1, variants=(("reference", "fp32", 1, 1), ("fast", "fp32", 1, 1)),
                    include_d3rlpy=False, inference_calls=50, synthetic_size=2000)
    ours = [r for r in res["rows"] if r["kind"] == "ours"]
    assert [r["engine"] for r in ours] == ["reference", "fast"]
    assert [r["train_default"] for r in ours] == [True, False]  # what `ldt agents train` runs unless told
    for row in ours:
        assert row["steps_per_s"] > 0 and row["ratio_vs_d3rlpy"] is None
    # same seed, same batches: both engines end their round with the same losses (to rounding)
    assert ours[0]["final_losses"] == pytest.approx(ours[1]["final_losses"], rel=1e-4)
    assert res["inference"]["p99_us"] > 0
    text = format_table(res)
    assert "reference fp32, 1 worker, 1 thread *" in text and "fast fp32, 1 worker, 1 thread" in text
    assert "p99" in text
    ceilings = [r for r in res["rows"] if r["kind"] == "ceiling"]
    assert [r["threads"] for r in ceilings] == [1, 2]
    assert all(r["steps_per_s"] > 0 and r["macs_per_step"] == pytest.approx(215.4e6, rel=1e-3) for r in ceilings)
    assert "ceiling: products alone, 2 threads" in text


def test_bench_skips_bf16_where_the_cpu_would_emulate_it(monkeypatch):
    import testbed.rl.bench as bench

    monkeypatch.setattr(bench, "bf16_native", lambda: False)
    res = bench.run_bench(steps=2, warmup=0, repeat=1, variants=(("fast", "bf16", 1, 1),), include_d3rlpy=False,
                          ceiling_threads=(), inference_calls=20, synthetic_size=2000)
    (row,) = res["rows"]
    assert row["kind"] == "ours" and "no bf16 hardware" in row["skipped"] and "steps_per_s" not in row
    assert res["inference"]["p99_us"] > 0  # measured on an fp32 agent made for it
    assert "no bf16 hardware" in bench.format_table(res)


# --------------------------------------------------------------------------
# critic widths apart from the actor's (a wide shipped actor, narrow training-only critics)


def test_critic_widths_default_to_the_actors_and_round_trip():
    cfg = TD3BCConfig(hidden_sizes=(64, 32))
    assert cfg.critic_widths == (64, 32)
    assert [s for _, s in critic_param_shapes(cfg)][0::2] == [(2, S + A, 64), (2, 64, 32), (2, 32, 1)]
    assert cfg.to_dict()["critic_hidden_sizes"] == [64, 32]  # recorded as trained
    assert TD3BCConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if k != "critic_hidden_sizes"}  # a config from before the field
    assert TD3BCConfig.from_dict(old).critic_widths == (64, 32)
    narrow = TD3BCConfig(hidden_sizes=(64, 32), critic_hidden_sizes=[16])
    assert narrow.critic_widths == (16,) and TD3BCConfig.from_dict(narrow.to_dict()) == narrow
    with pytest.raises(UserError, match="critic_hidden_sizes must be positive"):
        TD3BCConfig(critic_hidden_sizes=(16, 0))


def test_reference_engine_trains_narrow_critics_under_a_wide_actor():
    cfg_kw = dict(hidden_sizes=(64, 64, 64), critic_hidden_sizes=(16, 8), batch_size=64)
    ag = _agent(engine="reference", seed=5, **cfg_kw)
    cfg = ag.cfg
    # the actor has the actor's widths, each twin critic its own
    layers = {k: tuple(v.shape) for k, v in ag.actor_tensors().items() if k.startswith("actor.")}
    assert layers == dict(actor_param_shapes(cfg))
    assert {k: tuple(v.shape) for k, v in ag.critic_tensors().items()} == dict(critic_param_shapes(cfg))
    assert ag.critic_tensors()["critic.0.weight"].shape == (2, S + A, 16)
    assert ag.critic_tensors()["critic.2.weight"].shape == (2, 8, 1)
    before = {k: v.clone() for k, v in _weights(ag).items()}
    gen = torch.Generator().manual_seed(2)
    for _ in range(4):  # policy_freq 2: the actor is updated too
        stats = ag.update(_batch(gen, 64))
        assert np.isfinite(stats["critic_loss"]) and np.isfinite(stats["mean_q"])
    after = _weights(ag)
    assert all(not torch.equal(before[k], after[k]) for k in ("actor.0.weight", "critic.0.weight"))
    # a checkpoint of it loads into a fresh agent of the same config
    again = _agent(engine="reference", seed=6, **cfg_kw)
    again.load_state_dict(ag.state_dict())
    assert all(torch.equal(v, _weights(again)[k]) for k, v in after.items())


def test_the_fast_engine_refuses_critics_of_other_widths_naming_the_option():
    with pytest.raises(UserError, match=r"critic_hidden_sizes \[16\] differ from hidden_sizes \[32, 32\].*"
                                        r"use engine 'reference'"):
        TD3BCConfig(hidden_sizes=(32, 32), critic_hidden_sizes=(16,), engine="fast")
    same = TD3BCConfig(hidden_sizes=(32, 32), critic_hidden_sizes=(32, 32), engine="fast")  # equal widths are fine
    assert isinstance(make_agent(same, Normalizer.fit(*_data(), same)), TD3BCFast)


def test_a_manifest_naming_critic_widths_gets_critic_shapes_of_those_widths():
    from testbed.bundles.manifest import BundleError, critic_tensor_shapes, network_shape

    net = {"obs_dim": S, "act_dim": A, "hidden_sizes": [64, 64, 64]}
    same = network_shape("b", {"network": net | {"critic": None}})
    narrow = network_shape("b", {"network": net | {"critic": {"n": 2, "hidden_sizes": [16, 8]}}})
    assert critic_tensor_shapes(same)["critic.0.weight"] == (2, S + A, 64) and len(critic_tensor_shapes(same)) == 8
    cfg = TD3BCConfig(hidden_sizes=(64, 64, 64), critic_hidden_sizes=(16, 8))
    assert critic_tensor_shapes(narrow) == dict(critic_param_shapes(cfg))
    with pytest.raises(BundleError, match="critic.hidden_sizes must be a non-empty list of positive integers"):
        network_shape("b", {"network": net | {"critic": {"n": 2, "hidden_sizes": [16, 0]}}})


@pytest.mark.parametrize("engine", ENGINES)
def test_raw_actor_loss_is_the_papers_eq_9_by_hand(engine):
    """The raw form's actor loss on a 4-transition batch of a 2-3-1 network, computed here in numpy from
    the weights: ``-lambda * mean Q_1(s, pi(s)) + mean((pi(s) - a)^2)`` (the paper's Eq. 9 as a loss),
    with the actor before the step and the critics after their step of the same update."""
    S2, A1, lam = 2, 1, 0.5
    cfg = TD3BCConfig(obs_dim=S2, act_dim=A1, hidden_sizes=(3,), lambda_=lam, policy_freq=1, batch_size=4,
                      engine=engine)
    assert cfg.form == "raw"  # the default
    norm = Normalizer(np.zeros(S2, np.float32), np.ones(S2, np.float32), -np.ones(A1, np.float32),
                      np.ones(A1, np.float32))
    ag = make_agent(cfg, norm, seed=3)
    s = torch.tensor([[0.5, -1.0], [1.5, 0.25], [-0.75, 0.0], [0.1, 2.0]])
    a = torch.tensor([[0.2], [-0.6], [0.9], [0.0]])
    batch = Batch(observations=s, actions=a, rewards=torch.tensor([[1.0], [0.0], [0.5], [-1.0]]),
                  next_observations=s.flip(0), not_done=torch.ones(4, 1))
    actor = {k: v.double().numpy() for k, v in ag.actor_tensors().items() if k.startswith("actor.")}
    out = ag.update(batch, noise=torch.zeros(4, A1))
    critic = {k: v.double().numpy() for k, v in ag.critic_tensors().items()}
    x = s.double().numpy()
    relu = lambda z: np.maximum(z, 0.0)  # noqa: E731
    pi = np.tanh(relu(x @ actor["actor.0.weight"] + actor["actor.0.bias"]) @ actor["actor.1.weight"]
                 + actor["actor.1.bias"])
    h = relu(np.concatenate([x, pi], 1) @ critic["critic.0.weight"][0] + critic["critic.0.bias"][0])
    q1 = h @ critic["critic.1.weight"][0] + critic["critic.1.bias"][0]
    bc = float(np.mean((pi - a.double().numpy()) ** 2))
    want = -lam * float(q1.mean()) + bc
    assert out["actor_updated"] == 1.0
    assert out["lambda_eff"] == pytest.approx(lam)
    assert out["bc_mse"] == pytest.approx(bc, rel=1e-5)
    assert out["actor_loss"] == pytest.approx(want, rel=1e-5, abs=1e-6)
    # the normalised form on the same step differs by the 1 / mean|Q| factor
    norm_out = make_agent(replace(cfg, form="normalized"), norm, seed=3).update(batch, noise=torch.zeros(4, A1))
    assert norm_out["lambda_eff"] == pytest.approx(lam / float(np.abs(q1).mean()), rel=1e-5)
