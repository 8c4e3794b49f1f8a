"""The cost of the Ray executor against the local one: ``python3 -m testbed.cluster.bench``.

Three measurements, on this machine, each printed as a row:

1. The start-up: ``ray.init`` of a local instance until a first task has returned, and its shutdown;
   a local pool of ``--cpus`` spawned processes until each has done one empty task.
2. The per-task overhead: ``--tasks`` tasks that do nothing, returning a small value or ``--payload-kib``
   of bytes (a run folder coming back), through a local pool of ``--cpus`` spawned processes and through
   Ray with ``--cpus`` CPUs, once their workers are up; the overhead is the wall time over the tasks,
   divided by their number, times the workers (what each task costs a worker).
3. The same small fast matrix (route #1, low and middle density, the conventional planner, ``--runs`` runs
   per cell) through both executors, Ray's start-up included.

From them, the matrix size from which Ray pays off: local, n tests of d seconds on k cores take
n d / k (its pool's start-up is paid by both: a Ray worker imports the same modules); Ray on K cores
takes S + n (d + o) / K (S its start-up and shutdown, o its per-task overhead). With K = k
(this machine alone) Ray never pays off; on K > k cores it does from n > S / (d / k - (d + o) / K).
The figures of a run belong in docs/driving.md with the command that measured them.
"""

from __future__ import annotations

import argparse
import logging
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from testbed.drive.experiment import MatrixSpec, run_matrix
from testbed.executors import LocalExecutor, RayExecutor, Task, require_ray


def payload(kib: int) -> bytes:
    """A task's return value of ``kib`` KiB (a task function: module level, so every worker imports it)."""
    return b"\0" * (kib * 1024)


def _through(ex, tasks: Sequence[Task]) -> float:
    t0 = time.perf_counter()
    ex.run(tasks, lambda t, v: None)
    return time.perf_counter() - t0


def ray_startup(cpus: int, temp_dir: str) -> tuple[float, float, float]:
    """(ray.init until it answers, the first task, the shutdown), seconds."""
    ray = require_ray("the bench")
    t0 = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
             _temp_dir=temp_dir)
    t1 = time.perf_counter()
    ray.get(ray.remote(payload).remote(0))
    t2 = time.perf_counter()
    ray.shutdown()
    return t1 - t0, t2 - t1, time.perf_counter() - t2


def _timeline(ex, warm: Sequence[Task], work: Sequence[Task]) -> tuple[float, float]:
    """(seconds until every warm task has returned, seconds per ``work`` task and worker after that), from one
    ``run`` of both: the warm tasks (one per worker) bring the workers up, the others are measured."""
    stamps: list[float] = []
    t0 = time.perf_counter()
    ex.run([*warm, *work], lambda t, v: stamps.append(time.perf_counter()))
    up = stamps[len(warm) - 1]
    return up - t0, (stamps[-1] - up) * len(warm) / len(work)


def task_overhead(cpus: int, tasks: int, kib: int, temp_dir: str) -> dict[str, float]:
    """Each executor's start-up and its seconds per task and worker for ``tasks`` empty tasks returning
    ``kib`` KiB once its workers are up (local: a pool of spawned processes, as every matrix and sweep
    starts one; Ray: a local instance already started, its workers started by the first tasks)."""
    work = [Task(f"t{i}", payload, (kib,)) for i in range(tasks)]
    warm = [Task(f"w{i}", payload, (0,)) for i in range(cpus)]
    out = {}
    out["local_startup"], out["local"] = _timeline(LocalExecutor(cpus, pool="process", poll_s=0.001), warm, work)
    ray = require_ray("the bench")
    ray.init(num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
             _temp_dir=temp_dir)
    try:
        with RayExecutor(poll_s=0.001) as rex:
            out["ray_workers"], out["ray"] = _timeline(rex, warm, work)
    finally:
        ray.shutdown()
    return out


def matrix_times(cpus: int, runs: int, temp_dir: str) -> dict[str, float]:
    """Wall seconds of one small fast matrix through each executor (Ray's start-up and shutdown included)."""
    spec = MatrixSpec(routes=(1,), densities=("low", "middle"), agents=("conventional",), runs=runs, mode="fast")
    out = {}
    with tempfile.TemporaryDirectory(prefix="ldt-bench-") as tmp:
        t0 = time.perf_counter()
        run_matrix(spec, Path(tmp) / "local", workers=min(cpus, 8), progress=False)
        out["local"] = time.perf_counter() - t0
        ray = require_ray("the bench")
        t0 = time.perf_counter()
        ray.init(num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                 _temp_dir=temp_dir)
        try:
            run_matrix(spec, Path(tmp) / "ray", progress=False, executor="ray")
        finally:
            ray.shutdown()
        out["ray"] = time.perf_counter() - t0
    return out


def break_even(startup_s: float, overhead_s: float, test_s: float, k: int, big_k: int) -> float:
    """Tests from which Ray on ``big_k`` cores beats the local executor on ``k`` (inf: never)."""
    gain = test_s / k - (test_s + overhead_s) / big_k
    return math.inf if gain <= 0 else startup_s / gain


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m testbed.cluster.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--cpus", type=int, default=2, help="local workers and Ray CPUs (default 2)")
    p.add_argument("--tasks", type=int, default=40, help="empty tasks per measurement (default 40)")
    p.add_argument("--payload-kib", type=int, default=1024, help="the large return value (default 1024 KiB)")
    p.add_argument("--runs", type=int, default=2, help="runs per cell of the small matrix (default 2)")
    p.add_argument("--no-matrix", action="store_true", help="skip the matrix (start-up and overhead only)")
    args = p.parse_args(argv)
    temp = tempfile.mkdtemp(prefix="ldt-ray-")
    try:
        init_s, first_s, down_s = ray_startup(args.cpus, temp)
        small = task_overhead(args.cpus, args.tasks, 0, temp)
        big = task_overhead(args.cpus, args.tasks, args.payload_kib, temp)
        rows = [("start-up: pool / ray.init (local instance)", f"{small['local_startup']:.2f} s", f"{init_s:.2f} s"),
                ("start-up: Ray's first task", "", f"{first_s:.2f} s"),
                ("start-up: workers' first tasks", "", f"{small['ray_workers']:.2f} s"),
                ("shutdown", "", f"{down_s:.2f} s"),
                ("per task, empty result", f"{1e3 * small['local']:.1f} ms", f"{1e3 * small['ray']:.1f} ms"),
                (f"per task, {args.payload_kib} KiB result", f"{1e3 * big['local']:.1f} ms",
                 f"{1e3 * big['ray']:.1f} ms")]
        matrix = None if args.no_matrix else matrix_times(args.cpus, args.runs, temp)
        if matrix is not None:
            rows.append((f"fast matrix: 2 cells x {args.runs} runs (wall)", f"{matrix['local']:.1f} s",
                         f"{matrix['ray']:.1f} s"))
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    startup = init_s + first_s + down_s
    print(f"executor cost on this machine ({args.cpus} CPUs; local: spawned processes; ray: local instance)")
    print(f"{'':<44} {'local':>10} {'ray':>10}")
    for name, a, b in rows:
        print(f"{name:<44} {a:>10} {b:>10}")
    o = big["ray"]
    print(f"\nRay pays off (start-up S = {startup:.1f} s, overhead o = {1e3 * o:.0f} ms a task with a "
          f"{args.payload_kib} KiB result), n tests of d s, local on k = {args.cpus} cores, Ray on K cores:")
    print(f"{'test d':>8} {'K = k':>8} {'K = 2k':>8} {'K = 4k':>8}")
    for d in (1.0, 5.0, 30.0, 60.0):
        cells = [break_even(startup, o, d, args.cpus, m * args.cpus) for m in (1, 2, 4)]
        print(f"{d:>7.0f}s " + " ".join(f"{'never' if math.isinf(c) else math.ceil(c):>8}" for c in cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
