"""The CAV's local-agent step: encode + policy + decode, as the training data was encoded."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.rl.bundle import load_bundle, save_bundle
from testbed.rl.decoder import action_to_control
from testbed.rl.driver import LocalAgentDriver, measure_inference
from testbed.rl.observation import encode_observation
from testbed.rl.td3bc import TD3BC, TD3BCConfig


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(500, 36)).astype(np.float32)
    act = rng.normal(size=(500, 3)).astype(np.float32)
    path = tmp_path_factory.mktemp("drv") / "agent"
    save_bundle(path, TD3BC.from_dataset(TD3BCConfig(), obs, act, 0),
                {"name": "t", "observation": {"max_range_m": 12.0}})
    return load_bundle(path)


def test_control_is_encoder_policy_decoder(agent):
    driver = LocalAgentDriver(agent)
    assert driver.max_range_m == 12.0  # from the manifest, not the default
    ego = np.array([0, 4.5, 1.8, 2.0, -3.0, 0.7, 4.0, 4.0, 0.0])
    objects = np.array([[0, 4.5, 1.8, 8.0, 2.0, 0.0, 3.0, 3.0, 0.0],
                        [5, 0.5, 0.5, 20.0, 20.0, 0.0, 1.0, 1.0, 0.0]])  # the second is beyond 12 m
    a = agent.act(encode_observation(ego, objects, 12.0))
    assert driver.action(ego, objects) == pytest.approx(a)
    assert driver.control(ego, objects) == pytest.approx(action_to_control(*map(float, a), 0.7, 2.7))


def test_measure_inference_reports_percentiles(agent):
    res = measure_inference(LocalAgentDriver(agent), calls=200, objects=10)
    assert res["calls"] == 200 and res["objects"] == 10
    assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
