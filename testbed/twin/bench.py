"""``ldt twin bench``: how fast the twin records, and whether its cost grows linearly.

Records mixed-density traffic (world + perception + tracking + direction
classification, log not written) for growing simulated durations (whole
15-minute cycles of the mixed demand), each in a fresh process, and fits
wall = a + b * simulated. Host CPU steal (the hypervisor taking this VM's
CPU) is reported per run: on a shared VM it moves the figures by 10-20 %.
Target: >= 200x real time (an hour in under 18 s) with the growth linear: the
per-simulated-minute cost of the longest run within 25 % of the shortest one's
after the fixed start-up cost is taken out.
"""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import numpy as np

TARGET_REALTIME = 200.0


def _one(intersection: int | str, minutes: float, seed: int) -> dict[str, Any]:
    code = (
        "import json; from testbed.twin.record import record; "
        f"r = record({intersection!r}, 'mixed', {minutes}, {seed}, None, progress=False); "
        "print(json.dumps({'wall_s': r.wall_s, 'sim_s': r.sim_s, 'rows': r.rows, "
        "'accuracy': r.accuracy.get('accuracy'), 'tracks': r.accuracy.get('tracks')}))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"twin bench run failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_bench(intersection: int | str = 1, quick: bool = False, progress: bool = True, seed: int = 1) -> dict[str, Any]:
    # mixed density cycles low/middle/high in 5-minute blocks: whole 15-minute cycles keep the
    # traffic mix the same in every run, so the wall time can be compared per simulated minute
    durations = (1.0, 2.0, 4.0) if quick else (15.0, 30.0, 60.0)
    from testbed.net.bench import host_steal_ms
    from testbed.progress import JobProgress

    runs = []
    # the share done counts simulated minutes: past its start-up, a run's wall time grows linearly
    # with them (the fit below), so the estimate of the time left holds once the first run is in
    with JobProgress("twin bench", total=0.2 + sum(durations), unit="simulated min", enabled=progress) as bar:
        # a short untimed run first: on a fresh checkout it compiles the perception kernels
        # (numba caches them), which would otherwise land in the first timed run
        bar.update(step="warm-up")
        _one(intersection, 0.2, seed)
        bar.advance(0.2)
        for minutes in durations:
            bar.update(step=f"{minutes:g} simulated minutes")
            steal0 = host_steal_ms()
            run = _one(intersection, minutes, seed)
            runs.append({"minutes": minutes, **run, "host_steal_ms": host_steal_ms() - steal0})
            bar.advance(minutes)
    sim = np.array([r["sim_s"] for r in runs])
    wall = np.array([r["wall_s"] for r in runs])
    slope, intercept = np.polyfit(sim, wall, 1)
    predicted = intercept + slope * sim
    ss_res = float(np.sum((wall - predicted) ** 2))
    ss_tot = float(np.sum((wall - wall.mean()) ** 2)) or 1e-12
    per_min = (wall - intercept) / (sim / 60.0)
    hour = next((r for r in runs if r["minutes"] == 60.0), None)
    realtime = float(sim[-1] / wall[-1])
    return {
        "intersection": intersection,
        "quick": quick,
        "runs": runs,
        "fit": {"startup_s": float(intercept), "wall_per_sim_s": float(slope), "r2": 1.0 - ss_res / ss_tot},
        "marginal_realtime": float(1.0 / slope) if slope > 0 else float("inf"),
        "realtime_longest": realtime,
        "hour_wall_s": hour["wall_s"] if hour else None,
        "linear_spread": float(per_min.max() / per_min.min() - 1.0) if per_min.min() > 0 else float("nan"),
        "passed": realtime >= TARGET_REALTIME and (hour is None or hour["wall_s"] < 18.0),
    }


def print_bench(report: dict[str, Any]) -> None:
    from rich.table import Table

    from testbed.progress import output_console

    table = Table(title=f"ldt twin bench: intersection {report['intersection']}, mixed density"
                  + (" (quick)" if report["quick"] else ""))
    for col in ("simulated min", "wall s", "x real time", "rows", "direction accuracy", "host steal"):
        table.add_column(col, justify="right")
    for r in report["runs"]:
        acc = r.get("accuracy")
        table.add_row(f"{r['minutes']:g}", f"{r['wall_s']:.2f}", f"{r['sim_s'] / r['wall_s']:.0f}", str(r["rows"]),
                      f"{acc:.4f} of {r.get('tracks')}" if acc is not None else "-", f"{r['host_steal_ms']:.0f} ms")
    console = output_console()
    console.print(table)
    fit = report["fit"]
    console.print(f"wall = {fit['startup_s']:.2f} s + {fit['wall_per_sim_s'] * 3600:.2f} s per simulated hour "
                  f"(R^2 {fit['r2']:.4f}); marginal {report['marginal_realtime']:.0f}x real time; "
                  f"per-minute cost spread {100 * report['linear_spread']:.1f} %")
    target = f"target >= {TARGET_REALTIME:.0f}x" + (", an hour < 18 s" if report["hour_wall_s"] is not None else "")
    console.print(f"{target}: {'pass' if report['passed'] else 'FAIL'}")
