"""The conventional planner completes its passes in the standard cells (fast mode, closed loop in SUMO).

Both routes (#1: intersection 1's right turn past the parked car, #2: intersection 2's), at low,
middle and high density, two passes each on HiL world seeds (>= 1000), with the twin profiles as
shipped: the planner must complete at least 10 of the 12, time out on the others (waiting: it
never leaves the route) and hit nothing. The starts are searched from early frame times
(``start_times_s``) so that the fast-forward to them stays short; the traffic, the network, the
junction-centred local range and the 60 s pass cap are the matrix's.

Re-measured for the junction-centred range (issue 18, 2026-12-21): the pass now begins before the
stop line at both routes, so the planner's wait for a gap there is inside the pass (#1 middle and
high: 41-60 s) and two of the 12 reach the 60 s cap (#1 middle, #2 high); with the RSU-centred
range the wait was part of the approach and 11 of 12 completed.
"""

from __future__ import annotations

from testbed.rl.baseline import ConventionalPlanner
from testbed.rl.env import EnvConfig, LocalDrivingEnv

PASSES = 2
SEED = 1000
MIN_COMPLETED = 10  # of 12


def _passes(route: int, density: str) -> list:
    cfg = EnvConfig(start_times_s=(25.0, 120.0))
    with LocalDrivingEnv(route, density=density, seed=SEED, config=cfg) as env:
        planner = ConventionalPlanner(env.route, l_base_m=env.config.l_base_m, ego_length_m=env.config.ego_length_m,
                                      ego_width_m=env.config.ego_width_m)
        assert planner.link is not None  # it knows the junction's right of way
        return [env.run_episode(planner, k) for k in range(PASSES)]


def test_the_planner_completes_its_passes_in_the_standard_cells():
    results = {(route, density): _passes(route, density) for route in (1, 2) for density in ("low", "middle", "high")}
    done = sum(r.completed for rs in results.values() for r in rs)
    detail = {k: [(r.completed, r.travel_time_s, r.collided_with) for r in rs] for k, rs in results.items()}
    assert done >= MIN_COMPLETED, detail
    assert all(r.completed or r.timed_out for rs in results.values() for r in rs), detail
    assert all(r.collisions == 0 for rs in results.values() for r in rs), detail
