"""What every node process shares: its plan, log file, events to the orchestrator, stop signal.

A node is started by the orchestrator as ``ldt node ROLE --plan RUN/plan.json
--id ID``. It logs to ``RUN/logs/ID.log``, reports to the orchestrator with one
JSON object per line on stdout (``{"event": "ready"}``, progress, ``done``),
takes commands one per line on stdin (``go``, ``outage LINK on|off``), and
stops cleanly on SIGTERM or SIGINT (tables flushed and closed, sessions
closed). It also dies with the orchestrator (``PR_SET_PDEATHSIG``), so a
killed orchestrator leaves no node behind. On a closed bus its sessions present the node's
credentials (``bus.use_identity``, set here from the plan and the node's role and id).

Started by ``ldt run``, a node loads its code first and then waits for ``start`` on stdin
(:data:`START_GATE_ENV`, :meth:`NodeContext.wait_start`): the orchestrator starts every process at
once, so their seconds of imports (zenoh, SUMO, torch, pandas) overlap, and lets each one go only
once the nodes it connects to are ready.

What a node has built by then lives for the whole run, so it is frozen out of the garbage collector
(:class:`GcWatch`): a node holds 70,000-330,000 objects after its imports, and a full collection
walked them all, stopping every thread of the process for 37-319 ms (measured in a default run on
a loaded host). One such pass fell inside the CAV's Wi-Fi capacity probe, whose receipt stamps then
held the stop as if the link had been silent. Each node logs its collections' pauses at its stop.
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import os
import signal
import sys
import threading
import time
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from testbed.config import json_default
from testbed.nodes import bus, pki
from testbed.runs.plan import Plan, load_plan

__all__ = ["NodeContext", "GcWatch", "pack_arrays", "unpack_arrays", "die_with_parent", "START_GATE_ENV"]

#: set (to "1") by ``ldt run`` for the nodes it starts: :meth:`NodeContext.wait_start` waits for
#: ``start`` on stdin. Taken out of the environment when read, so a process that re-executes itself
#: (an RSU after a freeze, ``os.execve`` with its environment) does not wait again.
START_GATE_ENV = "LDT_START_GATE"


#: the most a node's stop waits for its threads and zenoh's closes: the orchestrator SIGTERMs a node
#: that has not exited 4 s after ``stop`` (half its ``STOP_GRACE_S``), and the tables' conversion to
#: Parquet comes on top
STOP_BUDGET_S = 2.0


class GcWatch:
    """Times the cyclic garbage collector's passes in this process and freezes what must not be walked.

    ``freeze()`` moves every object alive now into the collector's permanent generation
    (``gc.freeze``), where no pass looks at it again: a node calls it once its code is loaded and once
    it is ready. The pauses are timed from the collector's own callbacks, per generation, so a run's
    logs say what the process's stops were (``summary``)."""

    def __init__(self) -> None:
        self._started_ns = 0
        self.count = [0, 0, 0]
        self.longest_ms = [0.0, 0.0, 0.0]
        self.total_ms = [0.0, 0.0, 0.0]
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._started_ns = time.perf_counter_ns()
            return
        gen = info["generation"]
        ms = (time.perf_counter_ns() - self._started_ns) / 1e6
        self.count[gen] += 1
        self.total_ms[gen] += ms
        self.longest_ms[gen] = max(self.longest_ms[gen], ms)

    def freeze(self) -> int:
        """Freeze every object alive now; the number frozen so far."""
        gc.freeze()
        return gc.get_freeze_count()

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)

    def __enter__(self) -> GcWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> str:
        gens = ", ".join(f"generation {g}: {self.count[g]}, longest {self.longest_ms[g]:.1f} ms, "
                         f"total {self.total_ms[g]:.1f} ms" for g in range(3))
        return f"garbage collector ({gc.get_freeze_count()} objects frozen): {gens}"


def end_process(ctx: NodeContext, code: int, left_behind: list[str]) -> typing.NoReturn:
    """End a node's process at once after its normal return, tables closed and logs flushed.

    The interpreter's own teardown is skipped (``os._exit``): it would drop the zenoh sessions still
    closing (each drop waits for zenoh's close, ~10 s to a vanished peer) and end daemon threads
    that are inside zenoh's runtime, which aborts the process ("FATAL: exception not rethrown",
    exit -6). ``left_behind``: what was still closing at the stop's deadline, named in the log."""
    if left_behind:
        ctx.log.warning("stopped with %s still running (a session to a peer that is gone): left to the "
                        "process's end", ", ".join(left_behind))
    ctx.log.info(ctx.gc.summary())
    ctx.log.info("stopped: exit %d", code)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def die_with_parent(pid_env: str = "LDT_ORCHESTRATOR_PID") -> None:
    """SIGTERM this process when its parent dies (Linux; a no-op elsewhere).

    The death signal is armed only once the process runs, so a parent killed before that (``kill
    -9`` of ``ldt run`` while its nodes start) would never send it: the parent's pid comes in
    ``pid_env`` (a node: ``LDT_ORCHESTRATOR_PID``; ``ldt run`` itself: ``testbed.interrupts.PARENT_PID_ENV``), and a
    process whose parent is no longer that one stops now."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    expected = os.environ.get(pid_env, "")
    if expected.isdigit() and os.getppid() != int(expected):
        os.kill(os.getpid(), signal.SIGTERM)


class NodeContext:
    """The running node: plan, id, logger, stop event, events out, commands in."""

    def __init__(self, plan_path: str | Path, node_id: str, role: str) -> None:
        # the secrets the orchestrator handed over (a socket, pki.SECRETS_FD_ENV): the process is made
        # non-dumpable first, so no other process of the user reads them from its /proc or memory
        pki.take_node_secrets()
        self.plan_path = Path(plan_path)
        self.plan: Plan = load_plan(self.plan_path)
        self.id = node_id
        self.role = role
        self.run_dir = Path(self.plan.run_dir)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.log = logging.getLogger(f"ldt.{node_id}")
        handler = logging.FileHandler(self.run_dir / "logs" / f"{node_id}.log", encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s",
                                               "%H:%M:%S"))
        root = logging.getLogger()
        root.handlers[:] = [handler]
        root.setLevel(logging.INFO)
        # on a closed bus every session this process opens presents this node's credentials, and
        # its listeners enforce the run's access control (bus.use_identity)
        bus.use_identity(bus.identity_for(self.plan, role, node_id))
        self.stop = threading.Event()
        self.go = threading.Event()
        self._gated = os.environ.pop(START_GATE_ENV, "") == "1"
        self._start = threading.Event()  # ``start`` on stdin, or a stop (which ends the wait too)
        self._out_lock = threading.Lock()
        self._commands: dict[str, Callable[[list[str]], None]] = {}
        die_with_parent()
        self.gc = GcWatch()
        # a receive callback must not wait 5 ms (Python's default) for the GIL: its stamp is the receipt time
        sys.setswitchinterval(0.0005)
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        threading.Thread(target=self._read_stdin, name="stdin", daemon=True).start()

    def _on_signal(self, signum, frame) -> None:  # noqa: ANN001
        self.log.info("signal %d: stopping", signum)
        self.stop.set()
        self.go.set()
        self._start.set()

    def wait_start(self) -> bool:
        """Under ``ldt run`` (:data:`START_GATE_ENV`), wait for ``start`` on stdin; elsewhere go on at once.

        The node's code is loaded and its plan read, but nothing is opened yet (no session, port or
        table): a run stopped while its nodes load has nothing to close here. True: do the node's
        work; False: a stop (``stop``, SIGTERM, SIGINT, stdin closed) came first, return at once."""
        if self._gated:
            self.log.info("loaded; waiting for start")
            self.emit("loaded")
            while not self._start.wait(0.2):  # a timeout: the signal handler runs between the waits
                pass
        self.gc.freeze()  # the imports and the plan: the bulk of what the process will ever hold
        return not self.stop.is_set()

    def on_command(self, name: str, fn: Callable[[list[str]], None]) -> None:
        self._commands[name] = fn

    def _read_stdin(self) -> None:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "go":
                self.go.set()
            elif words[0] == "start":
                self._start.set()
            elif words[0] == "stop":
                self.stop.set()
                self.go.set()
                self._start.set()
            elif words[0] in self._commands:
                try:
                    self._commands[words[0]](words[1:])
                except Exception as exc:  # noqa: BLE001 - a bad command must not kill the node
                    self.log.error("command %r failed: %s", line.strip(), exc)
            else:
                self.log.warning("unknown command %r", line.strip())
        # stdin closed: the orchestrator is gone
        self.stop.set()
        self.go.set()
        self._start.set()

    def ready(self, **fields: Any) -> None:
        """Tell the orchestrator the node is set up (its sessions, tables, twin), frozen first: what
        was built to get here lives for the run and is not the collector's to walk."""
        self.gc.freeze()
        self.emit("ready", **fields)

    def emit(self, event: str, **fields: Any) -> None:
        """One JSON line to the orchestrator."""
        line = json.dumps({"event": event, "node": self.id, "t": time.time(), **fields}, default=json_default)
        with self._out_lock:
            try:
                sys.stdout.write(line + "\n")
                sys.stdout.flush()
            except (BrokenPipeError, ValueError):
                self.stop.set()


# ----------------------------------------------------------------------------- array messages


def pack_arrays(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    """``meta`` (JSON) and named numpy arrays in one buffer (the world bus's trusted format)."""
    specs, blobs, offset = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        specs.append([name, a.dtype.str, list(a.shape), offset])
        blobs.append(a.tobytes())
        offset += a.nbytes
    head = json.dumps({"meta": meta, "arrays": specs}, default=json_default).encode()
    return len(head).to_bytes(4, "little") + head + b"".join(blobs)


def unpack_arrays(buf: bytes | memoryview) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    mv = memoryview(buf)
    n = int.from_bytes(mv[:4], "little")
    head = json.loads(bytes(mv[4:4 + n]))
    base = 4 + n
    arrays = {}
    for name, dtype, shape, offset in head["arrays"]:
        dt = np.dtype(dtype)
        count = int(np.prod(shape)) if shape else 1
        arrays[name] = np.frombuffer(mv, dtype=dt, count=count, offset=base + offset).reshape(shape)
    return head["meta"], arrays
