"""The stop of a run's nodes (``orchestrator._stop_children``) when a killed node is slow to go.

Seen with 100 CAVs over two namespace hosts: the links process (302 TUN pairs) was SIGKILLed at the
stop and still tearing its devices down 5 s later. The stop's last ``wait`` raised ``TimeoutExpired``
out of ``run_scenario``'s ``finally``, so the routers, namespaces and secrets were not cleaned up and
run.json kept ``status: running`` without the run's real error.
"""

from __future__ import annotations

import queue
import signal
import subprocess
import sys

from testbed.nodes.orchestrator import (
    LINKS_READY_S_PER_LINK,
    READY_TIMEOUT_S,
    Child,
    _stop_children,
    make_plan,
    ready_timeout_s,
)
from testbed.runs.scenario import parse_scenario

#: a node that hears neither ``stop`` nor SIGTERM: only SIGKILL ends it
DEAF = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('up', flush=True)\ntime.sleep(60)"


class SlowToReap:
    """A real process whose reaping after SIGKILL takes longer than anyone waits (its kernel teardown)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self._proc, self.killed = proc, False

    def __getattr__(self, name: str):  # noqa: ANN204 - stdin, poll, send_signal, returncode: the real ones
        return getattr(self._proc, name)

    def kill(self) -> None:
        self.killed = True
        self._proc.kill()

    def wait(self, timeout: float | None = None) -> int:
        if self.killed:
            raise subprocess.TimeoutExpired(self._proc.args, timeout)
        return self._proc.wait(timeout=timeout)


def _deaf_child(node_id: str) -> tuple[Child, subprocess.Popen]:
    proc = subprocess.Popen([sys.executable, "-c", DEAF], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return Child(id=node_id, role="links", proc=proc, events=queue.Queue()), proc


def test_a_killed_node_slow_to_go_neither_raises_nor_stops_the_others_reaping() -> None:
    slow, slow_proc = _deaf_child("links")
    slow.proc = SlowToReap(slow_proc)  # type: ignore[assignment]
    deaf, deaf_proc = _deaf_child("cloud")
    try:
        unreaped = _stop_children([slow, deaf], grace_s=0.4, reap_s=0.3)
        assert unreaped == ["links"]
        assert deaf_proc.returncode == -signal.SIGKILL  # the other one was killed and reaped all the same
        assert slow.proc.killed and slow.expected_exit
    finally:
        for p in (slow_proc, deaf_proc):
            p.kill()
            p.wait(timeout=10)


def test_the_links_ready_timeout_grows_with_the_links(tmp_path) -> None:
    one = {"name": "t", "seed": 1, "duration_s": 10.0, "rsus": [{"id": "rsu-1", "intersection": 1}],
           "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0}]}
    plan = make_plan(parse_scenario(one, source="t.yaml"), tmp_path)
    assert ready_timeout_s("cav", plan) == READY_TIMEOUT_S["cav"]
    assert ready_timeout_s("links", plan) == READY_TIMEOUT_S["links"] + LINKS_READY_S_PER_LINK * len(plan.links)
    assert len(plan.links) >= 3
