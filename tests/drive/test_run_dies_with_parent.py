"""A networked test's ``ldt run`` ends with the process that started it, even a SIGKILLed one.

A Ray worker running a networked test can be SIGKILLed (its node lost, the test's own kill in
tests/cluster); before ``LDT_PARENT_PID`` its ``ldt run`` child, in a session of its own, drove on
until its time cap with all its nodes. The parent here is a stand-in for the worker: a Python
process that starts ``ldt run`` the way ``testbed.drive.networked.run_test`` does (the env it
passes), then is killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from testbed.interrupts import PARENT_PID_ENV
from tests.waiting import wait_until


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie of ours counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _of_run(out: Path) -> list[str]:
    """The processes whose command line names the run folder (its nodes and their children)."""
    found = subprocess.run(["pgrep", "-af", str(out)], capture_output=True, text=True).stdout.splitlines()
    return [line for line in found if "pgrep" not in line]


def test_ldt_run_stops_with_its_nodes_when_the_parent_is_killed(tmp_path: Path) -> None:
    out = tmp_path / "run"
    parent_code = textwrap.dedent(f"""
        import os, subprocess, sys, time
        p = subprocess.Popen([sys.executable, "-m", "testbed.cli", "run", "--duration", "120", "--out", {str(out)!r},
                              "--no-progress"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True,
                             env=dict(os.environ, {PARENT_PID_ENV}=str(os.getpid())))
        print(p.pid, flush=True)
        time.sleep(600)
    """)
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[2])
    run_pid = int(parent.stdout.readline())
    try:
        # the nodes are being started (or run): the moment a worker is lost mid-test
        wait_until(lambda: (out / "plan.json").is_file(), 120.0, "the run to be planned", poll_s=0.05)
        time.sleep(1.0)
        parent.kill()
        parent.wait(timeout=10)
        wait_until(lambda: not _alive(run_pid), 60.0, "ldt run to end after its parent's SIGKILL", poll_s=0.1)
        meta = json.loads((out / "run.json").read_text())
        assert meta["status"] == "interrupted", meta.get("status")
        # a node's own child (the links node's relays process) ends by its death signal, a moment after
        # ldt run: every process of the run is gone within seconds, by itself
        wait_until(lambda: not _of_run(out), 15.0, "every process of the run to end", poll_s=0.1,
                   detail=lambda: _of_run(out))
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if _alive(run_pid):
            os.kill(run_pid, signal.SIGKILL)
