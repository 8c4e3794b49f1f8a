"""The links node's relays in a process of their own: no zenoh, no bus thread, no GIL to share.

The links node (``testbed.nodes.links_node``) keeps the bus work (the CAV poses, ``link_state``, the
time and byte faults) and starts this process for the relays: ``python -m testbed.nodes.links_relays
--plan RUN/plan.json --id ID --parent-pid PID``. A zenoh callback or any other Python thread of the
links node then holds the node's GIL, not this one, so it cannot delay the reader that stamps an
arriving packet (a priority inversion under a loaded host: the FIFO reader waited for a
normal-priority thread that held the GIL and had lost its core). The model stays in one place: each
link's ``Link`` lives here, steered by the node over the one control protocol
(``testbed.net.runtime.apply_control``).

The pipes (one JSON object a line):

- out, first: ``{"ready": true, "links": [...], "epochs_ns": {...}, "timing": "..."}``, or
  ``{"error": "..."}`` and exit 1 when a relay cannot start (a port taken, a bad profile);
- in: ``{"link": NAME, "distance_m": D}``, ``{"link": NAME, "outage": true}``, ``{"link": NAME,
  "counters": true}`` (``apply_control``'s keys), each answered by one line, in order;
- in: ``stop`` (or the pipe closed, or SIGTERM): relays drained and closed, packet logs and pcaps
  flushed, ``RUN/links/counters.json`` and ``tables/link_timing`` written, then
  ``{"stopped": true}`` and exit 0.

It dies with the links node (``PR_SET_PDEATHSIG`` with SIGTERM, so even a ``kill -9`` of the node
leaves the logs flushed); SIGINT is the node's to act on (Ctrl-C reaches the whole process group, and
the node then says ``stop``). It imports only the relays' code, the plan and the tables.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, TextIO

from testbed.runs.plan import load_plan
from testbed.runs.schema import LINK_TIMING
from testbed.runs.tables import Table

if TYPE_CHECKING:
    from testbed.net.profile import LinkProfile
    from testbed.net.reactor import Reactor
    from testbed.net.runtime import LinkRelay
    from testbed.runs.plan import LinkPlan, Plan

log = logging.getLogger(__name__)

#: what a relays process's stop may take at most for its drain (the orchestrator SIGTERMs the links
#: node 4 s after ``stop``; the tables' writing comes on top)
DRAIN_S = 0.5


def _addr(s: str) -> tuple[str, int]:
    host, port = s.rsplit(":", 1)
    return host, int(port)


def build_relay(spec: LinkPlan, profile: LinkProfile, links_dir: Path, reactor: Reactor, pcap: bool) -> LinkRelay:
    """The link's relay (not started): its packet log beside the other links', and its pcap when asked.
    Under ``--isolation netns`` (``spec.tun``), the link's TUN pair instead, which stands where a relay does."""
    from testbed.net.runtime import LinkRelay

    if spec.tun is not None:
        from testbed.nodes.isolation import tun_link

        return tun_link(spec, profile, links_dir, reactor, pcap)

    return LinkRelay(profile, udp=[(_addr(a), _addr(b)) for a, b in spec.udp],
                     tcp=[(_addr(a), _addr(b)) for a, b in spec.tcp], seed=spec.seed,
                     log_path=links_dir / f"{spec.name}.parquet",
                     pcap_path=links_dir / f"{spec.name}.pcap" if pcap else None, reactor=reactor)


def write_timing(ctx: Any, relays: dict) -> None:
    """``tables/link_timing`` from every link's closed packet log; a link whose log cannot be read
    is logged and left out (its rows would be guesses), the others are still written.
    ``ctx``: anything with ``run_dir``, ``id`` (the node's, which names the table's file) and ``log``."""
    timing = Table(ctx.run_dir, LINK_TIMING, ctx.id)
    try:
        for name, relay in relays.items():
            try:
                rows = relay.timing_rows(name)
            except Exception as exc:  # noqa: BLE001
                ctx.log.warning("%s: no link_timing rows: %s", name, exc)
                continue
            for row in rows:
                timing.add(**row)
    finally:
        timing.close()


def close_relays(ctx: Any, relays: dict, reactor: Reactor) -> None:
    """The end of every links process, in or out of the node: counters read, all relays drained in one
    wait (60 relays draining one after another outlasted the grace period) and closed, logs flushed,
    then ``RUN/links/counters.json`` and ``tables/link_timing``."""
    from testbed.net.runtime import LinkRelay

    counters = {}
    for name, relay in relays.items():
        try:
            counters[name] = relay.counters() if relay.link is not None else {}
        except Exception as exc:  # noqa: BLE001
            counters[name] = {"error": str(exc)}
    LinkRelay.stop_all(relays.values(), drain_s=DRAIN_S)
    reactor.close()
    links_dir = ctx.run_dir / "links"
    links_dir.mkdir(parents=True, exist_ok=True)
    (links_dir / "counters.json").write_text(json.dumps(counters, indent=1), encoding="utf-8")
    write_timing(ctx, relays)


def answer(relays: dict, line: str) -> dict:
    """One command of the node (a JSON object with ``link`` and ``apply_control``'s keys) applied to
    its link; the reply. A bad command is refused with the reason, and the process goes on."""
    from testbed.errors import UserError
    from testbed.net.runtime import apply_control

    seq = None
    try:
        command = json.loads(line)
        if not isinstance(command, dict) or not isinstance(command.get("link"), str):
            raise ValueError('a command is a JSON object with "link"')
        seq = command.pop("seq", None)
        name = command.pop("link")
        relay = relays.get(name)
        if relay is None or relay.link is None:
            raise ValueError(f"unknown link {name!r}; links: {sorted(relays)}")
        return {**apply_control(relay.link, command), "seq": seq}
    except (ValueError, TypeError, UserError) as exc:
        return {"ok": False, "error": str(exc), "seq": seq}


class _Stop(Exception):
    """SIGTERM: leave the command loop and stop as for ``stop``."""


def _die_with_parent(parent_pid: int) -> None:
    """SIGTERM when the links node's thread that started this process ends (its main thread, so the
    process); a parent already gone before the signal was armed is seen by its pid."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if parent_pid and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def serve(plan: Plan, node_id: str, stdin: TextIO, stdout: TextIO) -> int:
    """Start every relay of the plan, say ready, answer commands until ``stop``, close all."""
    from testbed.net.reactor import Reactor

    run_dir = Path(plan.run_dir)
    ctx = SimpleNamespace(run_dir=run_dir, id=node_id, log=log)
    links_dir = run_dir / "links"
    links_dir.mkdir(parents=True, exist_ok=True)

    def out(obj: dict) -> None:
        stdout.write(json.dumps(obj) + "\n")
        stdout.flush()

    reactor = Reactor(realtime=plan.links_realtime)
    relays: dict[str, Any] = {}
    try:
        try:
            profiles = {spec.name: plan.link_profile(spec.name) for spec in plan.links}  # all refusals first
            for spec in plan.links:
                relay = build_relay(spec, profiles[spec.name], links_dir, reactor, plan.links_pcap)
                relay.start()
                relays[spec.name] = relay
            reactor.start(name="ldt-links")
        except _Stop:
            return 0
        except Exception as exc:  # noqa: BLE001 - said to the node, which fails its start with it
            log.exception("relays did not start")
            out({"error": f"{type(exc).__name__}: {exc}"})
            return 1
        summary = reactor.realtime_state.summary()
        log.info("relay timing (links.realtime): %s", summary)
        out({"ready": True, "links": sorted(relays), "timing": summary,
             "epochs_ns": {n: r.link.start_ns for n, r in relays.items()}})
        try:
            for line in stdin:
                line = line.strip()
                if line == "stop":
                    break
                if line:
                    out(answer(relays, line))
        except _Stop:
            log.info("SIGTERM: stopping")
        return 0
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the stop is under way: let it finish
        close_relays(ctx, relays, reactor)
        try:
            out({"stopped": True})
        except (BrokenPipeError, ValueError, OSError):
            pass


class RelaysProcess:
    """The links node's side of the relays process: start it, wait for its ready line, ask it, stop it.

    ``request`` may be called from any thread (the bus's callbacks and the node's loop): one request
    at a time, each reply matched by its sequence number, so a reply that came after its request
    timed out is never taken for the next one's."""

    def __init__(self, plan_path: str | Path, node_id: str, wait_start: bool = False) -> None:
        """``wait_start``: the process loads its code and waits for :meth:`start` before it opens
        anything (so that it loads while the node waits for its turn)."""
        import queue
        import subprocess
        import threading

        self._lock = threading.Lock()
        self._seq = 0
        self._lines: queue.Queue[str] = queue.Queue()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "testbed.nodes.links_relays", "--plan", str(plan_path), "--id", node_id,
             "--parent-pid", str(os.getpid()), *(["--wait-start"] if wait_start else [])],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, name="links-relays-out", daemon=True)
        self._reader.start()

    def start(self) -> None:
        """Let a process started with ``wait_start`` open its relays (then :meth:`wait_ready`)."""
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write("start\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError, OSError) as exc:
            raise RuntimeError(f"the relays process is gone: {exc}") from None

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put("")  # the process closed its end: it is gone

    def _next(self, timeout_s: float) -> dict | None:
        """The next line as an object, None at the process's end; TimeoutError after ``timeout_s``."""
        import queue

        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"the relays process said nothing in {timeout_s:g} s") from None
        if not line:
            self._lines.put("")  # every later reader sees the end too
            return None
        return json.loads(line)

    def wait_ready(self, timeout_s: float, stop: Any = None) -> dict:
        """The ready line (``links``, ``epochs_ns``, ``timing``). RuntimeError with the process's own reason
        when it fails to start, or when ``stop`` (an Event) is set first; TimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                msg = self._next(0.2)
            except TimeoutError:
                if stop is not None and stop.is_set():
                    raise RuntimeError("stopped before the relays were ready") from None
                if time.monotonic() > deadline:
                    raise
                continue
            if msg is None:
                raise RuntimeError(f"the relays process exited before it was ready (exit {self.proc.wait()})")
            if "error" in msg:
                raise RuntimeError(f"the relays did not start: {msg['error']}")
            if msg.get("ready"):
                return msg

    def request(self, link: str, timeout_s: float = 2.0, **command: Any) -> dict:
        """One ``apply_control`` command to ``link``; its reply. RuntimeError when the process is gone or
        refuses the command (with its reason)."""
        with self._lock:
            self._seq += 1
            seq = self._seq
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write(json.dumps({"link": link, "seq": seq, **command}) + "\n")
                self.proc.stdin.flush()
            except (BrokenPipeError, ValueError, OSError) as exc:
                raise RuntimeError(f"the relays process is gone: {exc}") from None
            deadline = time.monotonic() + timeout_s
            while True:
                msg = self._next(max(0.0, deadline - time.monotonic()))
                if msg is None:
                    raise RuntimeError("the relays process is gone")
                if msg.get("seq") == seq:
                    break
        if not msg.get("ok"):
            raise RuntimeError(f"link {link}: {msg.get('error')}")
        return msg

    def stop(self, timeout_s: float = 3.5) -> bool:
        """``stop``, then wait for the relays' drain and tables (up to ``timeout_s``), else SIGKILL.
        True: the process stopped by itself, its tables written. Safe to call twice."""
        import subprocess

        proc = self.proc
        if proc.poll() is None:
            try:
                assert proc.stdin is not None
                proc.stdin.write("stop\n")
                proc.stdin.flush()
            except (BrokenPipeError, ValueError, OSError):
                pass
        clean = True
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            clean = False
            proc.kill()
            proc.wait()
        self._reader.join(1.0)  # at the pipe's end now
        for stream in (proc.stdin, proc.stdout):
            try:
                stream and stream.close()
            except (OSError, ValueError):
                pass
        return clean and proc.returncode == 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m testbed.nodes.links_relays", description=__doc__.split("\n")[0])
    ap.add_argument("--plan", required=True, type=Path)
    ap.add_argument("--id", required=True, help="the links node's id (it names the log and the tables)")
    ap.add_argument("--parent-pid", type=int, default=0)
    ap.add_argument("--wait-start", action="store_true",
                    help="load the relays' code, then wait for 'start' on stdin before opening anything")
    args = ap.parse_args(argv)

    def on_term(signum, frame) -> None:  # noqa: ANN001
        raise _Stop

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the node hears it and says stop
    _die_with_parent(args.parent_pid)
    plan = load_plan(args.plan)
    logs = Path(plan.run_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(logs / f"{args.id}.relays.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s",
                                           "%H:%M:%S"))
    logging.getLogger().handlers[:] = [handler]
    logging.getLogger().setLevel(logging.INFO)
    # a packet's receive stamp must not wait 5 ms (Python's default) for the GIL
    sys.setswitchinterval(0.0005)
    started = time.monotonic()
    try:
        if args.wait_start:
            # the code of the relays, their logs and the tables, loaded before the node's turn
            import testbed.net.packet_log
            import testbed.net.pcap
            import testbed.net.runtime  # noqa: F401
            log.info("loaded in %.1f s; waiting for start", time.monotonic() - started)
            if sys.stdin.readline().strip() != "start":
                return 0  # stopped (or the node gone) before its turn: nothing was opened
        return serve(plan, args.id, sys.stdin, sys.stdout)
    except _Stop:  # SIGTERM while the relays' code still loaded: nothing was opened
        return 0
    finally:
        log.info("relays process ends after %.1f s", time.monotonic() - started)
        logging.shutdown()


if __name__ == "__main__":
    sys.exit(main())
