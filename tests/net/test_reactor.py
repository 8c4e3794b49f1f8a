"""The reactor with each timing option: timers fire in deadline order, the loop stops, refusals degrade."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time

import pytest

from testbed.net import realtime
from testbed.net.reactor import Reactor
from testbed.net.realtime import PRESETS, RealtimeConfig

CONFIGS = {
    "default": None,
    "timerfd": RealtimeConfig(timerfd=True),
    # memory lock is process-wide: the test process keeps it off (realtime tests cover mlockall)
    "rt": dataclasses.replace(PRESETS["rt"], lock_memory=False),
    # a 10 ms lead spends the 0.1 ms budget on the first wait; every later wait must sleep instead
    "no spin budget": RealtimeConfig(spin_us=10_000, max_spin_share=0.001),
}


def run_until(reactor: Reactor, done: threading.Event) -> None:
    """Start the loop, wait for ``done`` (set by its last timer), stop it: it must have raised nothing."""
    reactor.start()
    try:
        assert done.wait(10.0), "timers never fired"
    finally:
        reactor.stop()
    assert reactor.error is None


@pytest.mark.parametrize("name", CONFIGS)
def test_timers_fire_in_deadline_order_and_the_loop_stops(name):
    reactor = Reactor(realtime=CONFIGS[name])
    fired: list[int] = []
    done = threading.Event()
    t0 = time.time_ns() + 30_000_000
    # pushed out of order, two with the same deadline (kept in insertion order)
    deadlines = [t0 + k * 300_000 for k in (5, 1, 3, 0, 4, 2, 2)]
    for i, d in enumerate(deadlines):
        reactor.call_at(d, lambda arg: fired.append(arg), (d, i))
    reactor.call_at(t0 + 3_000_000, lambda _: done.set())
    run_until(reactor, done)
    assert not reactor._thread.is_alive()
    assert fired == sorted(fired)
    assert len(fired) == len(deadlines)
    info = reactor.timing_info()
    assert set(info["mechanisms"]) >= {"sched_fifo", "timerfd", "mlockall", "cpu_affinity", "busy_poll", "gc_freeze"}
    import gc

    assert gc.get_freeze_count() == 0  # undone when the reactor ended
    if name == "no spin budget":
        assert info["spin_capped"] > 0


def test_readers_still_served_with_timerfd_and_busy_poll():
    reactor = Reactor(realtime=RealtimeConfig(timerfd=True, busy_poll_us=10))
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.setblocking(False)
    got = threading.Event()

    def on_udp() -> None:
        udp.recv(100)
        got.set()

    reactor.add_reader(udp, on_udp)
    reactor.start()
    try:
        a.send(b"wake")  # an unrelated socket, not read by the reactor
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender.sendto(b"x", udp.getsockname())
        sender.close()
        assert got.wait(5.0)
        assert reactor.run_sync(lambda: 42) == 42
    finally:
        reactor.stop()
        for s in (a, b, udp):
            s.close()
    assert reactor.timing_info()["mechanisms"]["busy_poll"] in ("on", "refused: EPERM")


def test_a_reactor_whose_fifo_is_refused_still_runs(monkeypatch):
    def eperm(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime, "set_fifo", eperm)
    reactor = Reactor(realtime=RealtimeConfig(sched_fifo_priority=50))
    done = threading.Event()
    reactor.call_at(time.time_ns() + 1_000_000, lambda _: done.set())
    reactor.start()
    try:
        assert done.wait(5.0)
    finally:
        reactor.stop()
    assert reactor.timing_info()["mechanisms"]["sched_fifo"] == "refused: EPERM"
    assert not reactor._thread.is_alive()


def test_a_refused_busy_poll_is_recorded_and_the_socket_still_read():
    class NoBusyPoll(socket.socket):
        def setsockopt(self, level, option, value, *rest):
            if option == realtime.SO_BUSY_POLL:
                raise PermissionError(1, "Operation not permitted")
            return super().setsockopt(level, option, value, *rest)

    reactor = Reactor(realtime=RealtimeConfig(busy_poll_us=50))
    sock = NoBusyPoll(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    got = threading.Event()
    reactor.add_reader(sock, lambda: (sock.recv(10), got.set()))
    reactor.start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            sender.sendto(b"x", sock.getsockname())
        assert got.wait(5.0)
    finally:
        reactor.stop()
        sock.close()
    assert reactor.timing_info()["mechanisms"]["busy_poll"] == "refused: EPERM"


def _spun_after(spin: bool, timers: int = 5) -> int:
    """The loop's busy-wait (ns) over ``timers`` timers 20 ms apart, each armed with ``spin``, a 5 ms lead."""
    reactor = Reactor(realtime=RealtimeConfig(spin_us=5_000, max_spin_share=1.0))
    done = threading.Event()
    t0 = time.time_ns() + 20_000_000
    for k in range(timers):
        reactor.call_at(t0 + k * 20_000_000, lambda _: None, spin=spin)
    reactor.call_at(t0 + timers * 20_000_000, lambda _: done.set(), spin=spin)
    run_until(reactor, done)
    assert reactor.timing_info()["spun_ms"] == round(reactor.spun_ns / 1e6, 3)
    return reactor.spun_ns


def test_a_timer_armed_without_spin_is_slept_to_not_spun_for():
    # the bulk TCP flush's timers (tcp_relay.BULK_SEGMENTS): under SCHED_FIFO their spin took a core
    # from the download's own endpoints
    assert _spun_after(spin=False) == 0
    assert _spun_after(spin=True) > 0  # a 5 ms lead: at least one of the 6 waits ends in a spin
