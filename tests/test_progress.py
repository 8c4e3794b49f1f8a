"""testbed.progress: the one progress display of long jobs (plain lines when not a terminal)."""

from __future__ import annotations

import io

from testbed.progress import JobProgress, format_duration, remaining_s, status_line


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_estimate_is_linear_in_the_units_done() -> None:
    assert remaining_s(30.0, 1, 4) == 90.0
    assert remaining_s(30.0, 0, 4) is None  # no rate yet
    assert remaining_s(30.0, 4, 4) == 0.0
    assert format_duration(75.2) == "1:15"
    assert format_duration(3725) == "1:02:05"
    assert status_line("link bench", 3, 6, 70.0, "checks") == \
        "link bench: 3/6 checks (50 %), 1:10 elapsed, about 1:10 left"
    assert status_line("link bench: loss", 30.0, 120.0, 10.0, count=False) == \
        "link bench: loss: 25 %, 0:10 elapsed, about 0:30 left"  # weights in expected seconds: a share only


def test_plain_lines_on_a_pipe_every_period_with_the_estimate() -> None:
    clock, out = Clock(), io.StringIO()
    with JobProgress("agents bench", total=10, unit="steps", stream=out, every_s=10.0, clock=clock,
                     ticker=False) as p:
        assert out.getvalue() == "ldt: agents bench: 0/10 steps (0 %), 0:00 elapsed, estimate after the first step\n"
        clock.t += 5
        p.advance(2, step="d3rlpy")
        assert not p.tick()  # 5 s since the last line: not yet
        clock.t += 5
        assert p.tick()
        clock.t += 10
        p.advance(3)
        assert p.tick()
    lines = out.getvalue().splitlines()
    assert lines[1] == "ldt: agents bench: d3rlpy: 2/10 steps (20 %), 0:10 elapsed, about 0:40 left"
    assert lines[2] == "ldt: agents bench: d3rlpy: 5/10 steps (50 %), 0:20 elapsed, about 0:20 left"
    assert lines[3] == "ldt: agents bench: done, 5/10 steps in 0:20"


def test_a_failed_job_says_stopped_and_disabled_shows_nothing() -> None:
    out = io.StringIO()
    try:
        with JobProgress("twin record", total=3, stream=out, ticker=False, clock=Clock()):
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert out.getvalue().splitlines()[-1] == "ldt: twin record: stopped, 0/3 in 0:00"
    quiet = io.StringIO()
    with JobProgress("x", total=1, stream=quiet, enabled=False) as p:
        p.advance()
        p.note("hello")
    assert quiet.getvalue() == ""


def test_the_timer_thread_writes_while_a_step_advances_nothing() -> None:
    import threading

    out = io.StringIO()
    wrote = threading.Event()

    class Stream(io.StringIO):
        def write(self, s: str) -> int:
            n = out.write(s)
            if out.getvalue().count("\n") >= 2:
                wrote.set()
            return n

    with JobProgress("link bench", total=2, stream=Stream(), every_s=0.05):
        assert wrote.wait(5.0)  # a second line came with no advance()
    assert out.getvalue().splitlines()[-1].startswith("ldt: link bench: done, 0/2")


def test_notes_do_not_hold_back_the_status_line() -> None:
    """A job that notes a line per row (``ldt node bench``: one every 2 s) still shows its share and
    estimate every period: a note is no status line (it used to reset the period, so the share and
    the time left never showed between the first line and the last)."""
    clock, out = Clock(), io.StringIO()
    with JobProgress("node bench", total=10, stream=out, tty=False, every_s=10.0, clock=clock, ticker=False) as p:
        for _ in range(5):
            clock.t += 2
            p.advance(1)
            p.note("a row")
        assert p.tick()
    lines = out.getvalue().splitlines()
    assert lines[-2] == "ldt: node bench: 5/10 (50 %), 0:10 elapsed, about 0:10 left"


def test_without_a_first_line_a_job_failing_at_once_writes_nothing() -> None:
    """``first_line=False`` (``ldt agents dataset``): a bad input found while the job reads it stays
    the one line of its error; once the first step is done the lines are as usual."""
    clock, out = Clock(), io.StringIO()
    try:
        with JobProgress("agents dataset", total=5, stream=out, tty=False, clock=clock, ticker=False,
                         first_line=False):
            raise ValueError("the log is missing")
    except ValueError:
        pass
    assert out.getvalue() == ""
    with JobProgress("agents dataset", total=5, stream=out, tty=False, clock=clock, ticker=False,
                     first_line=False) as p:
        clock.t += 1
        p.advance(1, step="fit checks")
    assert out.getvalue().splitlines() == ["ldt: agents dataset: fit checks: 1/5 (20 %), 0:01 elapsed, about 0:04 left",
                                           "ldt: agents dataset: done, 1/5 in 0:01"]
