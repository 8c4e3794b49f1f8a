"""cav_node.Radio's connect attempts: a short first timeout from the link's round trip, doubled after
each failure up to the old 1 s, reset once a session opened; the stop stays bounded. On a stand-in
opener (no zenoh session), so nothing here waits on a real link."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from testbed.nodes.cav_node import CONNECT_MAX_MS, Radio, connect_first_ms, connect_timeouts_ms
from tests.waiting import wait_until

DEADLINE_S = 10.0


class _Session:
    def close(self) -> None:
        pass


class _Opener:
    """Fails the first ``fail`` opens (a lost handshake datagram: zenoh gives up at the timeout), then
    opens; records each attempt's timeout. ``hold``: an open blocks until released (a slow handshake)."""

    def __init__(self, fail: int = 0, hold: threading.Event | None = None) -> None:
        self.fail, self.hold = fail, hold
        self.timeouts: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, endpoint: str, timeout_ms: int, lowlatency: bool) -> _Session:
        with self.lock:
            self.timeouts.append(timeout_ms)
            n = len(self.timeouts)
        if self.hold is not None:
            self.hold.wait(DEADLINE_S)
        if n <= self.fail:
            raise zenoh.ZError("open failed: timeout")
        return _Session()

    def seen(self) -> list[int]:
        with self.lock:
            return list(self.timeouts)


def test_the_first_timeout_is_a_few_round_trips_of_the_link_and_doubles_up_to_one_second():
    wifi = connect_first_ms(6.077 + 6.077)  # the Wi-Fi profile's base delays
    assert wifi < 250  # a lost InitSyn costs this, not the 1 s it cost before
    assert connect_first_ms(1.0) >= 100  # a floor for the session open's own CPU on a loaded host
    assert connect_first_ms(38.0) > 4 * 38.0  # cellular: TCP, TLS and zenoh's handshake still fit
    assert connect_first_ms(1e6) == CONNECT_MAX_MS
    assert connect_timeouts_ms(150) == [150, 300, 600, CONNECT_MAX_MS]
    assert connect_timeouts_ms(CONNECT_MAX_MS) == [CONNECT_MAX_MS]


def test_a_lost_handshake_costs_one_short_retry_and_the_schedule_resets_after_an_open():
    """Before, every attempt waited ``timeout_ms=1000``: one lost handshake datagram at the range
    entry cost the Wi-Fi radio 1 s of CP. Now the retry follows a short first attempt."""
    opener = _Opener(fail=2)
    events: list[tuple[bool, int]] = []
    radio = Radio("cav-1.wifi", "udp/127.0.0.1:1", logging.getLogger("t"), connect_first_ms=170, opener=opener,
                  on_event=lambda up, gen: events.append((up, gen)))
    try:
        radio.want(True)
        assert radio.wait_open(DEADLINE_S) is not None
        assert opener.seen() == [170, 340, 680]  # two failures, then the third attempt opened
        assert list(radio.attempts) == opener.seen() and radio.why_down == ""
        radio.want(False)
        wait_until(lambda: radio.session is None, DEADLINE_S, "the radio to let go of its session")
        opener.fail = 4  # the next session: one more lost handshake
        radio.want(True)
        assert radio.wait_open(DEADLINE_S) is not None
        assert opener.seen()[3:] == [170, 340]  # from the first timeout again, not from 680
        assert [e for e in events if e[0]] == [(True, 1), (True, 2)]
    finally:
        assert radio.close(timeout_s=DEADLINE_S) == []


def test_the_stop_during_a_connect_attempt_stays_bounded_and_closes_the_late_session():
    hold = threading.Event()
    opener = _Opener(hold=hold)
    radio = Radio("cav-1.mmwave", "tcp/127.0.0.1:1", logging.getLogger("t"), connect_first_ms=100, opener=opener)
    radio.want(True)
    wait_until(lambda: opener.seen() == [100], DEADLINE_S, "the first connect attempt to start")
    radio.begin_stop()
    assert radio.unfinished(time.monotonic() + 0.05) == ["radio-cav-1.mmwave"]  # still inside its open
    hold.set()  # the open returns (at most its timeout): the radio closes that session and ends
    assert radio.unfinished(time.monotonic() + DEADLINE_S) == []
    assert radio.session is None and opener.seen() == [100]  # no attempt after the stop
