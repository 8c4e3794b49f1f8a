"""The reactor's timing policy: validated config, what took effect, clean degradation when refused."""

from __future__ import annotations

import dataclasses
import errno
import os

import pytest

from testbed.errors import UserError
from testbed.net import realtime
from testbed.net.realtime import PRESETS, RealtimeConfig, TimerFd, apply_thread_policy, config_from_mapping, load_config


def test_default_config_asks_for_nothing():
    state = apply_thread_policy(RealtimeConfig())
    assert state.in_effect() == []
    assert set(state.mechanisms.values()) == {"off"}


@pytest.mark.parametrize("data, key", [
    ({"sched_fifo_priority": 100}, "sched_fifo_priority"),
    ({"spin_us": -1}, "spin_us"),
    ({"max_spin_share": 0}, "max_spin_share"),
    ({"cpus": [0, "x"]}, "cpus"),
    ({"timerfd": "yes"}, "timerfd"),
    ({"lock_memory": 1}, "lock_memory"),
    ({"busy_poll_us": True}, "busy_poll_us"),
    ({"spin": 10}, "spin"),
    ({"base": "fast"}, "base"),
])
def test_bad_settings_are_refused_naming_the_key(data, key):
    with pytest.raises(UserError, match=rf"cfg\.yaml: .*{key}"):
        config_from_mapping(data, "cfg.yaml")


def test_yaml_file_overrides_its_base(tmp_path):
    path = tmp_path / "rt.yaml"
    path.write_text("base: rt\nspin_us: 20\ncpus: [1]\n")
    cfg = load_config(path)
    assert cfg.spin_us == 20 and cfg.cpus == (1,)
    assert cfg.sched_fifo_priority == PRESETS["rt"].sched_fifo_priority
    assert load_config("off") == RealtimeConfig()
    with pytest.raises(UserError, match="no such preset or file"):
        load_config(tmp_path / "missing.yaml")


def test_an_unquoted_base_off_in_yaml_is_the_off_preset(tmp_path):
    # YAML 1.1 reads `off` as false: the file said the preset's name and was refused as "base False"
    path = tmp_path / "fifo.yaml"
    path.write_text("base: off\nsched_fifo_priority: 50\n")
    assert load_config(path) == dataclasses.replace(PRESETS["off"], sched_fifo_priority=50)


def test_refused_calls_are_recorded_not_raised(monkeypatch):
    """As an unprivileged user: sched_setscheduler, mlockall and affinity fail with EPERM/EINVAL."""
    def eperm(*_a, **_k):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    def einval(*_a, **_k):
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(realtime, "set_fifo", eperm)
    monkeypatch.setattr(realtime, "lock_memory", eperm)
    monkeypatch.setattr(realtime, "set_affinity", einval)
    cfg = RealtimeConfig(sched_fifo_priority=50, lock_memory=True, cpus=(0,))
    state = apply_thread_policy(cfg)
    assert state.mechanisms["sched_fifo"] == "refused: EPERM"
    assert state.mechanisms["mlockall"] == "refused: EPERM"
    assert state.mechanisms["cpu_affinity"] == "refused: EINVAL"
    assert state.in_effect() == []
    assert "refused: " in state.summary() and "sched_fifo EPERM" in state.summary()


def test_fifo_and_affinity_take_effect_as_root_and_are_undone():
    if os.geteuid() != 0:
        pytest.skip("needs root (CAP_SYS_NICE)")
    before = os.sched_getaffinity(0)
    cpu = min(before)
    try:
        state = apply_thread_policy(RealtimeConfig(sched_fifo_priority=1, cpus=(cpu,)))
        assert state.in_effect() == ["cpu_affinity", "sched_fifo"]
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getaffinity(0) == {cpu}
    finally:
        realtime.reset_thread_policy()
        os.sched_setaffinity(0, before)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_timerfd_is_refused_cleanly_when_the_syscall_fails(monkeypatch):
    class Broken:
        def __init__(self):
            raise OSError(errno.EMFILE, "Too many open files")

    monkeypatch.setattr(realtime, "TimerFd", Broken)
    state = apply_thread_policy(RealtimeConfig(timerfd=True))
    assert state.mechanisms["timerfd"] == "refused: EMFILE"


def test_timerfd_expires_at_an_absolute_time_in_the_past_at_once():
    import select
    import time

    fd = TimerFd()
    try:
        assert select.select([fd], [], [], 0)[0] == []
        fd.arm(time.time_ns() - 1_000_000)
        assert select.select([fd], [], [], 1.0)[0] == [fd]
        assert fd.drain() == 1
        assert fd.drain() == 0  # cleared
        fd.arm(time.time_ns() + 3600 * 10**9)
        assert select.select([fd], [], [], 0)[0] == []
    finally:
        fd.close()


def test_gc_freeze_is_applied_and_recorded():
    import gc

    try:
        state = apply_thread_policy(RealtimeConfig(gc_freeze=True))
        assert state.mechanisms["gc_freeze"] == "on"
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_reactors_without_a_config_take_the_environment_s(monkeypatch, tmp_path):
    from testbed.net.reactor import Reactor

    monkeypatch.delenv(realtime.ENV_VAR, raising=False)
    plain = Reactor(spin_us=80)
    assert plain.realtime == RealtimeConfig(spin_us=80, max_spin_share=1.0)
    plain.close()
    monkeypatch.setenv(realtime.ENV_VAR, "rt")
    reactor = Reactor(spin_us=80)
    assert reactor.realtime == PRESETS["rt"]
    reactor.close()
    monkeypatch.setenv(realtime.ENV_VAR, "turbo")
    with pytest.raises(UserError, match=r"\$LDT_REALTIME: .*'turbo'"):
        Reactor()
