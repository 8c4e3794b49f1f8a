"""Stop requests as KeyboardInterrupt while a job runs, the previous handlers back afterwards."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import weakref

import pytest

from testbed.interrupts import StopSignals


def test_a_stop_signal_unwinds_the_block_and_the_old_handler_comes_back():
    before = signal.signal(signal.SIGUSR2, signal.SIG_IGN)  # like SIGINT in a script's background job
    try:
        with pytest.raises(KeyboardInterrupt):
            with StopSignals(signal.SIGUSR2):
                os.kill(os.getpid(), signal.SIGUSR2)
                for _ in range(1000):  # the handler runs between bytecodes
                    pass
        assert signal.getsignal(signal.SIGUSR2) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGUSR2, before)


def test_off_the_main_thread_it_changes_nothing():
    seen = []

    def job() -> None:
        with StopSignals(signal.SIGTERM):
            seen.append(signal.getsignal(signal.SIGTERM))

    before = signal.getsignal(signal.SIGTERM)
    t = threading.Thread(target=job)
    t.start()
    t.join()
    assert seen == [before] and signal.getsignal(signal.SIGTERM) == before


def _signal_self(signum: int) -> None:
    os.kill(os.getpid(), signum)
    for _ in range(1000):  # the handler runs between bytecodes
        pass


def test_once_a_second_request_during_the_stop_is_recorded_not_raised():
    before = signal.getsignal(signal.SIGUSR2)
    stops = StopSignals(signal.SIGUSR2, once=True).install()
    cleaned = []
    try:
        try:
            _signal_self(signal.SIGUSR2)
        except KeyboardInterrupt:
            _signal_self(signal.SIGUSR2)  # the second Ctrl-C, while stopping: no exception here
            _signal_self(signal.SIGUSR2)
            cleaned.append(True)
    finally:
        stops.restore()
    assert cleaned == [True] and stops.received == [signal.SIGUSR2] * 3
    assert signal.getsignal(signal.SIGUSR2) == before


def test_defer_keeps_a_request_for_after_the_cleanup():
    stops = StopSignals(signal.SIGUSR2).install()
    try:
        stops.defer()
        _signal_self(signal.SIGUSR2)  # during the cleanup of a run that completed
        assert stops.received == [signal.SIGUSR2]
    finally:
        stops.restore()


def test_a_request_python_drops_inside_a_weakref_callback_is_delivered_again():
    """CI saw a Ctrl-C land inside importlib's module-lock weakref callback: Python printed "Exception
    ignored in ..." and dropped the KeyboardInterrupt, and with ``once`` every later Ctrl-C was only
    recorded. Now the dropped request is delivered again and unwinds the job's own code."""
    class Thing:
        pass

    def callback(ref) -> None:  # noqa: ANN001 - the collector calls it; the handler runs inside it
        _signal_self(signal.SIGUSR2)

    before, hook_before = signal.getsignal(signal.SIGUSR2), sys.unraisablehook
    stops = StopSignals(signal.SIGUSR2, once=True).install()
    where = []
    try:
        thing = Thing()
        ref = weakref.ref(thing, callback)
        try:
            del thing  # the callback runs now, and the request raised in it is dropped by Python
            where.append("after the callback")
            end = time.monotonic() + 5.0
            while time.monotonic() < end:  # the request, delivered again, lands here
                time.sleep(0.001)
            where.append("never stopped")
        except KeyboardInterrupt:
            where.append("stopped")
    finally:
        stops.restore()
    assert ref() is None and where == ["after the callback", "stopped"], where
    assert stops.received == [signal.SIGUSR2] and stops._lost == [signal.SIGUSR2]
    assert signal.getsignal(signal.SIGUSR2) == before and sys.unraisablehook is hook_before
