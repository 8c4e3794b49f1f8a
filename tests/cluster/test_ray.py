"""The experiment matrix on Ray (issue 21): one local Ray instance of 2 CPUs for the module, started here.

Ray starts in seconds, not milliseconds, so every test of this module shares one instance (its
session folder under this run's basetemp, its workers' temporary folder too); the module's end
shuts it down and checks that none of its processes and no port of it is left.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import threading
from pathlib import Path

import pandas as pd
import pytest

from testbed.drive.experiment import MatrixSpec, run_matrix
from testbed.runs.tables import read_table
from tests.waiting import wait_until

ray = pytest.importorskip("ray", reason="the cluster extra (ray) is not installed")

ROOT = Path(__file__).resolve().parents[2]
TIMING = ("wall_s", "inference_ms_mean", "inference_ms_max")


def _ray_pids(temp_dir: Path) -> list[str]:
    """Processes whose command line names this module's Ray session folder (raylet, gcs_server, workers...)."""
    out = subprocess.run(["pgrep", "-f", str(temp_dir)], capture_output=True, text=True)
    return [p for p in out.stdout.split() if p and int(p) != os.getpid()]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A local Ray instance of 2 CPUs: (its workers' TMPDIR, where their scratch folders go)."""
    base = tmp_path_factory.mktemp("ray")
    temp_dir, scratch = base / "r", base / "scratch"
    scratch.mkdir()
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
             _temp_dir=str(temp_dir), runtime_env={"env_vars": {"TMPDIR": str(scratch), "PYTHONPATH": str(ROOT)}})
    host, port = ray.get_runtime_context().gcs_address.rsplit(":", 1)
    try:
        yield scratch
    finally:
        ray.shutdown()
    # nothing of it is left: no raylet, gcs_server or worker, and its GCS port closed
    wait_until(lambda: not _ray_pids(temp_dir), 30.0, "every Ray process of the module to end",
               poll_s=0.2, detail=lambda: _ray_pids(temp_dir))
    with socket.socket() as s:
        s.settimeout(1.0)
        assert s.connect_ex((host, int(port))) != 0, f"Ray's GCS port {port} is still open"


def _cell_keys(out: Path) -> list[tuple]:
    keys = []
    for p in sorted((out / "cells").glob("*.jsonl")):
        if not p.name.endswith(".failed.jsonl"):
            for line in p.read_text().splitlines():
                r = json.loads(line)
                keys.append((p.stem, r["agent"], r["train_seed"], r["run"]))
    return keys


def test_a_local_matrix_finished_on_ray_with_a_task_killed_gives_the_local_kpis(cluster, tmp_path):
    """A fast matrix of two cells: run here, then the same matrix started here (one row of a cell lost,
    as an interrupt leaves it) is finished on Ray, whose first task's worker is killed (SIGKILL) while
    it runs. Ray runs that task again; every test is in the cell files once; the KPIs are the local
    executor's (the fast mode is deterministic)."""
    spec = MatrixSpec(routes=(1,), densities=("low", "middle"), agents=("conventional",), runs=2, mode="fast")
    local = run_matrix(spec, tmp_path / "local", workers=2, progress=False)
    out = tmp_path / "ray"
    shutil.copytree(tmp_path / "local", out)  # the matrix as the local executor left it...
    cell = out / "cells" / "route-1-low.jsonl"
    cell.write_text(cell.read_text().splitlines()[0] + "\n")  # ...less route-1-low's run 1 (an interrupt)
    (out / "cells" / "route-1-middle.jsonl").unlink()  # and the whole other cell

    killed: list[int] = []

    def kill_first_task() -> None:
        """SIGKILL the worker of the first task that starts (its scratch folder names its process id)."""
        def started():
            return next(iter(sorted(cluster.glob("ldt-task-*"))), None)
        try:
            first = wait_until(started, 120.0, "a Ray task's scratch folder", poll_s=0.02)
        except AssertionError:
            return
        pid = int(first.name.split("-")[2])
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    killer = threading.Thread(target=kill_first_task, daemon=True)
    killer.start()
    df = run_matrix(spec, out, progress=False, executor="ray")
    killer.join(timeout=5)
    assert killed, "no task was killed"
    # killed within 20 ms of its start, long before its SUMO world was up: its rows are a retry's
    pids = {int(p.name.split("-")[2]) for p in cluster.glob("ldt-task-*")}
    assert pids == set(killed)  # only the killed one's folder is left (SIGKILL skips its clean-up)
    keys = _cell_keys(out)
    assert len(keys) == len(set(keys)) == 4  # nothing counted twice, nothing missing
    pd.testing.assert_frame_equal(df.drop(columns=list(TIMING)), local.drop(columns=list(TIMING)))
    meta = json.loads((out / "matrix.json").read_text())
    assert meta["executor"]["kind"] == "ray"
    for p in cluster.glob("ldt-task-*"):  # the killed worker's scratch folder: this test's to remove
        shutil.rmtree(p)


def test_a_networked_test_on_a_ray_worker_completes_and_its_run_folder_arrives(cluster, tmp_path):
    """One real-time test (route #1, low density, the planner, a pass capped at 4 s) as a Ray task: its run
    folder comes back into OUT/runs, its row names it, and the tables the summary reads are there."""
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=1, max_pass_s=4.0)
    df = run_matrix(spec, tmp_path, progress=False, executor="ray")
    (row,) = df.to_dict(orient="records")
    run_dir = tmp_path / "runs" / "route-1-low-conventional-0"
    assert row["run_status"] == "completed" and row["run_dir"] == str(run_dir)
    assert json.loads((run_dir / "run.json").read_text())["status"] == "completed"
    (p,) = read_table(run_dir, "passes").to_dict(orient="records")
    assert p["start_objects_in_area"] == row["start_objects"] and row["cp_sent"] > 0
    assert (tmp_path / "summary.csv").is_file() and (tmp_path / "fig-route-1.png").is_file()
    assert not list(cluster.glob("ldt-task-*"))  # the worker's scratch folder is gone
    again = run_matrix(spec, tmp_path, progress=False, executor="ray")  # resumed: nothing runs again
    assert len(again) == 1 and sorted(p.name for p in (tmp_path / "runs").iterdir()) == [run_dir.name]


def test_a_task_larger_than_any_node_is_refused_and_a_tasks_error_is_its_own(cluster):
    """A task no node can hold is refused at once (Ray would queue it for ever); an error a task raised
    reaches ``on_error`` as itself (a UserError stays one line), not wrapped in Ray's traceback."""
    from testbed.errors import UserError
    from testbed.executors import RayExecutor, Task

    with RayExecutor() as ex:
        with pytest.raises(UserError, match="task big needs 7 CPUs; the largest node of the Ray cluster has 2"):
            ex.run([Task("big", int, ("1",), num_cpus=7)], lambda t, v: None)
        got, errors = {}, {}
        ex.run([Task("ok", int, ("41",)), Task("bad", MatrixSpec, ((9,),))], lambda t, v: got.update({t.key: v}),
               on_error=lambda t, e: errors.update({t.key: e}))
    assert got == {"ok": 41} and type(errors["bad"]) is UserError and str(errors["bad"]).startswith("--routes [9]")
    assert ray.is_initialized()  # the module's instance: used, not shut down
