"""Twin benchmarks: recording speed against real time and its growth, plus hot-path timings.

Not in the default run:  python3 -m pytest -m bench tests/bench/test_twin_bench.py
"""

from __future__ import annotations

import numpy as np
import pytest

from testbed.twin import bench

pytestmark = pytest.mark.bench


def test_recording_is_200x_real_time_and_linear():
    report = bench.run_bench(1, quick=False, progress=False)
    assert report["fit"]["r2"] >= 0.99, report["fit"]
    assert report["passed"], {k: report[k] for k in ("realtime_longest", "hour_wall_s", "marginal_realtime")}


def test_perceive_cost(benchmark):
    from testbed.twin.perception import RsuPerception
    from testbed.twin.world import SumoWorld

    with SumoWorld(1, "high", seed=1) as world:
        frames = [world.step() for _ in range(600)]
        spec = world.profile.perception
    perception = RsuPerception(spec, "rsu-1", np.random.default_rng(1))
    it = iter(frames * 1000)
    benchmark(lambda: perception.perceive(next(it)))


def test_world_step_cost(benchmark):
    from testbed.twin.world import SumoWorld

    with SumoWorld(1, "mixed", seed=1) as world:
        benchmark(world.step)
