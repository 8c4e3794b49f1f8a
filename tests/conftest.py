"""Fixtures that tests of several folders share (real-time runs, each read by more than one test), and
how the suite shares the host's cores between its workers.

The test command runs two pytest-xdist workers (``-n auto --maxprocesses 2`` in pyproject.toml). The
tests that run in real time or touch the host's global state (node processes, relays, namespaces,
ports, leak checks over every process) form one xdist group, ``serial``: one worker runs them one at a
time, at normal priority, as the whole suite once ran. Every other test runs at ``SCHED_IDLE`` on
whichever worker is free: it takes only the CPU the real-time test leaves, so a real-time test sees
the host it would see alone (a kernel preempts an idle-class task at once). ``pytest -n 0`` runs
everything in one process, as before; so do ``-s``, ``--benchmark-enable`` and ``-m bench|slow``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: test files (paths from the repository root; a folder ends in "/") whose tests run in the ``serial``
#: group. A test elsewhere that needs it carries ``@pytest.mark.serial``.
SERIAL_PATHS = (
    "tests/nodes/", "tests/security/", "tests/cluster/", "tests/view/", "tests/bench/",
    "tests/drive/test_networked.py", "tests/drive/test_run_dies_with_parent.py",
    "tests/kpi/test_kpi.py", "tests/kpi/test_report.py",
    "tests/net/test_relays.py", "tests/net/test_release.py", "tests/net/test_reactor.py",
    "tests/net/test_realtime.py", "tests/net/test_shell", "tests/net/test_tcp_reader.py",
    "tests/net/test_timing.py", "tests/net/test_bench_",
    "tests/twin/test_live_world.py", "tests/twin/test_record.py",
    "tests/test_packaging.py", "tests/test_dissector.py", "tests/test_cli.py", "tests/test_readme.py",
    "tests/test_interrupts.py", "tests/test_byo_intersection.py",
)


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config: pytest.Config) -> None:
    """One process where workers would change what a command measures or shows: benchmark timings
    (pytest-benchmark times nothing under xdist), ``-s`` (a worker's output is not shown), and the
    ``bench`` and ``slow`` selections, which time and watch real runs."""
    if not hasattr(config.option, "numprocesses"):
        return
    wants_one = (config.getoption("benchmark_enable", False) or config.getoption("capture", "fd") == "no"
                 or str(config.getoption("markexpr", "")).strip() in ("bench", "slow"))
    if wants_one:
        config.option.numprocesses = 0


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        rel = Path(str(item.fspath)).resolve().relative_to(ROOT).as_posix()
        if rel.startswith(SERIAL_PATHS) or item.get_closest_marker("serial"):
            item.add_marker(pytest.mark.xdist_group("serial"))


def _in_serial_group(item: pytest.Item) -> bool:
    return any(m.args == ("serial",) for m in item.iter_markers("xdist_group"))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Before the test's fixtures: normal priority for the ``serial`` group, the idle class for the
    rest; what the test starts (threads, processes) inherits it. Only inside an xdist worker."""
    if "PYTEST_XDIST_WORKER" not in os.environ or not hasattr(os, "sched_setscheduler"):
        return
    policy = os.SCHED_OTHER if _in_serial_group(item) else os.SCHED_IDLE
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except OSError:  # a container that refuses it: both workers at normal priority
        pass


@pytest.fixture(autouse=True, scope="session")
def _no_user_ldt_home():
    """A developer's own ``$LDT_HOME`` (their profiles, agents, networks) must not change what the suite's
    lookups find: unset for the whole session, before any other fixture, so the runs it starts (subprocesses)
    do not see it either. A test that wants one sets it (``monkeypatch.setenv``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("LDT_HOME", raising=False)
        yield


@pytest.fixture(scope="session")
def default_like_run(tmp_path_factory: pytest.TempPathFactory):
    """The default-like run with a hostile process beside it and its cloud crashed as the drive begins
    (``tests/nodes/shared_run.py``, with its links' pcaps): one run of ~25-60 s for the five tests
    that read it."""
    from tests.nodes.shared_run import default_like_run as run

    return run(tmp_path_factory.mktemp("default-like"))
