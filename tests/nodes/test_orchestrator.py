"""``ldt run`` leaves no wrong state behind: ports, keys, signals, crashes, full disks.

The port tests need no run. The rest are short real runs (``tests/nodes/test_run.py`` has the long
ones), each started in its own session and stopped in a ``finally``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

from testbed.nodes import bus

# ----------------------------------------------------------------------------- ports

_PLANNER = textwrap.dedent("""
    import json, os, sys, time
    from pathlib import Path
    from testbed.nodes import orchestrator
    from testbed.nodes.orchestrator import make_plan
    from testbed.runs.scenario import parse_scenario

    resolve, memo = orchestrator.resolve_link_profile, {}

    def resolve_once(choice):  # a profile's traces take ~0.3 s to parse; the ports are what is tested
        if repr(choice) not in memo:
            memo[repr(choice)] = resolve(choice)
        return memo[repr(choice)]

    orchestrator.resolve_link_profile = resolve_once

    go, n, out = Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
    scn = parse_scenario({"name": "ports", "rsus": [{"id": "r", "intersection": 1}],
                          "cavs": [{"id": "c1", "rsu": "r"}, {"id": "c2", "rsu": "r"}]}, source="ports.yaml")
    make_plan(scn, out / "warm")  # the profiles parsed before the start
    print("ready", flush=True)
    while not go.exists():  # every process starts planning at the same moment
        time.sleep(0.005)
    plans = [make_plan(scn, out / f"{os.getpid()}-{i}").to_json() for i in range(n)]
    (out / f"{os.getpid()}.json").write_text(json.dumps(plans))
    print("planned", flush=True)
    # alive until every planner is done: a dead owner's ports go back to the registry (a run that is
    # over needs them no more), and a faster process's exit would free them for the others' last plans
    sys.stdin.readline()
""")


def _plan_ports(plan_json: str) -> set[int]:
    return {int(p) for p in re.findall(r"127\.0\.0\.1:(\d+)", plan_json)}


def test_400_plans_made_at_once_by_4_processes_share_no_port(tmp_path, monkeypatch):
    monkeypatch.setenv(bus.PORTS_FILE_ENV, str(tmp_path / "ports.txt"))
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _PLANNER, str(go), "100", str(tmp_path)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(4)]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        go.touch()
        for p in procs:  # every planner alive until all have planned (the registry frees a dead one's ports)
            assert p.stdout.readline().strip() == "planned", f"a planner failed (exit {p.poll()})"
        for p in procs:
            p.stdin.close()
        for p in procs:
            assert p.wait(timeout=240) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    plans = [pl for f in tmp_path.glob("*.json") for pl in json.loads(f.read_text())]
    assert len(plans) == 400
    sets = [_plan_ports(pl) for pl in plans]
    assert all(len(s) >= 12 for s in sets)  # 1 RSU, 2 CAVs: at least 12 distinct ports each
    union: set[int] = set()
    for s in sets:
        assert not (s & union), f"ports shared between plans: {sorted(s & union)[:10]}"
        union |= s
    lo, hi = bus.port_range()
    assert all(lo <= p <= hi for p in union)  # never from the kernel's ephemeral range


def _one_shot_pid() -> tuple[int, int]:
    """The pid and start time of a process that has exited (its reservations are stale)."""
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.3)"])
    start = bus._proc_start(p.pid)
    p.wait()
    assert start is not None and bus._proc_start(p.pid) is None
    return p.pid, start


def test_reserved_ports_are_never_handed_out_and_a_dead_owners_come_back(tmp_path, monkeypatch):
    registry = tmp_path / "ports.txt"
    monkeypatch.setenv(bus.PORTS_FILE_ENV, str(registry))
    monkeypatch.setenv(bus.PORT_RANGE_ENV, "23100-23109")
    # the registry's bookkeeping is under test, not the kernel's: these ports lie in the default range,
    # where a run of another xdist worker may hold one of them now (CI, 2026-12-21: 23107 was taken
    # between release and reserve, and the last reserve found no free port)
    monkeypatch.setattr(bus, "_bindable", lambda port: True)
    live = (os.getppid(), bus._proc_start(os.getppid()))  # a process that outlives this test
    dead_pid, dead_start = _one_shot_pid()
    registry.write_text(f"{live[0]} {live[1]} " + " ".join(str(23100 + i) for i in range(6)) + "\n"
                        f"{dead_pid} {dead_start} 23106\n")
    got = set(bus.reserve_ports(4))  # 23106 (dead owner) and the three nobody held
    assert got == {23106, 23107, 23108, 23109}
    with pytest.raises(OSError, match="no free loopback port in 23100-23109"):
        bus.reserve_ports(1)
    mine = [line.split() for line in registry.read_text().splitlines() if line.startswith(f"{os.getpid()} ")]
    assert len(mine) == 1 and set(mine[0][2:]) == {str(p) for p in got}
    assert not any(line.startswith(f"{dead_pid} {dead_start} ") for line in registry.read_text().splitlines())
    bus.release_ports([23100, 23107])  # 23100 is another process's: left as it is
    assert bus.reserve_ports(1) == [23107]
    assert "23100" in registry.read_text()


# ----------------------------------------------------------------------------- runs

LDT = [sys.executable, "-m", "testbed.cli"]


def scenario(**over) -> dict:
    base = {"name": "orch", "seed": 3, "duration_s": 10.0, "warmup_s": 5.0,
            "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
            "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0}],
            "cp": {"probe_seconds": 0.0}}
    return base | over


def scenario_file(tmp_path: Path, **over) -> Path:
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(scenario(**over)), encoding="utf-8")
    return path


def assert_no_private_key(run_dir: Path) -> None:
    """No file anywhere under the run folder holds a private key (PEM or the key the run signed with)."""
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    assert files
    for p in files:
        data = p.read_bytes()
        assert b"PRIVATE KEY" not in data, p
        assert not p.name.endswith(".key"), p


def processes_of(run_dir: Path) -> list[str]:
    out = subprocess.run(["pgrep", "-f", str(run_dir)], capture_output=True, text=True).stdout.split()
    return [p for p in out if int(p) != os.getpid()]


def wait_gone(run_dir: Path, timeout_s: float = 30.0) -> list[str]:
    end = time.monotonic() + timeout_s
    while processes_of(run_dir) and time.monotonic() < end:
        time.sleep(0.2)
    return processes_of(run_dir)


def start_ldt_run(path: Path, out: Path, sigint_ignored: bool = False) -> subprocess.Popen:
    disposition = signal.SIG_IGN if sigint_ignored else signal.SIG_DFL
    return subprocess.Popen([*LDT, "run", str(path), "--out", str(out), "--no-progress"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, disposition))


def wait_for_drive(proc: subprocess.Popen, out: Path, timeout_s: float = 120.0) -> None:
    ticks = out / "tables" / "world_ticks" / "world-rsu-1.jsonl"
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        if ticks.is_file() and ticks.stat().st_size > 0:  # rows are flushed once a second
            return
        time.sleep(0.1)
    raise AssertionError(f"the drive never started (exit {proc.poll()})")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def test_a_crashed_cloud_is_counted_and_the_run_goes_on(default_like_run):
    """Not a scenario fault: the cloud dies from outside (SIGKILL) as the drive begins. RSUs and CAVs
    carry on. The run is the shared default-like run (tests/nodes/shared_run.py, 12 s of drive)."""
    result, out = default_like_run.result, default_like_run.run_dir
    assert len(default_like_run.cloud_killed) == 1
    assert result.status == "completed", result.error
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "completed" and meta["killed_by_fault"] == []
    assert [x["node"] for x in meta["nodes_lost"]] == ["cloud"] and meta["nodes_lost"][0]["code"] == -9
    assert any("cloud died" in n and "carried on" in n for n in meta["notes"])
    assert result.summary["world"]["frames"] == 120  # the drive ran to its end
    assert_no_private_key(out)
    assert wait_gone(out) == []
    assert default_like_run.ports_still_reserved == set()  # the run gave its ports back


def test_kill_9_of_ldt_run_leaves_no_node_and_kpi_check_says_the_orchestrator_died(tmp_path, capsys):
    out = tmp_path / "run"
    proc = start_ldt_run(scenario_file(tmp_path, duration_s=60.0), out)
    try:
        wait_for_drive(proc, out)
        os.kill(proc.pid, signal.SIGKILL)  # the orchestrator only: its nodes must not outlive it
        proc.communicate(timeout=10)
        left = wait_gone(out)
    finally:
        stop(proc)
        for pid in processes_of(out):
            os.kill(int(pid), signal.SIGKILL)
    assert left == [], "node processes outlived a kill -9 of ldt run"
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    from testbed.cli import main

    capsys.readouterr()
    code = main(["kpi", "check", str(out)])  # in this process: the same exit code and lines, no interpreter start
    check = capsys.readouterr()
    assert code == 2, check.out + check.err
    assert "orchestrator died" in check.err and check.err.count("\n") == 1, check.err
    assert_no_private_key(out)


def test_a_node_that_re_executed_itself_is_recorded_with_when_it_was_ready_again():
    """The RSU re-executes itself after a freeze (same pid: the orchestrator sees no exit); its
    ``restart`` event and the ``ready`` that follows it give run.json's ``restarts`` and a note."""
    from testbed.nodes.orchestrator import _Display, restart_note

    d = _Display(False, print, 10.0)
    d.event({"event": "ready", "node": "rsu-1", "t": 100.0, "restarts": 0})  # the first start: no restart
    assert d.restarts == []
    d.event({"event": "restart", "node": "rsu-1", "t": 108.0, "gap_s": 5.0, "restarts": 1, "seq": 42})
    d.event({"event": "ready", "node": "cav-1", "t": 108.5, "restarts": 1})  # another node's: not this one's
    assert d.restarts[0]["ready_ns"] is None
    assert restart_note(d.restarts[0]).endswith("it was never ready again")
    d.event({"event": "ready", "node": "rsu-1", "t": 109.25, "restarts": 1})
    assert d.restarts == [{"node": "rsu-1", "t_ns": 108 * 10**9, "gap_s": 5.0, "restarts": 1, "seq": 42,
                           "ready_ns": 109_250_000_000}]
    assert restart_note(d.restarts[0]) == ("rsu-1 re-executed itself after a 5.0 s freeze (restart 1, CP numbering "
                                           "went on after seq 42); ready again 1.25 s later")
