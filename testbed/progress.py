"""How long jobs and tables show themselves: ``output_console`` for every rich table a command
prints, and one progress display for every job that runs longer than a few seconds (``ldt link bench``,
``ldt agents bench``, ``ldt twin record``): done/total, time elapsed and an estimate of the time left.

On a terminal it is a rich bar on stderr (stdout stays the command's result: a table or JSON).
Anywhere else (a pipe, a CI log, a file) a bar would print nothing until the end, so there is a
plain line on stderr instead: one when the job starts, one every ``every_s`` seconds while it runs
(from a timer thread, so a long step that advances nothing still shows that the job is alive) and
one at the end. Both ways say the same three things.

The estimate is linear in the units done: ``elapsed * (total - done) / done``. A caller whose steps
differ in length weighs them (``total`` in expected seconds, ``advance(weight)``), so the estimate
is good from the first step on.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import TextIO

#: The width of a table when stdout is not a terminal (and $COLUMNS is unset): wide enough for every
#: table's headers whole (rich would squeeze them into 80 columns: ``directi…``), narrow enough that a
#: long value still wraps inside its cell.
PIPE_WIDTH = 240


def output_console(file: TextIO | None = None):
    """A rich Console for a command's tables: on a terminal its width, elsewhere $COLUMNS or ``PIPE_WIDTH``,
    so ``ldt ... | less`` or ``> out.txt`` shows ``direction``, not ``directi…``."""
    import os

    from rich.console import Console

    stream = file if file is not None else sys.stdout
    tty = stream.isatty() if hasattr(stream, "isatty") else False
    columns = os.environ.get("COLUMNS", "")
    return Console(file=stream, width=None if tty else (int(columns) if columns.isdigit() else PIPE_WIDTH))


def format_duration(seconds: float) -> str:
    """``75.2`` -> ``'1:15'``, ``3725`` -> ``'1:02:05'``: what a reader compares at a glance."""
    s = max(0, int(round(seconds)))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def remaining_s(elapsed_s: float, done: float, total: float) -> float | None:
    """The linear estimate of the time left; None before anything is done (no rate yet)."""
    if done <= 0 or total <= 0:
        return None
    return max(0.0, elapsed_s * (total - done) / done)


def status_line(description: str, done: float, total: float, elapsed_s: float, unit: str = "",
                count: bool = True) -> str:
    """``'link bench: loss: 3/6 checks (50 %), 1:10 elapsed, about 1:10 left'``; without ``count``
    (units that mean nothing to a reader, such as weights) ``'link bench: loss: 50 %, ...'``."""
    left = remaining_s(elapsed_s, done, total)
    share = f"{100.0 * min(done, total) / total:.0f} %" if total > 0 else ""
    shown = (f"{_num(done)}/{_num(total)}" + (f" {unit}" if unit else "") + (f" ({share})" if share else "")
             if count else share)
    estimate = "estimate after the first step" if left is None else f"about {format_duration(left)} left"
    return f"{description}: {shown}, {format_duration(elapsed_s)} elapsed, {estimate}"


def _num(x: float) -> str:
    return f"{x:.0f}" if float(x).is_integer() or abs(x) >= 10 else f"{x:.1f}"


class JobProgress:
    """A context manager: ``with JobProgress("link bench", total=6, unit="checks") as p: ... p.advance()``.

    ``enabled=False`` shows nothing (``--json`` output, tests). ``tty`` defaults to whether ``stream``
    is a terminal; ``clock`` and ``ticker=False`` let a test drive the plain lines by hand (``tick()``).
    ``first_line=False``: no plain line at the start, the first comes with the first ``advance`` or
    tick, and a job that fails before it writes nothing at all, so that a bad input found while the
    job reads it (a missing log) is still the one line of its error.
    """

    def __init__(self, description: str, total: float, *, unit: str = "", stream: TextIO | None = None,
                 enabled: bool = True, every_s: float = 10.0, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic, ticker: bool = True,
                 prefix: str = "ldt: ", count: bool = True, step: str = "", first_line: bool = True) -> None:
        self.description = description
        self.total = float(total)
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.every_s = every_s
        self.tty = (self.stream.isatty() if hasattr(self.stream, "isatty") else False) if tty is None else tty
        self.clock = clock
        self.prefix = prefix
        self.count = count  # show done/total (False: only the share, for weighted steps)
        self.done = 0.0
        self.step = step  # what runs now, shown after the description (the first line names the first)
        self._ticker = ticker
        self._started = clock()
        self._last_line = self._started
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bar = None
        self._task = None
        self._closed = False
        self._first_line = first_line
        self._running = False  # an update before start() (a subclass setting its step) writes nothing
        self._wrote = False  # a plain line is out: a failure then says "stopped"

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> JobProgress:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close(finished=exc[0] is None)

    def start(self) -> None:
        self._started = self._last_line = self.clock()
        self._running = True
        if not self.enabled:
            return
        if self.tty:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            count = (MofNCompleteColumn() if self.count and self.total.is_integer()
                     else TextColumn("{task.percentage:>3.0f} %"))
            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), count, TimeElapsedColumn(),
                                 TextColumn("left"), TimeRemainingColumn(),
                                 console=Console(file=self.stream), transient=True)
            self._bar.start()
            self._task = self._bar.add_task(self._label(), total=self.total)
            return
        if self._first_line:
            self._write(self.line(), status=True)
        if self._ticker and self.every_s > 0:
            self._thread = threading.Thread(target=self._run_ticker, name="ldt-progress", daemon=True)
            self._thread.start()

    def close(self, finished: bool = True) -> None:
        """Stop the display and write the last line; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        elif not finished and not self._wrote:
            return
        elapsed = self.clock() - self._started
        end = "done" if finished else "stopped"
        shown = (f"{_num(self.done)}/{_num(self.total)}" + (f" {self.unit}" if self.unit else "") if self.count
                 else f"{100.0 * self.done / self.total if self.total else 0:.0f} %")
        self._write(f"{self.description}: {end}, {shown} in {format_duration(elapsed)}")

    # ------------------------------------------------------------------ progress
    def advance(self, amount: float = 1.0, step: str | None = None) -> None:
        """``amount`` more units done; ``step`` names what runs next."""
        self.update(self.done + amount, step)

    def update(self, done: float | None = None, step: str | None = None) -> None:
        with self._lock:
            if done is not None:
                self.done = min(float(done), self.total)
            if step is not None:
                self.step = step
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, description=self._label())
        elif (self.enabled and not self.tty and not self._first_line and self._running and not self._wrote
              and done is not None):
            self._write(self.line(), status=True)  # first_line=False: the first line comes with the first step

    def note(self, text: str) -> None:
        """A line above the bar (or among the plain lines). A note does not stand in for the status
        line: a job that notes every row still shows its share and estimate every ``every_s``."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.console.print(text, markup=False, highlight=False)
        else:
            self._write(text)

    def line(self) -> str:
        """The plain status line as of now."""
        with self._lock:
            done, label = self.done, self._label()
        return status_line(label, done, self.total, self.clock() - self._started, self.unit, self.count)

    def tick(self) -> bool:
        """Write the plain line if ``every_s`` passed since the last one (what the timer thread calls)."""
        if not self.enabled or self.tty or self.clock() - self._last_line < self.every_s:
            return False
        self._write(self.line(), status=True)
        return True

    def _label(self) -> str:
        return f"{self.description}: {self.step}" if self.step else self.description

    def _run_ticker(self) -> None:
        while not self._stop.wait(min(1.0, self.every_s)):
            self.tick()

    def _write(self, text: str, status: bool = False) -> None:
        self._wrote = True
        if status:
            self._last_line = self.clock()
        try:
            self.stream.write(f"{self.prefix}{text}\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken stderr must not end the job
            pass
