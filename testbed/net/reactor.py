"""A single-threaded event loop that fires timers to within tens of microseconds.

asyncio's epoll selector rounds timeouts up to whole milliseconds and a bare
``time.sleep`` wakes 0.1-0.3 ms late, both too coarse for a link emulator. This
loop waits in ``select.select`` (microsecond timeouts) with the thread's timer
slack set to 1 ns, wakes ``spin_us`` before the next deadline and busy-waits the
rest. A timer armed with ``spin=False`` is not spun for: the loop sleeps to its deadline itself
(a bulk TCP flush, whose bytes are written ``COALESCE_NS`` at a time anyway): under SCHED_FIFO
that spin took a core's time from the endpoints of the download it was timing (docs/nodes.md,
"Where the download's excess over its window goes"). Arrival times do not depend on when the
loop reads a socket: the UDP and TCP relays take them from the kernel (SO_TIMESTAMPNS).

One reactor owns every socket and timer of the relays in a process, so the relay
path never contends for the GIL with another relay thread. Clock: ``time.time_ns``
(CLOCK_REALTIME), the clock the kernel stamps packets with and the testbed's KPI
stamps use.

How the loop's thread is scheduled and how it waits (SCHED_FIFO, affinity,
memory lock, timerfd, SO_BUSY_POLL, the spin and its bound) comes from one
:class:`testbed.net.realtime.RealtimeConfig`; ``timing_info()`` says which of
them took effect, so a run can say how it was timed.

With ``release: compiled`` the reactor also runs the native release thread of
:mod:`testbed.net.fast`: a holder hands it a datagram with its egress time
(``release_at``) instead of arming a timer, and the loop collects what it sent
every ``RELEASE_DRAIN_NS`` (``_released`` on the holder: packet log, pcap,
counters), off the timing path. Where the extension is missing the holders keep
their timers and ``timing_info()["release"]`` says ``python``.

With ``release: compiled-reader`` the loop also runs the extension's TCP reader thread: a TCP
pipe hands it its source socket (``read_with``) instead of registering a readiness callback, the
thread reads each socket as soon as the kernel has bytes and stamps the read, and the loop drains
those reads when the thread's eventfd says so (``_read_item`` on the pipe), so the ingress stamp no
longer waits for this thread to get the GIL and a core.
"""

from __future__ import annotations

import gc
import heapq
import itertools
import logging
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from testbed.net.fast import UNAVAILABLE, releaser_module
from testbed.net.realtime import (
    RealtimeConfig,
    RealtimeState,
    TimerFd,
    apply_thread_policy,
    config_from_env,
    reset_thread_policy,
    set_busy_poll,
    set_timer_slack_ns,
    unlock_memory,
)

log = logging.getLogger(__name__)

#: select(2) cannot watch descriptors >= FD_SETSIZE.
FD_SETSIZE = 1024
#: the window over which the spin's share of wall time is bounded (RealtimeConfig.max_spin_share).
SPIN_WINDOW_NS = 100_000_000
#: how often the loop collects the compiled release thread's sends (log and counters lag by this much)
RELEASE_DRAIN_NS = 2_000_000


class Reactor:
    """Timers (``call_at``) and socket readiness callbacks, run by one thread."""

    def __init__(self, spin_us: float = 150.0, idle_s: float = 0.05, realtime: RealtimeConfig | None = None) -> None:
        """``realtime`` decides spin and scheduling; without one, ``$LDT_REALTIME`` if set (a preset
        or YAML file), else ``spin_us`` and normal scheduling."""
        if realtime is None:
            realtime = config_from_env(RealtimeConfig(spin_us=spin_us, max_spin_share=1.0))
        self.realtime = realtime
        self.realtime_state = RealtimeState(realtime)
        self.spin_ns = int(realtime.spin_us * 1000)
        self.idle_s = idle_s
        #: (deadline, seq, fn, arg, spin): ``spin`` False for a timer that is not spun for (``call_at``)
        self._timers: list[tuple[int, int, Callable[[Any], None], Any, bool]] = []
        self._seq = itertools.count()
        self._readers: dict[int, Callable[[], None]] = {}
        self._writers: dict[int, Callable[[], None]] = {}
        self._rlist: list[int] = []
        self._wlist: list[int] = []
        self._calls: deque[tuple[Callable[..., None], tuple]] = deque()
        self._idle_hooks: list[Callable[[int], None]] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._readers[self._wake_r.fileno()] = self._drain_wakeups
        self._rebuild()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.late_timers = 0  # spun-for timers fired more than spin_ns after their deadline
        self.spun_ns = 0  # time spent busy-waiting for deadlines, in all
        self.spin_capped = 0  # waits that slept instead of spinning because the spin budget was spent
        self._busy_poll: dict[int, str] = {}
        self._ready = threading.Event()
        #: the compiled release thread while the loop runs with ``release: compiled`` (else None)
        self.releaser: Any = None
        self._release_inflight = 0  # handed to the releaser, not collected yet
        self._release_watch: list[Callable[[], bool]] = []
        self._release_stats: dict[str, Any] = {}
        self._release_state = "off" if realtime.release == "python" else "pending"
        #: the TCP relay hands its one-segment records to the release thread too (``compiled-tcp``,
        #: ``compiled-reader``)
        self.release_tcp = realtime.release in ("compiled-tcp", "compiled-reader")
        #: the compiled TCP reader while the loop runs with ``release: compiled-reader`` (else None)
        self.tcp_reader: Any = None
        self._read_owners: dict[int, Any] = {}
        self._read_tokens = itertools.count(1)
        self._reader_stats: dict[str, Any] = {}
        self._reader_state = "pending" if realtime.release == "compiled-reader" else "off"

    # ------------------------------------------------------------------ registration (reactor thread)

    def call_at(self, deadline_ns: int, fn: Callable[[Any], None], arg: Any = None, spin: bool = True) -> None:
        """``fn(arg)`` at ``deadline_ns``. ``spin=False``: the loop sleeps to the deadline instead of
        busy-waiting its last ``spin_us`` (a timer that tolerates the kernel's wake-up latency; it is
        not counted in ``late_timers``)."""
        heapq.heappush(self._timers, (deadline_ns, next(self._seq), fn, arg, spin))

    def add_reader(self, sock: socket.socket | int, callback: Callable[[], None]) -> None:
        fd = sock if isinstance(sock, int) else sock.fileno()
        if fd >= FD_SETSIZE:
            raise OSError(f"descriptor {fd} exceeds select()'s limit of {FD_SETSIZE}; too many relay sockets")
        self._readers[fd] = callback
        if self.realtime.busy_poll_us and isinstance(sock, socket.socket) and sock.type in (
                socket.SOCK_DGRAM, socket.SOCK_STREAM):
            self._busy_poll[fd] = set_busy_poll(sock, self.realtime.busy_poll_us)
        self._rebuild()

    def remove_reader(self, sock: socket.socket | int) -> None:
        fd = sock if isinstance(sock, int) else sock.fileno()
        if self._readers.pop(fd, None) is not None:
            self._rebuild()

    def add_writer(self, sock: socket.socket | int, callback: Callable[[], None]) -> None:
        fd = sock if isinstance(sock, int) else sock.fileno()
        self._writers[fd] = callback
        self._rebuild()

    def remove_writer(self, sock: socket.socket | int) -> None:
        fd = sock if isinstance(sock, int) else sock.fileno()
        if self._writers.pop(fd, None) is not None:
            self._rebuild()

    def add_idle_hook(self, hook: Callable[[int], None]) -> None:
        """``hook(now_ns)`` runs when the loop has at least ~1 ms to spare (log flushing)."""
        self._idle_hooks.append(hook)

    def pending_timers(self) -> int:
        """Timers, plus datagrams handed to the release thread and not collected yet."""
        return len(self._timers) + self._release_inflight

    # ------------------------------------------------------------------ compiled release (reactor thread)

    def release_at(self, deadline_ns: int, fd: int, address: bytes | None, payload: bytes, owner: Any,
                   item: Any, stream: bool = False) -> None:
        """Have the release thread send ``payload`` on ``fd`` (to ``address``, a packed sockaddr, or
        connected) at ``deadline_ns``; ``owner._released(item, t_out_ns, result)`` runs on this
        thread once it went (result: bytes sent, -errno, or ``SKIPPED``: a stream entry after a short
        write to its socket, not written). Only while ``releaser`` is set."""
        self.releaser.push(deadline_ns, fd, address, payload, owner, item, stream)
        self._release_inflight += 1

    def release_cancel(self, owner: Any) -> list[tuple[Any, int, int]]:
        """Drop ``owner``'s entries not sent yet (its sockets are about to close, or its stream takes
        them back: no send may reach those descriptors afterwards) and return, in send order, its
        entries sent and not collected yet, as ``(item, t_out_ns, result)``, for the owner to account."""
        if self.releaser is None:
            return []
        dropped, sent = self.releaser.cancel(owner)
        self._release_inflight -= dropped + len(sent)
        return sent

    def watch_release(self, check: Callable[[], bool]) -> None:
        """``check()`` runs after each collection while it returns True (a TCP pipe watching its link
        for an outage while the release thread holds bytes of it)."""
        self._release_watch.append(check)

    def collect_released(self, settle: bool = False) -> None:
        """Hand what the release thread sent since the last call to its holders (log, counters); the
        loop does it every RELEASE_DRAIN_NS, a reader of counters first. ``settle`` (the reader of
        counters) first waits for a batch the thread is sending: its datagrams may have reached their
        receiver, who then asks for counters, before the thread recorded them. A no-op without one."""
        if self.releaser is None:
            return
        done = self.releaser.drain(settle=settle)
        if done:
            self._release_inflight -= len(done)
            for owner, item, t_out, result in done:
                owner._released(item, t_out, result)
        if self._release_watch:
            self._release_watch = [check for check in self._release_watch if check()]

    # ------------------------------------------------------------------ compiled TCP reader (reactor thread)

    def read_with(self, sock: socket.socket, owner: Any) -> None:
        """Have the reader thread read ``sock`` from now on; each read, in order, comes back as
        ``owner._read_item(stamp_ns, data, err)`` on this thread (data b"" at EOF, err -errno of a
        failed read; either ends the watch). Only while ``tcp_reader`` is set."""
        token = getattr(owner, "read_token", None)
        if token is None:
            token = next(self._read_tokens)
            owner.read_token = token
            self._read_owners[token] = owner
        self.tcp_reader.add(sock.fileno(), token)

    def read_stop(self, sock: socket.socket) -> None:
        """The reader thread reads ``sock`` no more once this returns (pause); reads it made before
        still come to the owner."""
        if self.tcp_reader is not None and sock.fileno() >= 0:
            self.tcp_reader.remove(sock.fileno())

    def read_forget(self, sock: socket.socket, owner: Any) -> None:
        """``sock`` is about to close: stop reading it and drop whatever it read for ``owner`` and not
        delivered yet (a later socket may get the same descriptor number)."""
        self.read_stop(sock)
        token = getattr(owner, "read_token", None)
        if token is not None:
            self._read_owners.pop(token, None)

    def _collect_reads(self) -> None:
        reader = self.tcp_reader
        if reader is None:
            return
        owners = self._read_owners
        for token, stamp, data, err in reader.drain():
            owner = owners.get(token)
            if owner is not None:
                owner._read_item(stamp, data, err)

    def _start_reader(self, module: Any, prio: int) -> None:
        if self.realtime.release != "compiled-reader":
            return
        # one above the release thread: a read stamps the ingress time, so it must not wait for a send
        reader = module.Reader(fifo_priority=min(prio + 1, 99) if prio else 0, cpus=list(self.realtime.cpus))
        reader.start()
        self.tcp_reader = reader
        self._readers[reader.fileno()] = self._collect_reads
        self._rebuild()
        self._reader_state = "on"

    def _start_releaser(self) -> None:
        if self.realtime.release == "python":
            return
        module = releaser_module()
        if module is None:
            self._release_state = f"refused: {UNAVAILABLE}"
            if self._reader_state == "pending":
                self._reader_state = f"refused: {UNAVAILABLE}"
            log.warning("realtime: compiled release not in effect (%s); Python timers instead", UNAVAILABLE)
            return
        cfg = self.realtime
        # one priority above the reactor, so a due send preempts the reading it shares a core with
        prio = min(cfg.sched_fifo_priority + 1, 99) if cfg.sched_fifo_priority else 0
        releaser = module.Releaser(spin_ns=int(cfg.spin_us * 1000), max_spin_share=cfg.max_spin_share,
                                   fifo_priority=prio, cpus=list(cfg.cpus))
        releaser.start()
        self.releaser = releaser
        self._release_state = "on"
        self._start_reader(module, prio)

    def _stop_reader(self) -> None:
        reader = self.tcp_reader
        if reader is None:
            return
        reader.stop()
        self._readers.pop(reader.fileno(), None)
        self._rebuild()
        self._reader_stats = reader.stats()
        self.tcp_reader = None
        self._read_owners.clear()

    def _stop_releaser(self) -> None:
        self._stop_reader()
        releaser = self.releaser
        if releaser is None:
            return
        releaser.stop()
        self.collect_released()  # what it sent before it stopped; the rest is dropped, as timers are
        self._release_stats = releaser.stats()
        self.releaser = None
        self._release_inflight = 0
        self._release_watch = []

    def timing_info(self) -> dict[str, Any]:
        """How this loop was timed: the config, each mechanism's outcome, late and spin-capped waits."""
        state = self.realtime_state.as_dict()
        if self.realtime.busy_poll_us:
            outcomes = set(self._busy_poll.values())
            refused = sorted(o for o in outcomes if o != "on")
            state["mechanisms"]["busy_poll"] = refused[0] if refused else ("on" if outcomes else "pending")
        state["mechanisms"]["compiled_release"] = self._release_state
        if self.realtime.release == "compiled-reader":
            state["mechanisms"]["compiled_reader"] = self._reader_state
        state["in_effect"] = [k for k, v in state["mechanisms"].items() if v == "on"]
        stats = self.releaser.stats() if self.releaser is not None else self._release_stats
        state["release"] = "compiled" if stats else "python"
        state["release_tcp"] = bool(stats) and self.release_tcp
        reader = self.tcp_reader.stats() if self.tcp_reader is not None else self._reader_stats
        state["tcp_reader"] = "compiled" if reader else "python"
        #: the path that ran, per transport: the ``release`` column of ``link_timing``
        state["release_path"] = {"udp": state["release"],
                                 "tcp": ("compiled-reader" if reader else "compiled-tcp" if state["release_tcp"]
                                         else "python")}
        if stats:
            state["release_thread"] = stats
        if reader:
            state["reader_thread"] = reader
        state["late_timers"] = self.late_timers + int(stats.get("late", 0))
        state["spin_capped"] = self.spin_capped + int(stats.get("spin_capped", 0))
        state["spun_ms"] = round(self.spun_ns / 1e6, 3)  # the loop's own busy-waits (not the release thread's)
        return state

    def _rebuild(self) -> None:
        self._rlist = list(self._readers)
        self._wlist = list(self._writers)

    # ------------------------------------------------------------------ cross-thread

    def call_soon_threadsafe(self, fn: Callable[..., None], *args: Any) -> None:
        self._calls.append((fn, args))
        try:
            self._wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass

    def run_sync(self, fn: Callable[..., Any], *args: Any, timeout: float = 10.0) -> Any:
        """Run ``fn`` on the reactor thread and return its result (or raise its exception)."""
        if threading.current_thread() is self._thread or self._thread is None:
            return fn(*args)
        done = threading.Event()
        box: dict[str, Any] = {}

        def call() -> None:
            try:
                box["value"] = fn(*args)
            except BaseException as exc:  # handed back to the caller's thread
                box["error"] = exc
            finally:
                done.set()

        self.call_soon_threadsafe(call)
        if not done.wait(timeout):
            raise TimeoutError("reactor did not answer")
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def _drain_wakeups(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    # ------------------------------------------------------------------ running

    def start(self, name: str = "ldt-reactor", ready_timeout: float = 10.0) -> None:
        """Run on a new thread; returns once its timing policy is in place (mlockall alone can
        take 0.2 s, and packets that arrive meanwhile would wait for it)."""
        self._thread = threading.Thread(target=self._run_guarded, name=name, daemon=True)
        self._thread.start()
        self._ready.wait(ready_timeout)

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as exc:
            self._error = exc
            log.exception("reactor stopped by an error")

    @property
    def error(self) -> BaseException | None:
        return self._error

    def stop(self) -> None:
        """Ask the loop to end; joins the thread if there is one. Safe to call twice."""
        self._stop = True
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def close(self) -> None:
        self.stop()
        for s in (self._wake_r, self._wake_w):
            try:
                s.close()
            except OSError:
                pass

    def run(self) -> None:
        """Run until ``stop``; the caller's thread becomes the reactor thread."""
        if self._thread is None:
            self._thread = threading.current_thread()
        set_timer_slack_ns(1)
        try:
            affinity = os.sched_getaffinity(0)
        except OSError:
            affinity = None
        try:
            self.realtime_state = apply_thread_policy(self.realtime)
            self._start_releaser()
        finally:
            self._ready.set()
        if self.realtime_state.mechanisms and self.realtime != RealtimeConfig(spin_us=self.realtime.spin_us,
                                                                             max_spin_share=1.0):
            log.info("reactor timing: in effect %s", self.realtime_state.summary())
        timerfd = None
        if self.realtime_state.mechanisms.get("timerfd") == "on":
            timerfd = TimerFd()

            def expired() -> None:
                timerfd.drain()
                self._armed = 0  # the next wait arms it again, even for the same time

            self._readers[timerfd.fileno()] = expired
            self._rebuild()
        try:
            self._loop(timerfd)
        finally:
            self._stop_releaser()
            if timerfd is not None:
                self._readers.pop(timerfd.fileno(), None)
                self._rebuild()
                timerfd.close()
            if self.realtime_state.mechanisms.get("sched_fifo") == "on":
                reset_thread_policy()
            if self.realtime_state.mechanisms.get("mlockall") == "on":
                unlock_memory()
            if self.realtime_state.mechanisms.get("gc_freeze") == "on":
                gc.unfreeze()
            if affinity is not None and self.realtime_state.mechanisms.get("cpu_affinity") == "on":
                try:
                    os.sched_setaffinity(0, affinity)
                except OSError:
                    pass

    def _loop(self, timerfd: TimerFd | None) -> None:
        timers = self._timers
        calls = self._calls
        now_ns = time.time_ns
        spin_ns = self.spin_ns
        heappop = heapq.heappop
        idle_after = now_ns()
        # the spin's budget: at most max_spin_share of each SPIN_WINDOW_NS is spent busy-waiting
        spin_budget = int(self.realtime.max_spin_share * SPIN_WINDOW_NS)
        window_end = idle_after + SPIN_WINDOW_NS
        spun = 0
        self._armed = 0
        next_collect = 0
        while not self._stop:
            while calls:
                fn, args = calls.popleft()
                fn(*args)
            now = now_ns()
            if timers and timers[0][0] <= now:
                # Fire everything due; the clock is re-read so that a long batch does not fire early.
                while timers and timers[0][0] <= now:
                    deadline, _, fn, arg, spin = heappop(timers)
                    if spin and now - deadline > spin_ns:
                        self.late_timers += 1
                    fn(arg)
                    if not timers or timers[0][0] > now:
                        now = now_ns()
            if self._release_inflight and now >= next_collect:
                self.collect_released()
                next_collect = now + RELEASE_DRAIN_NS
            if now >= window_end:
                window_end = now + SPIN_WINDOW_NS
                spun = 0
            if timers:
                wait_ns = timers[0][0] - now
            else:
                wait_ns = int(self.idle_s * 1e9)
            if wait_ns > 1_000_000 and self._idle_hooks and now >= idle_after:
                for hook in self._idle_hooks:
                    hook(now)
                idle_after = now + 100_000_000
                continue
            lead = spin_ns if not timers or timers[0][4] else 0  # a timer armed with spin=False: none
            if spun >= spin_budget and lead:
                lead = 0  # spin budget spent: sleep to the deadline itself
                self.spin_capped += 1
            timeout: float | None
            if wait_ns > lead:
                if timerfd is not None and timers:
                    wake = timers[0][0] - lead
                    if wake != self._armed:
                        timerfd.arm(wake)
                        self._armed = wake
                    # the timerfd wakes the select; the timeout is only a backstop
                    timeout = (wait_ns - lead) / 1e9 + 0.002
                else:
                    timeout = (wait_ns - lead) / 1e9
            else:
                timeout = 0.0
            if self._release_inflight:  # wake to collect the release thread's sends; never a spin
                collect_s = max(next_collect - now, 0) / 1e9
                if timeout is None or timeout > collect_s:
                    timeout = collect_s
            try:
                readable, writable, _ = select.select(self._rlist, self._wlist, [], timeout)
            except (ValueError, OSError):
                # a descriptor was closed under us; rebuild from what is still registered
                self._prune()
                continue
            for fd in readable:
                cb = self._readers.get(fd)
                if cb is not None:
                    cb()
            for fd in writable:
                cb = self._writers.get(fd)
                if cb is not None:
                    cb()
            if not readable and not writable and lead and timers:
                deadline = timers[0][0]
                t0 = now_ns()
                if deadline - t0 <= lead:
                    t = t0
                    while t < deadline:
                        t = now_ns()
                    spun += t - t0
                    self.spun_ns += t - t0

    def _prune(self) -> None:
        for table in (self._readers, self._writers):
            for fd in list(table):
                try:
                    os.fstat(fd)
                except OSError:
                    del table[fd]
        self._rebuild()
