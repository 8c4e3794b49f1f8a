"""A short real training run: TD3+BC on recorded human right turns beats the untrained policy in closed loop."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def right_turns(tmp_path_factory):
    from tests.rl.conftest import record_dataset

    return record_dataset(tmp_path_factory.mktemp("learn"), 60.0, 11, "mixed", "right")[1]


def test_training_improves_the_closed_loop_reward(right_turns, tmp_path):
    from testbed.rl.env import EnvConfig, close_cached_envs, evaluate_policy
    from testbed.rl.train import train

    # the range around the RSU, on which the bound below was measured: the junction-centred range (the
    # default since 2026-12-21) begins 7.7 m before #1's stop line, and an untrained actor that stands
    # there scores the waiting ego's safety reward (0.67 at step 0 against 0.59 after 3,000 steps, with 0
    # and 1 of 4 passes completed; docs/driving.md, "Caveat of the paper's safety reward")
    rsu_range = EnvConfig(range_reference="rsu")

    def evaluate(act):
        # reactive traffic, on which the bound below was measured (the default is replay)
        res = evaluate_policy(act, 1, direction="right", episodes=4, seed=0, density="mixed", traffic="reactive",
                              config=rsu_range)
        return {k: res[k] for k in ("normalized_reward", "collisions", "completed_rate")}

    from testbed.rl.td3bc import TD3BCConfig

    try:
        # the fast engine: 3,000 steps; it takes the reference's steps (tests/rl/test_td3bc.py) in fewer seconds.
        # TD3+BC's normalised form, in which the bound below was measured: on one hour of data the raw
        # form's lambda 0.05 pulls the actor off the recorded actions (0.44 -> 0.30, docs/agents.md)
        result = train(right_turns, tmp_path / "run", lambda_=0.05, form="normalized", seed=0, steps=3000,
                       eval_every=3000,
                       evaluate=evaluate, progress=False, config=TD3BCConfig(engine="fast"))
    finally:
        close_cached_envs()
    untrained, trained = result.rows[0], result.rows[-1]
    assert int(untrained["step"]) == 0 and int(trained["step"]) == 3000
    # same four episode starts at both points (saved SUMO states), deterministic policy and training
    # (one torch thread): the difference is the learning, not noise. Measured on one recording of this
    # fixture: 0.21 -> 0.47 after 3,000 steps, 0.21 -> 0.68 after 8,000; one made in another process
    # (a 60-minute recording differs past ~25 min across processes) gave -0.04 -> 0.63 after 8,000.
    # The 5-hour dataset and 10,000 steps reach 0.77-0.80 (docs/agents.md)
    assert float(trained["normalized_reward"]) > float(untrained["normalized_reward"]) + 0.03, result.rows
    assert float(trained["holdout_action_mae"]) < float(untrained["holdout_action_mae"])
