"""The suite's two workers share the cores as tests/conftest.py says: a test of the ``serial`` group runs
at normal priority, any other at SCHED_IDLE (so it never takes a core from a real-time test)."""

from __future__ import annotations

import os

import pytest

in_a_worker = pytest.mark.skipif("PYTEST_XDIST_WORKER" not in os.environ,
                                 reason="one process (-n 0, -s, a bench): no priorities are set")


@in_a_worker
def test_a_test_outside_the_serial_group_runs_at_idle_priority():
    assert os.sched_getscheduler(0) == os.SCHED_IDLE


@in_a_worker
@pytest.mark.serial
def test_a_serial_test_runs_at_normal_priority():
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
