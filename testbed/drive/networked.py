"""One networked test of the experiment matrix: a real-time ``ldt run`` of one closed-loop pass.

The test's scenario is the base scenario (``profiles/scenarios/experiment-pass.yaml`` or
``--base``) with the test's route (RSU intersection, CAV direction), density, agent (a bundle
name, or ``none`` for the conventional planner) and run (``cavs[0].episode``: the world starts
the ego by the fast mode's start rule for run *k*, see ``testbed.rl.env.find_start``). The run
folder of every test is kept under ``OUT/runs/<test>``.

The test's row is read back from that folder:

- **driving** from ``tables/passes`` (the world's ground-truth measure of the pass, the fast
  mode's ``PassMeter``): rewards, travel time inside the local range, minimum TTC, collisions,
  near misses, completed / timed out, the steps the local agent drove, the control deadline
  misses inside the pass, and the collisions over the whole drive; of the pass's collisions, the
  passive ones (an object that drove into the ego, ``env.drove_into_ego``), which the summary
  counts apart in replayed traffic as in the fast mode;
- **download** from ``tables/downloads``: the agent, whether it was verified and loaded before
  the ego entered the local range (``download_before_range``), latency to the last byte;
- **CP during the pass** from ``tables/cp_tx`` / ``cp_rx``: what the CAV's RSU sent between the
  ego's entry into and exit from the local range and what of it the CAV got, latency p50 / p99,
  data rate;
- **timing** from ``tables/cav_state`` (the controller's time per step inside the pass: the
  agent's inference, or the planner's) and ``tables/world_ticks`` (world deadline misses).

Every number is computed by ``testbed.runs.measure`` (``RunMeasures.passes``, ``world``);
``pass_row`` only names them as the matrix's columns.
"""

from __future__ import annotations

import copy
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from testbed.config import read_yaml, resolve_profile
from testbed.drive.protocol import AGENTS, ROUTES
from testbed.errors import UserError
from testbed.interrupts import PARENT_PID_ENV, StopSignals
from testbed.runs import schema as S
from testbed.runs.measure import measure
from testbed.runs.reader import open_run
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table

__all__ = ["BASE_SCENARIO", "load_base", "pass_row", "pass_scenario", "run_test"]

BASE_SCENARIO = "experiment-pass"


def load_base(name_or_path: str | None = None) -> tuple[dict, str]:
    """The base scenario's YAML data (validated as a scenario) and its path."""
    path = resolve_profile(name_or_path or BASE_SCENARIO, "scenarios", "scenario")
    data = read_yaml(path)
    scn = parse_scenario(data, source=str(path))
    if len(scn.rsus) != 1 or len(scn.cavs) != 1:
        raise UserError(f"{path}: an experiment base scenario has one RSU and one CAV "
                        f"(it has {len(scn.rsus)} and {len(scn.cavs)})")
    if scn.cavs[0].drive != "closed":
        raise UserError(f"{path}: cavs[0].drive must be closed (the experiment drives the ego)")
    return data, str(path)


def pass_scenario(base: dict, route: int, density: str, agent: str, run: int, seed: int,
                  max_pass_s: float | None = None, traffic: str = "reactive", route_key: str | None = None,
                  range_reference: str = "centre") -> dict:
    """The scenario data of one test (validated by ``parse_scenario`` when it runs); ``traffic`` "replay":
    the RSU's world replays the cached recorded log of world seed ``seed`` around the ego; ``route_key``
    (``W2C-left``): the ego's approach and movement instead of the route's default; ``range_reference``:
    the local range's centre (``drive.range_reference``: the world's pass and the CAV's mode switch)."""
    intersection, direction = ROUTES[route]
    data = copy.deepcopy(base)
    data["name"] = f"route-{route}-{density}-{agent}-{run}"
    data["seed"] = int(seed)
    data["rsus"][0] |= {"intersection": intersection, "density": density, "world_seed": int(seed)}
    if traffic != "reactive":
        data["rsus"][0]["traffic"] = traffic
    bundle = AGENTS[agent]
    data["cavs"][0] |= {"direction": direction, "drive": "closed", "episode": int(run),
                        "agent": Path(bundle).name if bundle else "none"}
    data["cavs"][0].pop("approach", None)
    if route_key is not None:
        approach, _, movement = route_key.rpartition("-")
        data["cavs"][0] |= {"direction": movement, "approach": approach}
    drive = dict(data.get("drive") or {})
    drive.setdefault("end_after_pass_s", 1.0)
    if max_pass_s is not None:
        drive["max_pass_s"] = float(max_pass_s)
    drive["range_reference"] = str(range_reference)
    data["drive"] = drive
    return data


def _pct(values, q: float) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if len(v) else math.nan


def passive_collisions(run_dir: str | Path) -> int | None:
    """The first pass's passive collisions, read from a test's run folder (None: no such folder or pass).
    Rows of matrices made before 2026-12-22 lack the column (``pass_row`` dropped it): their folders hold it."""
    try:
        t = read_table(Path(run_dir), S.PASSES)
    except (OSError, UserError, ValueError):
        return None
    if not len(t) or S.PASSIVE_COLLISIONS not in t:
        return None
    v = t.iloc[0][S.PASSIVE_COLLISIONS]
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else int(v)


def pass_row(run_dir: str | Path) -> dict[str, Any]:
    """The KPIs of one finished test, read from its run folder (see the module docstring): the numbers are
    ``testbed.runs.measure``'s (the first pass's ``PassMeasure``); this only names them as the matrix does."""
    run = open_run(run_dir)
    m = measure(run)
    if not m.passes:
        raise UserError(f"{run.path}: no pass was recorded (tables/passes is empty; run status {run.status})")
    pm = m.passes[0]
    p = pm.row
    row: dict[str, Any] = {
        "run_status": run.status, "run_dir": str(run_dir), "ended_by": p[S.ENDED_BY],
        "pass_started": bool(p[S.STARTED]),
    }
    for col in (S.NORMALIZED_REWARD, S.MEAN_SAFETY, S.MEAN_EFFI, S.MEAN_DEV, S.TRAVEL_TIME_S, S.MIN_TTC_S,
                S.COLLISIONS, S.PASSIVE_COLLISIONS, S.NEAR_MISSES, S.COMPLETED, S.TIMED_OUT, S.STEPS, S.LOCAL_STEPS,
                S.CONTROL_MISSES, S.DRIVE_COLLISIONS):
        v = p.get(col)
        row[col] = None if v is None or (isinstance(v, float) and not math.isfinite(v) and col != S.MIN_TTC_S) else v
    row["completed"] = bool(row["completed"]) if row["completed"] is not None else False
    row["timed_out"] = bool(row["timed_out"]) if row["timed_out"] is not None else False
    row["collided_with"] = p.get(S.COLLIDED_WITH) or ""
    row["drive_collided_with"] = p.get(S.DRIVE_COLLIDED_WITH) or ""
    row["start_density_class"] = p.get(S.START_DENSITY_CLASS)
    row["start_objects"] = p.get(S.START_OBJECTS_IN_AREA)
    row["start_matched"] = p.get(S.START_MATCHED)

    # the controller's time per step inside the pass (the agent's inference, or the planner's)
    times = pm.controller_ms
    row |= {"inference_ms_p50": _pct(times, 50), "inference_ms_p99": _pct(times, 99),
            "inference_ms_mean": float(times.mean()) if len(times) else math.nan,
            "inference_ms_max": float(times.max()) if len(times) else math.nan}

    # the download
    d = pm.download
    row |= {"agent_bundle": d.get(S.NAME) or "", "download_ok": bool(d.get(S.OK, False)) if d else None,
            "download_latency_ms": d.get(S.LATENCY_TO_LAST_BYTE_MS), "download_before_range": pm.download_before_range}

    # CP during the pass
    row |= {"cp_sent": pm.cp_sent, "cp_received": pm.cp_received, "cp_pdr": pm.cp_pdr,
            "cp_latency_ms_p50": _pct(pm.cp_latency_ms, 50), "cp_latency_ms_p99": _pct(pm.cp_latency_ms, 99),
            "cp_rate_mbps": pm.cp_rate_mbps}
    w = m.world or {}
    row |= {"world_deadline_misses": w.get("deadline_misses"),
            "control_deadline_misses": w.get("control_deadline_misses")}
    return row


def run_test(data: dict, run_dir: Path, cancel: threading.Event | None = None) -> dict[str, Any]:
    """Run one test's scenario in real time as its own ``ldt run`` process and read its row from the run folder.

    The experiment runs a test the way a user does, ``ldt run SCENARIO --out RUN`` (no progress
    display); the run folder is the interface, nothing of the run's nodes is imported here. The
    process has a session of its own, so a Ctrl-C at the terminal reaches this process only,
    which passes one SIGTERM on (SIGINT may be ignored in a script's background job, and a child
    inherits that): the run stops once, as ``interrupted``. ``cancel`` (a
    ``threading.Event``) set, or Ctrl-C / SIGTERM here, interrupts the run, and KeyboardInterrupt
    is raised here once it has stopped. A run that did not complete is a UserError naming the
    test, the run's status and its error."""
    run_dir = Path(run_dir)
    name = data["name"]
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ldt-test-") as tmp:
        scenario = Path(tmp) / f"{name}.yaml"
        scenario.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
        proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "run", str(scenario), "--out", str(run_dir),
                                 "--no-progress", "--json"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, start_new_session=True,
                                env=dict(os.environ, **{PARENT_PID_ENV: str(os.getpid())}))
        interrupted, err = _wait(proc, cancel)
    meta = _meta(run_dir)
    if meta is None:  # ldt run refused the scenario (or could not write the folder): its one-line error
        if interrupted or proc.returncode == 130:
            raise KeyboardInterrupt
        lines = [ln for ln in err.splitlines() if ln.strip()]
        why = next((ln for ln in lines if ln.startswith("ldt: error:")), lines[-1] if lines else "no output")
        raise UserError(f"test {name}: ldt run exited {proc.returncode}: {why.removeprefix('ldt: error: ')}")
    status = meta.get("status")
    if status == "interrupted" or (interrupted and status != "completed"):  # a run that completed is kept
        raise KeyboardInterrupt
    if status != "completed":
        raise UserError(f"test {name}: the run {status}: {meta.get('error') or 'no error recorded'} "
                        f"(run folder {run_dir})")
    return pass_row(run_dir)


#: how long a run asked to stop may take before it is terminated (its orchestrator stops its nodes first)
STOP_WAIT_S = 60.0


def _wait(proc: subprocess.Popen, cancel: threading.Event | None) -> tuple[bool, str]:
    """Wait for ``proc``, passing one SIGTERM on when ``cancel`` is set or a stop request reaches this process;
    (whether it was asked to stop, its stderr)."""
    stops = StopSignals(signal.SIGINT, signal.SIGTERM, once=True).install()  # off the main thread: cancel does
    asked_at: float | None = None
    err = ""
    try:
        while True:
            try:
                _, err = proc.communicate(timeout=0.2)
                break
            except subprocess.TimeoutExpired:
                pass
            except KeyboardInterrupt:
                stops.defer()  # the stop runs to its end; later requests change nothing
                if asked_at is None:
                    asked_at = time.monotonic()
                    proc.send_signal(signal.SIGTERM)
                continue
            if asked_at is None and cancel is not None and cancel.is_set():
                asked_at = time.monotonic()
                proc.send_signal(signal.SIGTERM)
            if asked_at is not None and time.monotonic() - asked_at > STOP_WAIT_S:
                os.killpg(proc.pid, signal.SIGKILL)  # the run's own session: its nodes too
    finally:
        stops.restore()
    return asked_at is not None, err or ""


def _meta(run_dir: Path) -> dict | None:
    if not (run_dir / "plan.json").is_file():
        return None
    return open_run(run_dir).meta or {"status": None, "error": "no run.json"}
