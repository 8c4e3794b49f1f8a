"""A CAV process told to stop while its Wi-Fi peer is frozen (issue 16, defect 8).

One real CAV node process (``ldt node cav``) and no ``ldt run``: the world bus and the TCP radios'
far end are a zenoh peer in this test process (alive all along); the Wi-Fi radio's far end, with
the RSU's liveliness token, is a small process that is frozen (SIGSTOP), as a stalled RSU is.
The CAV notices the silence (or the RSU gone) and re-opens its Wi-Fi session to it (``cav_logic``'s
watchdog); then it is told ``stop``. It must exit 0 before the orchestrator would
SIGTERM it (half its ``STOP_GRACE_S``), its tables flushed and closed. Before the fix the stop
waited on zenoh's close of the dead session (~10 s) and the interpreter's teardown, and the
orchestrator's SIGTERM landed inside a zenoh call (exit -15 or -6).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from testbed.nodes import bus
from testbed.nodes.orchestrator import STOP_GRACE_S, make_plan, plan_ports
from testbed.nodes.runtime import pack_arrays
from testbed.nodes.world_node import truth_message
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table
from testbed.twin.frame import GroundTruthFrame

SCENARIO = {
    "name": "cav-stop", "seed": 3, "duration_s": 60.0, "warmup_s": 0.0,
    "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
    "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0}],
    "cp": {"probe_seconds": 0.0, "direct_mirror": False},
    # the test plays the RSU and the world with sessions of its own: an open bus, plain CP
    "security": {"bus": "open", "cp": "plain"},
}

#: the frozen peer: the Wi-Fi radio's far end, the RSU's liveliness token and CP (empty) at 10 Hz. Its
#: CP's run time ``t`` is the wall clock since the test's epoch (argv 4), as the test's world's is: two
#: loops counting their own 0.1 s ticks drift apart on a busy host, and past the CAV's 1 s freshness
#: window it rejects every message as implausible (a CI run saw no CP at all)
FROZEN_PEER = """
import sys, time
from testbed.nodes import bus, cp_message as cpm
s = bus.peer([sys.argv[1]], lowlatency=sys.argv[2] == "1")
epoch_ns = int(sys.argv[4])
token = s.liveliness().declare_token(bus.K.alive(sys.argv[3]))
pub = bus.datagram_publisher(s, bus.K.cp(sys.argv[3]))
print("ready", flush=True)
k = 0
while True:
    k += 1
    now_ns = time.time_ns()
    pub.put(bytes(cpm.encode(cpm.CpMessage(rsu_id=1, frame=k, seq=k, t=(now_ns - epoch_ns) / 1e9, origin_x=9.0,
                                           origin_y=9.0, send_time_ns=now_ns))))
    time.sleep(0.1)
"""


def _truth() -> GroundTruthFrame:
    n = 3
    return GroundTruthFrame(t=0.0, frame=0, sumo_id=[f"w{i}" for i in range(n)], category=np.zeros(n, np.int8),
                            length=np.full(n, 4.5), width=np.full(n, 1.8), x=np.array([5.0, 12.0, -8.0]),
                            y=np.array([3.0, -3.0, 6.0]), yaw=np.zeros(n), v=np.full(n, 3.0),
                            v_lon=np.full(n, 3.0), v_lat=np.zeros(n))


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> None:
    """Until ``text`` is in the log ``path`` (the CAV's own account of what it did)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.is_file() and text in path.read_text(encoding="utf-8", errors="replace"):
            return
        assert proc.poll() is None, f"the CAV died (code {proc.returncode}) waiting for {text!r}"
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {path.name} within {timeout_s:g} s:\n{path.read_text()[-2000:]}")


def test_cav_stops_within_the_grace_while_reopening_to_a_frozen_rsu(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    plan = make_plan(parse_scenario(SCENARIO, source="test_cav_stop"), run)
    plan.write(run)
    cav, rsu = plan.cavs["cav-1"], plan.rsus["rsu-1"]
    live = bus.peer([rsu.world_listen, cav.wifi_tcp_connect, cav.mmwave_connect, cav.cellular_connect])
    epoch_ns = time.time_ns()  # run time 0 of both the world and the frozen RSU's CP
    frozen = subprocess.Popen([sys.executable, "-c", FROZEN_PEER, cav.wifi_connect, "1" if plan.cp.lowlatency else "0",
                               "rsu-1", str(epoch_ns)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).parents[2])
    node = None
    stop_world = threading.Event()

    def world() -> None:  # the world bus at 10 Hz: the CAV 10 m from the RSU, inside every range
        pub_truth, pub_cavs = live.declare_publisher(bus.K.truth("rsu-1")), live.declare_publisher(bus.K.cavs("rsu-1"))
        gt, k = _truth(), 0
        while not stop_world.wait(0.1):
            wall_ns = time.time_ns()
            gt.t, gt.frame = (wall_ns - epoch_ns) / 1e9, k
            pub_truth.put(truth_message(gt, gt.t, wall_ns))
            pub_cavs.put(pack_arrays({"run_t": gt.t, "wall_ns": wall_ns, "frame": k, "k": k,
                                      "cavs": {"cav-1": [10.0, 0.0, 0.0, 0.0, True]}}, {}))
            k += 1

    ticker = threading.Thread(target=world, daemon=True)
    try:
        assert frozen.stdout is not None and frozen.stdout.readline().strip() == "ready"
        ticker.start()
        node = subprocess.Popen(["ldt", "node", "cav", "--plan", str(run / "plan.json"), "--id", "cav-1"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "LDT_ORCHESTRATOR_PID": str(os.getpid())})
        log = run / "logs" / "cav-1.log"
        _wait_for(log, "cav-1.wifi: session 1 open", node, 90.0)
        rx = run / "tables" / "cp_rx" / "cav-1.jsonl"  # CP arrives: the RSU's token is known too
        end = time.monotonic() + 10.0
        while not (rx.is_file() and rx.stat().st_size) and time.monotonic() < end and node.poll() is None:
            time.sleep(0.05)
        rejects = run / "tables" / "cp_rejects" / "cav-1.jsonl"
        assert rx.is_file() and rx.stat().st_size, \
            f"no CP reached the CAV; its rejects: {rejects.read_text()[-1500:] if rejects.is_file() else 'none'}"
        frozen.send_signal(signal.SIGSTOP)
        # the re-open to the frozen RSU is under way: asked by whichever watch fired first, the CP silence
        # while its token was still alive or its token gone (cav_logic._watch); either way the radio is
        # now connecting to a peer that does not answer
        _wait_for(log, "Wi-Fi session re-opened", node, 15.0)
        assert node.stdin is not None
        node.stdin.write("stop\n")
        node.stdin.flush()
        try:
            code = node.wait(timeout=STOP_GRACE_S / 2)  # the orchestrator SIGTERMs it then
        except subprocess.TimeoutExpired:
            pytest.fail(f"the CAV did not stop within {STOP_GRACE_S / 2:g} s of 'stop':\n{log.read_text()[-1500:]}")
        assert code == 0, f"exit {code}:\n{node.stderr.read()[-1500:] if node.stderr else ''}"
        states = read_table(run, "cav_state")  # flushed and closed: read back from its Parquet file
        assert (run / "tables" / "cav_state" / "cav-1.parquet").is_file()
        assert len(states) > 0 and states["resubscribes"].max() >= 1
    finally:
        stop_world.set()
        if ticker.is_alive():
            ticker.join(timeout=2.0)
        for p in (node, frozen):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait(timeout=10.0)
        for s in (frozen.stdout,) + ((node.stdin, node.stdout, node.stderr) if node else ()):
            if s is not None:
                s.close()
        live.close()
        bus.release_ports(plan_ports(plan))

