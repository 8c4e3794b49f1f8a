"""The local agent on the CAV: observation encoder + policy + kinematic decoder, and its timing.

This is what a CAV runs every 100 ms inside the local driving range (the
paper's Section III-C): its own state (localisation) and the objects it knows
of (onboard perception fused with the RSU's CP) become the observation the
agent was trained on, the policy gives ``[v_x, v_y, yaw_rate]`` in the RSU
frame, and the decoder turns that into the rear-axle speed and steering angle
of the vehicle's own bicycle model. The encoder's range comes from the
bundle's manifest, so the CAV encodes exactly as the training data was encoded.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from testbed.rl.bundle import LoadedAgent
from testbed.rl.decoder import action_to_control
from testbed.rl.kinematics import L_BASE_M, MAX_STEER_RAD
from testbed.rl.observation import DEFAULT_MAX_RANGE_M, STATE_DIM, encode_observation


@dataclass
class LocalAgentDriver:
    """``control(ego, objects) -> (v_r, delta)`` with a verified bundle; one per CAV."""

    agent: LoadedAgent
    l_base_m: float = L_BASE_M
    max_steer_rad: float = MAX_STEER_RAD

    @property
    def max_range_m(self) -> float:
        return float(self.agent.manifest.get("observation", {}).get("max_range_m", DEFAULT_MAX_RANGE_M))

    def action(self, ego: np.ndarray, objects: np.ndarray) -> np.ndarray:
        """``[v_x, v_y, yaw_rate]`` (m/s, m/s, rad/s, RSU frame) for the ego's (9,) state among (N, 9) objects."""
        return self.agent.act(encode_observation(ego, objects, self.max_range_m))

    def control(self, ego: np.ndarray, objects: np.ndarray) -> tuple[float, float]:
        """(rear-axle speed m/s, steering angle rad) for this step."""
        v_x, v_y, yaw_rate = (float(v) for v in self.action(ego, objects))
        return action_to_control(v_x, v_y, yaw_rate, float(ego[5]), self.l_base_m, self.max_steer_rad)


class EpisodeProgress:
    """An evaluation environment that reports each finished episode to a progress display.

    ``evaluate_policy(..., env=EpisodeProgress(env, bar))`` drives the episodes through this
    object; ``run_episode`` advances ``bar`` (a ``testbed.progress.JobProgress`` counting episodes)
    and names the next one, everything else is the wrapped environment's. Episodes end when the
    ego leaves the range or times out, so their lengths differ (49-600 steps at intersection 1):
    the count is what a reader can check, and the display's timer lines show the wait within one.
    """

    def __init__(self, env: Any, bar: Any) -> None:
        self._env = env
        self._bar = bar

    def run_episode(self, policy: Any, episode_seed: int = 0) -> Any:
        result = self._env.run_episode(policy, episode_seed)
        self._bar.advance(1, step=f"episode {episode_seed + 2}" if self._bar.done + 1 < self._bar.total else "")
        return result

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


def measure_inference(driver: LocalAgentDriver, calls: int = 5000, objects: int = 20, seed: int = 0) -> dict[str, Any]:
    """Wall time of one ``control`` call (encode + policy + decode) over ``calls`` calls on random
    scenes of ``objects`` objects around the ego: p50, p99, max in ms. Run with one thread
    (``torch.set_num_threads(1)``; the policy is numpy) to measure what one core gives."""
    rng = np.random.default_rng(seed)
    scenes = []
    for _ in range(64):
        ego = np.array([0, 4.5, 1.8, rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-np.pi, np.pi),
                        5.0, 5.0, 0.0])
        obj = np.zeros((objects, STATE_DIM))
        obj[:, 0] = rng.integers(0, 6, objects)
        obj[:, 1] = rng.uniform(0.5, 5, objects)
        obj[:, 2] = rng.uniform(0.5, 2, objects)
        obj[:, 3:5] = rng.uniform(-40, 40, (objects, 2))
        obj[:, 5] = rng.uniform(-np.pi, np.pi, objects)
        obj[:, 6] = rng.uniform(0, 10, objects)
        obj[:, 7] = obj[:, 6]
        scenes.append((ego, obj))
    for ego, obj in scenes[:16]:  # warm caches and BLAS
        driver.control(ego, obj)
    times = np.empty(calls)
    for i in range(calls):
        ego, obj = scenes[i % len(scenes)]
        t0 = time.perf_counter_ns()
        driver.control(ego, obj)
        times[i] = (time.perf_counter_ns() - t0) / 1e6
    return {"calls": calls, "objects": objects, "p50_ms": float(np.percentile(times, 50)),
            "p99_ms": float(np.percentile(times, 99)), "max_ms": float(times.max()),
            "mean_ms": float(times.mean())}
