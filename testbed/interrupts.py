"""Stop requests (Ctrl-C, SIGTERM) as KeyboardInterrupt while a long job owns processes.

A job that starts processes (``ldt run``'s nodes, a sweep's or a matrix's workers) must stop
them on any stop request, so it turns SIGINT and SIGTERM into KeyboardInterrupt for as long as
it runs and puts the previous handlers back afterwards. Installing SIGINT's handler explicitly
also matters when the process was started with SIGINT ignored (a shell script's background
job): Python then installs none, and the job would sit through Ctrl-C.

The stop itself must not be cut short: a second Ctrl-C that unwound the stop half way left
``run.json`` at ``running`` and the nodes unreaped. ``once=True`` raises on the first request
only and records the later ones; ``defer()`` records every request from then on (a job calls
it before its cleanup, so that a request arriving during the cleanup is kept for afterwards,
not raised inside it). ``received`` lists every request, raised or recorded.

A request must never be lost. Python runs a signal's handler at the main thread's next bytecode
boundary, which can be inside a weakref callback or a finalizer that the garbage collector runs;
an exception raised there is "unraisable": printed as "Exception ignored in ..." and dropped. With
``once`` that swallowed the first Ctrl-C and recorded every later one, so the job never stopped
(seen in CI: a Ctrl-C inside importlib's module-lock callback). While installed, a
``sys.unraisablehook`` catches the dropped request, re-arms, and delivers it again from a thread,
so that it lands in the job's own code.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from types import TracebackType

__all__ = ["raise_interrupt", "StopSignals", "PARENT_PID_ENV"]

#: set by a program that starts ``ldt run`` as its child (the experiment's networked tests, on a Ray
#: worker too) to its own pid: the run then ends with it (SIGTERM: its nodes are stopped, its folder
#: kept), even when it is SIGKILLed (``testbed.nodes.runtime.die_with_parent``)
PARENT_PID_ENV = "LDT_PARENT_PID"

#: how long after Python dropped a stop request it is sent again (``StopSignals._unraisable``)
REDELIVER_S = 0.01


def raise_interrupt(signum, frame) -> None:  # noqa: ANN001
    """A signal handler: the signal unwinds the main thread like Ctrl-C."""
    raise KeyboardInterrupt(f"signal {signum}")


class StopSignals:
    """``signums`` raise KeyboardInterrupt between ``install()`` and ``restore()`` (or inside a
    ``with`` block); a no-op off the main thread, where Python cannot set handlers.

    ``once``: after the first KeyboardInterrupt, later requests are only recorded (``received``),
    so the stop that the first one started runs to its end."""

    def __init__(self, *signums: int, once: bool = False) -> None:
        self.signums = signums
        self.once = once
        self.deferring = False
        self.received: list[int] = []
        self._old: dict[int, object] = {}
        self._old_unraisable = None
        self._lost: list[int] = []  # requests raised where Python dropped them (delivered again)
        self._in_hook = False

    def _handle(self, signum: int, frame) -> None:  # noqa: ANN001
        self.received.append(signum)
        if self.deferring or self._in_hook:  # in the hook a raise is dropped too; it delivers again
            return
        if self.once:
            self.deferring = True  # set before the raise: no later request can unwind the stop
        exc = KeyboardInterrupt(f"signal {signum}")
        exc.stop_signals = self  # type: ignore[attr-defined]  # ours: _unraisable knows it
        raise exc

    def _unraisable(self, unraisable) -> None:  # noqa: ANN001 - sys.UnraisableHookArgs
        exc = unraisable.exc_value
        if not (isinstance(exc, KeyboardInterrupt) and getattr(exc, "stop_signals", None) is self):
            (self._old_unraisable or sys.__unraisablehook__)(unraisable)
            return
        self._in_hook = True
        try:
            signum = int(str(exc).rsplit(" ", 1)[-1])
            self._lost.append(signum)
            del self.received[-1:]  # counted again when it lands
            if self.once:
                self.deferring = False  # it stopped nothing: the next request must raise
            # sent a moment later, from a thread: by then the collector's callbacks (and this hook) have
            # most likely returned; one that lands in another callback comes back here again
            again = threading.Timer(REDELIVER_S, os.kill, (os.getpid(), signum))
            again.daemon = True
            again.start()
        finally:
            self._in_hook = False

    def install(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in self.signums:
                self._old[s] = signal.signal(s, self._handle)
            self._old_unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable
        return self

    def defer(self) -> None:
        """From now on a stop request is recorded in ``received``, not raised."""
        self.deferring = True

    def restore(self) -> None:
        for s, old in self._old.items():
            if old is not None:  # None: a handler not set from Python, left as it is
                signal.signal(s, old)
        self._old.clear()
        if self._old_unraisable is not None:
            sys.unraisablehook, self._old_unraisable = self._old_unraisable, None

    def __enter__(self) -> StopSignals:
        return self.install()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.restore()
