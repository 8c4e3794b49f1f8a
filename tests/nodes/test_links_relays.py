"""The links node's relays in their own process: steered over ``apply_control``, stopped with logs and
tables written, and gone with their parent, even a parent killed with SIGKILL."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap

import pytest

from testbed.nodes.links_relays import RelaysProcess, answer
from testbed.nodes.orchestrator import make_plan
from testbed.runs import schema as S
from testbed.runs.plan import Plan
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table
from tests.runs.test_plan import BASE
from tests.waiting import wait_until


def _plan(tmp_path) -> tuple[Plan, object, socket.socket]:
    """A planned run whose first UDP relay targets a socket of this test (its link keeps only that relay)."""
    plan = make_plan(parse_scenario(dict(BASE), source="t.yaml"), tmp_path / "run")
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(5.0)
    spec = next(s for s in plan.links if s.udp)
    listen = spec.udp[0][0]
    spec = dataclasses.replace(spec, udp=((listen, f"127.0.0.1:{sink.getsockname()[1]}"),), tcp=())
    plan = dataclasses.replace(plan, links=tuple(spec if s.name == spec.name else s for s in plan.links))
    (tmp_path / "run").mkdir(exist_ok=True)
    plan.write(plan.run_dir)
    return plan, spec, sink


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie (exited, not yet reaped by whoever adopted it) is gone too
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_a_bad_command_is_refused_with_its_reason_and_the_link_stays_as_it_was() -> None:
    class FakeLink:
        def __init__(self) -> None:
            self.distance = None

        def set_distance(self, d):  # noqa: ANN001, ANN202
            self.distance = d

    link = FakeLink()
    relays = {"cav-1.wifi": type("R", (), {"link": link})()}
    for line, why in (("not json", "Expecting value"), ('["cav-1.wifi"]', '"link"'),
                      ('{"link": "cav-9.wifi", "distance_m": 3}', "unknown link 'cav-9.wifi'"),
                      ('{"link": "cav-1.wifi", "seq": 4, "rm": "-rf"}', "unknown control key"),
                      ('{"link": "cav-1.wifi", "distance_m": "far"}', "distance_m must be a number")):
        reply = answer(relays, line)
        assert reply["ok"] is False and why in reply["error"], (line, reply)
    assert link.distance is None
    assert answer(relays, '{"link": "cav-9.wifi", "seq": 7, "outage": true}')["seq"] == 7  # matched even refused


def test_relays_process_forwards_is_steered_and_writes_its_logs_and_tables_at_stop(tmp_path) -> None:
    plan, spec, sink = _plan(tmp_path)
    child = RelaysProcess(tmp_path / "run" / "plan.json", "links")
    try:
        ready = child.wait_ready(60.0)
        assert ready["links"] == sorted(s.name for s in plan.links) and ready["epochs_ns"][spec.name] > 0
        host, port = spec.udp[0][0].rsplit(":", 1)
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def seen(fate: str) -> int:
            return child.request(spec.name, counters=True)["counters"]["up"][fate]["packets"]

        for i in range(20):
            sender.sendto(b"x%d" % i, (host, int(port)))
        wait_until(lambda: seen("delivered") + seen("lost") == 20 or None, 10.0, "20 datagrams through the model")
        delivered = seen("delivered")
        got = {sink.recv(100) for _ in range(delivered)}  # what the model let through, and only that
        assert delivered >= 10 and len(got) == delivered and got <= {b"x%d" % i for i in range(20)}
        # the model is steered there: an outage drops what comes next
        assert child.request(spec.name, outage=True)["up"] is False
        for _ in range(5):
            sender.sendto(b"lost", (host, int(port)))
        wait_until(lambda: seen("outage") == 5 or None, 10.0, "5 datagrams dropped by the outage")
        assert seen("delivered") == delivered
        with pytest.raises(RuntimeError, match="unknown link"):
            child.request("cav-9.wifi", distance_m=3.0)
        sender.close()
    finally:
        assert child.stop()
        sink.close()
    assert child.stop()  # twice is safe
    run = tmp_path / "run"
    saved = json.loads((run / "links" / "counters.json").read_text())
    assert saved[spec.name]["up"]["delivered"]["packets"] == delivered and "timing" in saved[spec.name]
    assert (run / "links" / f"{spec.name}.parquet").is_file()
    df = S.TABLES[S.LINK_TIMING].typed(read_table(run, S.LINK_TIMING))
    row = df[(df[S.LINK] == spec.name) & (df[S.DIRECTION] == "up")].iloc[0]
    assert (row[S.NODE], row[S.PACKETS], row[S.DELIVERED]) == ("links", 25, delivered)


def test_a_relays_process_that_cannot_start_says_why(tmp_path) -> None:
    plan, spec, sink = _plan(tmp_path)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    host, port = spec.udp[0][0].rsplit(":", 1)
    taken.bind((host, int(port)))  # the relay's listen port, taken
    child = RelaysProcess(tmp_path / "run" / "plan.json", "links")
    try:
        with pytest.raises(RuntimeError, match="the relays did not start: .*Address already in use"):
            child.wait_ready(60.0)
    finally:
        child.stop()
        taken.close()
        sink.close()
    assert child.proc.returncode == 1


def test_the_relays_process_dies_with_a_killed_parent_and_still_writes_its_logs(tmp_path) -> None:
    plan, spec, sink = _plan(tmp_path)
    # the parent: a bare interpreter that starts the relays as the links node does (without a second
    # load of the testbed); the child's stdin is the parent's, which this test holds open, so that
    # only the death signal can end it (a closed stdin would stop it too)
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import os, subprocess, sys, time
        child = subprocess.Popen([sys.executable, "-m", "testbed.nodes.links_relays", "--plan",
                                  {str(tmp_path / "run" / "plan.json")!r}, "--id", "links",
                                  "--parent-pid", str(os.getpid())],
                                 stdout=subprocess.PIPE, text=True)
        assert '"ready": true' in child.stdout.readline()
        print(child.pid, flush=True)
        time.sleep(600)
        """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        pid = int(parent.stdout.readline())
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        wait_until(lambda: _gone(pid) or None, 10.0, "the relays process gone after its parent")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        parent.stdout.close()
        parent.stdin.close()
        sink.close()
    # its SIGTERM stop ran: the counters and the log are there (its death signal was SIGTERM, not SIGKILL)
    assert json.loads((tmp_path / "run" / "links" / "counters.json").read_text())[spec.name]["up"]
    assert (tmp_path / "run" / "links" / f"{spec.name}.parquet").is_file()


def test_a_relays_process_waiting_for_its_turn_opens_nothing_and_a_stop_ends_it(tmp_path) -> None:
    plan, spec, sink = _plan(tmp_path)
    sink.close()
    child = RelaysProcess(tmp_path / "run" / "plan.json", "links", wait_start=True)
    try:
        wait_until(lambda: "waiting for start" in ((tmp_path / "run" / "logs" / "links.relays.log").read_text()
                                                  if (tmp_path / "run" / "logs" / "links.relays.log").exists()
                                                  else "") or None, 60.0, "the relays' code loaded")
        host, port = spec.udp[0][0].rsplit(":", 1)
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind((host, int(port)))  # the relay's port is still free: nothing bound before start
        probe.close()
    finally:
        assert child.stop()
    assert not (tmp_path / "run" / "links").exists()
