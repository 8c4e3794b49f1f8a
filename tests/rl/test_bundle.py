"""Agent bundles from a trained TD3BC: round trip, size, the layout the format checks, no pickle.

The format's own checks (tampering, names, hashes) are tested without torch in tests/bundles.
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from safetensors.torch import save as st_save

from testbed.bundles.manifest import (
    ACTOR_FILE,
    CRITIC_FILE,
    MANIFEST,
    BundleError,
    NetworkShape,
    actor_tensor_shapes,
    bundle_sha256_tree,
    bundle_size,
    critic_tensor_shapes,
    manifest_sha256,
    sha256_hex,
)
from testbed.errors import UserError
from testbed.rl.bundle import load_bundle, save_bundle
from testbed.rl.td3bc import (
    TD3BC,
    NumpyPolicy,
    TD3BCConfig,
    actor_param_shapes,
    critic_param_shapes,
)


def _agent(seed=0):
    rng = np.random.default_rng(seed)
    obs = (rng.standard_normal((500, 36)) * 2).astype(np.float32)
    act = np.stack([rng.uniform(0, 8, 500), rng.uniform(-1, 1, 500), rng.uniform(-0.4, 0.4, 500)], 1).astype(np.float32)
    ag = TD3BC.from_dataset(TD3BCConfig(lambda_=0.05), obs, act, seed=seed)
    buf = ag.make_buffer(obs, act, np.ones(500), obs, np.zeros(500))
    ag.train_steps(buf, 4)
    return ag, obs


FIELDS = {
    "intersection": "i1", "direction": "left", "conditions": {"weather": ["clear"]},
    "dataset_sha256": "ab" * 32, "seed": 0, "training_steps": 4,
    "evaluation": {"normalized_reward": 0.5, "holdout_action_mse": float("nan")},
}


@pytest.fixture
def saved(tmp_path):
    ag, obs = _agent()
    path = save_bundle(tmp_path / "agents" / "i1-left", ag, FIELDS, include_critic=True)
    return ag, obs, path


def _rewrite_manifest(path, edit, rehash=True):
    m = json.loads((path / MANIFEST).read_text())
    edit(m)
    if rehash:
        m["manifest_sha256"] = manifest_sha256(m)
    (path / MANIFEST).write_text(json.dumps(m))


def test_round_trip_acts_identically(saved):
    ag, obs, path = saved
    loaded = load_bundle(path, load_critic=True)
    # what was saved is what is loaded: bit-identical to the numpy policy of the agent's own tensors
    mine = NumpyPolicy.from_tensors(ag.actor_tensors())
    np.testing.assert_array_equal(loaded.act(obs), mine.act(obs))
    np.testing.assert_array_equal(loaded.act(obs[7]), mine.act(obs[7]))
    # and the agent's torch forward pass, up to float32 rounding (other summation order in the products)
    np.testing.assert_allclose(loaded.act(obs), ag.act(obs), rtol=1e-5, atol=1e-5)
    m = loaded.manifest
    assert m["lambda"] == 0.05 and m["lambda_form"] == "raw"
    assert m["intersection"] == "i1" and m["direction"] == "left"
    assert m["network"]["hidden_sizes"] == [256, 256] and m["network"]["actor_parameters"] == 76_035
    assert m["evaluation"] == {"normalized_reward": 0.5, "holdout_action_mse": None}
    assert m["observation_normalization"]["mean"] == [float(x) for x in ag.norm.obs_mean]
    assert m["action_scale"]["units"] == ["m/s", "m/s", "rad/s"]
    assert set(m["files"]) == {ACTOR_FILE, CRITIC_FILE}
    for name, entry in m["files"].items():
        assert entry["bytes"] == (path / name).stat().st_size
    assert m["torch_version"] == torch.__version__ and m["testbed_version"]
    torch.testing.assert_close(loaded.critic["critic.1.weight"], ag.critic_tensors()["critic.1.weight"])
    assert loaded.tree_sha256 == bundle_sha256_tree(path)


def test_size_is_the_float32_weights(saved):
    _, _, path = saved
    sizes = bundle_size(path)
    # 76,035 actor + 4 x 36/3 normalisation floats, 4 bytes each, plus a small JSON header
    assert 76_035 * 4 < sizes[ACTOR_FILE] < 76_035 * 4 + 4096
    assert 152_578 * 4 < sizes[CRITIC_FILE] < 152_578 * 4 + 4096
    assert sizes[MANIFEST] < 16_000


def test_tampered_weights_are_refused(saved):
    _, _, path = saved
    data = bytearray((path / ACTOR_FILE).read_bytes())
    data[-10] ^= 0x01
    (path / ACTOR_FILE).write_bytes(bytes(data))
    with pytest.raises(BundleError, match=rf"{ACTOR_FILE}: sha256 .* does not match") as e:
        load_bundle(path)
    assert e.value.file == ACTOR_FILE and isinstance(e.value, UserError)


def test_consistently_edited_manifest_still_fails_on_the_weights(saved):
    _, _, path = saved
    # someone swaps the weights and rewrites the hashes: the manifest's own checks pass,
    # the weights then no longer match the manifest's normalisation values
    other, _ = _agent(seed=1)
    blob = st_save(other.actor_tensors())
    (path / ACTOR_FILE).write_bytes(blob)

    def edit(m):
        m["files"][ACTOR_FILE] = {"bytes": len(blob), "sha256": sha256_hex(blob)}

    _rewrite_manifest(path, edit)
    with pytest.raises(BundleError, match=rf"{ACTOR_FILE}: tensor norm.obs_mean differs"):
        load_bundle(path)


def test_nothing_is_unpickled(saved, monkeypatch):
    _, obs, path = saved

    def boom(*a, **k):
        raise AssertionError("unpickling attempted")

    monkeypatch.setattr(pickle, "loads", boom)
    monkeypatch.setattr(pickle, "load", boom)
    monkeypatch.setattr(pickle, "Unpickler", boom)
    monkeypatch.setattr(torch, "load", boom)
    loaded = load_bundle(path)
    assert loaded.act(obs[0]).shape == (3,)


def test_save_replaces_a_bundle_but_not_other_folders(saved, tmp_path):
    ag, obs, path = saved
    save_bundle(path, ag, FIELDS)  # replace, now without critic
    assert not (path / CRITIC_FILE).exists()
    load_bundle(path)
    other = tmp_path / "not-a-bundle"
    other.mkdir()
    (other / "data.csv").write_text("x")
    with pytest.raises(UserError, match="not an agent bundle"):
        save_bundle(other, ag, FIELDS)
    with pytest.raises(UserError, match="unknown manifest field"):
        save_bundle(tmp_path / "b", ag, {"lambda_": 3})


@pytest.mark.parametrize("obs_dim, act_dim, hidden", [(36, 3, (256, 256)), (5, 2, (7,)), (9, 4, (16, 8, 4))])
def test_the_format_expects_the_tensors_td3bc_writes(obs_dim, act_dim, hidden):
    """The bundle format declares the layout itself (no torch there); it must be the one TD3BC writes."""
    cfg = TD3BCConfig(obs_dim=obs_dim, act_dim=act_dim, hidden_sizes=hidden)
    net = NetworkShape(obs_dim=obs_dim, act_dim=act_dim, hidden_sizes=hidden)
    norm = {"norm.obs_mean": (obs_dim,), "norm.obs_std": (obs_dim,),
            "norm.act_low": (act_dim,), "norm.act_high": (act_dim,)}
    assert actor_tensor_shapes(net) == dict(actor_param_shapes(cfg)) | norm
    assert critic_tensor_shapes(net) == dict(critic_param_shapes(cfg))
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((64, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (64, act_dim)).astype(np.float32)
    ag = TD3BC.from_dataset(cfg, obs, act, seed=0)
    assert {k: tuple(v.shape) for k, v in ag.actor_tensors().items()} == actor_tensor_shapes(net)
    assert {k: tuple(v.shape) for k, v in ag.critic_tensors().items()} == critic_tensor_shapes(net)


def test_single_observation_path_agrees_with_the_batch_path(saved):
    """One observation runs on preallocated buffers (the CAV's 10 Hz path), a batch on fresh arrays:
    both give the same actions, and a result is not overwritten by the next call. (Its latency is a
    host figure, measured by ``ldt agents bench`` (``driver.measure_inference``) into docs/agents.md,
    not asserted here.)"""
    _, obs, path = saved
    loaded = load_bundle(path)
    batch = loaded.act(obs[:50])
    first = loaded.act(obs[0])
    kept = first.copy()
    singles = np.stack([loaded.act(o) for o in obs[:50]])
    np.testing.assert_array_equal(first, kept)
    # float32 products summed in another order (vector vs matrix kernels): a few ulp of ~10
    np.testing.assert_allclose(singles, batch, rtol=1e-5, atol=1e-5)


def test_a_bundle_with_critics_narrower_than_its_actor_loads_them(tmp_path):
    """The manifest states the critics' own widths: without them a bundle carrying narrow critics was
    refused on load_critic (its tensors checked against critics as wide as the actor)."""
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((200, 36)).astype(np.float32)
    act = rng.uniform(-1, 1, (200, 3)).astype(np.float32)
    cfg = TD3BCConfig(hidden_sizes=(64, 64), critic_hidden_sizes=(16, 16))
    ag = TD3BC.from_dataset(cfg, obs, act, seed=0)
    path = save_bundle(tmp_path / "agents" / "narrow", ag, FIELDS, include_critic=True)
    manifest = json.loads((path / MANIFEST).read_text())
    assert manifest["network"]["critic"]["hidden_sizes"] == [16, 16]
    loaded = load_bundle(path, load_critic=True)
    assert loaded.act(obs[:4]).shape == (4, 3)
