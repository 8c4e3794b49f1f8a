"""One real-time run that five tests read: the default-like run of ``tests/nodes/test_run.py``.

A real run costs 25-60 s of the suite, most of it the nodes' start and stop, so the tests that read
the same kind of run share one (the ``default_like_run`` fixture of ``tests/conftest.py``):

- ``tests/nodes/test_run.py::test_default_like_run_measures_cp_and_downloads_the_agent``: CP, the
  capacity probe and the agent download of a short run whose cloud is gone;
- ``tests/nodes/test_run.py::test_cp_is_fused_where_the_ground_truth_is``: the CAV fuses the RSU's CP
  in its own frame (defect 1);
- ``tests/nodes/test_orchestrator.py::test_a_crashed_cloud_is_counted_and_the_run_goes_on``: the cloud
  crashes (SIGKILL from outside, not a scenario fault) as the drive begins, and the run carries on;
- ``tests/security/test_hostile_run.py::test_a_hostile_process_changes_nothing_in_a_run``: a hostile
  process beside the run (with a CAV's stolen credentials too) changes none of its KPIs.
- ``tests/test_dissector.py::test_tshark_reads_the_cp_of_a_real_run_off_its_wifi_pcap``: the run is
  made with ``pcap=True`` (``ldt run --pcap``), and tools/ldt_cp.lua reads its CP off the wifi pcap.
- ``tests/nodes/test_mcap_run.py::test_the_mcap_of_a_run_opens_and_counts_what_its_tables_count``: the
  run is recorded by the bus tap too (``ldt run --mcap``: ``tap=[("mcap", FILE)]``).

What can only be seen right after the run (node processes, ports, the port registry) is taken here,
at once, and the tests assert on it: a later run of the same pytest session, or another user's, may
hold the same port numbers by the time a test reads this run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from testbed.nodes import bus, pki
from testbed.nodes.orchestrator import RunResult, run_scenario
from testbed.runs.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class DefaultLikeRun:
    """The run and what was seen around it."""

    result: RunResult
    run_dir: Path
    secrets_base: Path
    #: what the credential-less publisher of ``test_run.hostile_publisher`` recorded
    sent: list[str]
    #: the cloud pids this test killed (one, as the drive began)
    cloud_killed: list[int]
    hostile_returncode: int | None
    hostile_output: str
    #: the hostile process's report (``tests/security/test_hostile_run.py``); {} when it wrote none
    hostile_report: dict[str, Any]
    #: ``test_run.assert_nothing_left``'s failure right after the run (None: nothing was left)
    left_behind: str | None
    #: ports of the run's plan still reserved to this pid in the registry right after the run
    ports_still_reserved: set[int] = field(default_factory=set)
    #: the run's MCAP recording (``ldt run --mcap``), beside the run folder
    mcap: Path | None = None


def _crash_the_cloud(out: Path, killed: list[int]) -> None:
    """SIGKILL the cloud's process once the drive has begun (the world's first rows are flushed)."""
    ticks = out / "tables" / "world_ticks" / "world-rsu-1.jsonl"
    end = time.monotonic() + 120
    while time.monotonic() < end and not (ticks.is_file() and ticks.stat().st_size > 0):
        time.sleep(0.1)
    pids = subprocess.run(["pgrep", "-f", f"node cloud --plan {out / 'plan.json'}"], capture_output=True,
                          text=True).stdout.split()
    for pid in pids:
        os.kill(int(pid), signal.SIGKILL)
        killed.append(int(pid))


def default_like_run(base: Path) -> DefaultLikeRun:
    """``test_run.scenario()`` (12 s of drive, 0.5 s capacity probe) with, beside it, the hostile
    process (``--stolen cav-1``), the credential-less CP publisher, and the cloud crashed at the start."""
    from tests.nodes.test_orchestrator import _plan_ports
    from tests.nodes.test_run import assert_nothing_left, hostile_publisher, scenario
    from tests.security.test_hostile_run import CAV, HOSTILE_LIFE_S

    run_dir, report_path, secrets_base = base / "run", base / "hostile.json", base / "secrets"
    sent: list[str] = []
    killed: list[int] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(pki.SECRETS_BASE_ENV, str(secrets_base))
        hostile = subprocess.Popen([sys.executable, "-m", "tests.security.test_hostile_run", str(run_dir),
                                    str(report_path), "--stolen", CAV], cwd=ROOT,
                                   env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
        helpers = [threading.Thread(target=hostile_publisher, args=(run_dir, sent), daemon=True),
                   threading.Thread(target=_crash_the_cloud, args=(run_dir, killed), daemon=True)]
        try:
            for th in helpers:
                th.start()
            result = run_scenario(parse_scenario(scenario(), source="test.yaml"), run_dir, progress=False,
                                  pcap=True, tap=[("mcap", str(base / "run.mcap"))])
            out, _ = hostile.communicate(timeout=HOSTILE_LIFE_S)
        finally:
            if hostile.poll() is None:
                hostile.kill()
                hostile.wait()
    for th in helpers:
        th.join(timeout=30)
    left = None
    try:
        assert_nothing_left(run_dir)
    except AssertionError as exc:
        left = str(exc) or repr(exc)
    plan_json = (run_dir / "plan.json").read_text(encoding="utf-8")
    lines = bus.ports_file().read_text().splitlines() if bus.ports_file().exists() else []
    mine = {int(x) for line in lines if line.split()[:1] == [str(os.getpid())] for x in line.split()[2:]}
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    return DefaultLikeRun(result=result, run_dir=result.run_dir, secrets_base=secrets_base, sent=sent,
                          cloud_killed=killed, hostile_returncode=hostile.returncode, hostile_output=out or "",
                          hostile_report=report, left_behind=left,
                          ports_still_reserved=_plan_ports(plan_json) & mine, mcap=base / "run.mcap")
