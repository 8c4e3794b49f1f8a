"""Does an intersection's traffic flow? Density shares, throughput and waits of a twin run.

``python3 -m testbed.twin.flow --intersection 2 --density high --minutes 30 --seed 1`` runs
the twin's SUMO world (ground truth, no perception) and reports, over the frames after
the warm-up:

- ``shares``: the share of frames in each of the paper's density classes (objects in the
  intersection area: low < 3, middle 3-6, high > 6), the figures docs/twin.md's
  calibration table gives;
- ``demand_per_h`` and ``throughput_per_h``: road users (vehicles and cyclists) that
  entered, and that left the network, per hour; ``throughput_per_h_by_third``: the
  throughput over each third of the run (a gridlock shows as a falling last third);
- ``in_network_end`` beside ``in_network_mean``: road users in the network at the end and
  on average (a queue that keeps growing shows as an end far above the mean);
- ``max_stop_s`` and ``p99_stop_s``: the longest continuous standstill (speed < 0.1 m/s)
  of any road user, and the 99th percentile over road users of their longest one;
  the parked car's stops are not counted (it stands by design);
- ``teleports``: vehicles SUMO removed because they were stuck for its time-to-teleport
  (a gridlock breaker; 0 means no stuck vehicle was hidden from the figures);
- ``backlog_end``: road users due to depart that SUMO could not insert yet at the end
  (a queue reaching back to the edge's start; they are not in ``demand_per_h``).

It is how the density classes and the unsignalised intersection #2 were calibrated
(docs/twin.md, "Densities" and "Junction control").
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from testbed.twin.folder import add_twin_option, args_twin
from testbed.twin.world import SumoWorld, density_class

STOP_SPEED_MPS = 0.1
ROAD_USER_PREFIXES = ("veh.", "bike.")
#: frames between two reports to ``advance`` (one simulated second)
ADVANCE_EVERY = 10


def measure_flow(intersection: int | str, density: str, seed: int, minutes: float,
                 advance: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The flow figures of one run (see the module docstring); deterministic in ``seed``.
    ``advance(minutes)``: the simulated minutes done since the last call, every ``ADVANCE_EVERY``
    frames and at the end, ``minutes`` in all (a progress display's units)."""
    steps = int(round(minutes * 600))
    classes = {"low": 0, "middle": 0, "high": 0}
    stopped_since: dict[str, float] = {}
    longest: dict[str, float] = {}
    seen: set[str] = set()
    gone_at: list[float] = []
    entered_at: dict[str, float] = {}
    in_network: list[int] = []
    previous: set[str] = set()
    teleports = 0
    with SumoWorld(intersection, density, seed=seed, end_s=minutes * 60 + 1) as world:
        api = world.sumo  # the teleports and the insertion backlog are not in the frames
        for n in range(steps):
            if advance is not None and n and n % ADVANCE_EVERY == 0:
                advance(ADVANCE_EVERY / 600)
            frame = world.step()
            teleports += int(api.simulation.getStartingTeleportNumber())  # this step's
            classes[density_class(world.objects_in_area(frame))] += 1
            t = frame.t
            users = {sid: i for i, sid in enumerate(frame.sumo_id) if sid.startswith(ROAD_USER_PREFIXES)}
            now = set(users)
            for sid in now - previous:
                entered_at.setdefault(sid, t)
            for sid in previous - now:
                gone_at.append(t)
                if sid in stopped_since:
                    longest[sid] = max(longest.get(sid, 0.0), t - stopped_since.pop(sid))
            for sid, i in users.items():
                if frame.v[i] < STOP_SPEED_MPS:
                    stopped_since.setdefault(sid, t)
                elif sid in stopped_since:
                    longest[sid] = max(longest.get(sid, 0.0), t - stopped_since.pop(sid))
            seen |= now
            in_network.append(len(now))
            previous = now
        if advance is not None and steps:
            advance((steps - ADVANCE_EVERY * ((steps - 1) // ADVANCE_EVERY)) / 600)
        t_end = steps * world.step_s
        for sid, t0 in stopped_since.items():
            longest[sid] = max(longest.get(sid, 0.0), t_end - t0)
        backlog = sum(1 for vid in api.simulation.getPendingVehicles() if vid.startswith(ROAD_USER_PREFIXES))
    hours = steps * 0.1 / 3600.0
    gone = np.asarray(gone_at)
    thirds = [int(np.count_nonzero((gone >= k * t_end / 3) & (gone < (k + 1) * t_end / 3))) / (hours / 3)
              for k in range(3)]
    waits = np.asarray(sorted(longest.values())) if longest else np.zeros(1)
    total = sum(classes.values())
    return {
        "intersection": str(intersection), "density": density, "seed": seed, "minutes": minutes,
        "shares": {k: round(v / total, 3) for k, v in classes.items()},
        "demand_per_h": round(len(entered_at) / hours, 1),
        "throughput_per_h": round(len(gone_at) / hours, 1),
        "throughput_per_h_by_third": [round(v, 1) for v in thirds],
        "in_network_mean": round(float(np.mean(in_network)), 1),
        "in_network_end": int(in_network[-1]) if in_network else 0,
        "max_stop_s": round(float(waits.max()), 1),
        "p99_stop_s": round(float(np.quantile(waits, 0.99)), 1),
        "teleports": teleports,
        "backlog_end": backlog,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python3 -m testbed.twin.flow", description=__doc__.splitlines()[0])
    parser.add_argument("--intersection", help="1, 2 or a twin profile name")
    add_twin_option(parser)
    parser.add_argument("--density", nargs="+", default=["low", "middle", "high"],
                        choices=("low", "middle", "high", "mixed"))
    parser.add_argument("--seed", type=int, nargs="+", default=[1])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    twin = args_twin(args)
    from testbed.progress import JobProgress

    runs = [(d, s) for d in args.density for s in args.seed]
    with JobProgress("twin flow", total=len(runs) * args.minutes, unit="simulated min",
                     enabled=not args.no_progress, step=f"{runs[0][0]} density, seed {runs[0][1]}") as bar:
        for density, seed in runs:
            bar.update(step=f"{density} density, seed {seed}")
            print(json.dumps(measure_flow(twin, density, seed, args.minutes, bar.advance)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
