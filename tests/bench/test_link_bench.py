"""Link emulator benchmarks: the fidelity targets of the link issue, and hot-path timings.

Not part of the default test run (they measure the machine as much as the code):

    python3 -m pytest -m bench tests/bench --benchmark-enable  # targets + timings
    python3 -m pytest -m bench tests/bench --benchmark-enable --benchmark-only  # timings only

The fidelity targets are those of ``ldt link bench`` (see testbed/net/bench.py),
judged on this 2-core machine with nothing else running. The decision logic of the
timing check (void / pass / FAIL from numbers) and the background load's cleanup are
plain unit tests and run by default.
"""

from __future__ import annotations

import os

import pytest

from testbed.errors import UserError
from testbed.net import bench
from testbed.net.bench import judge_timing, timing_target_ms
from testbed.net.link import Link
from testbed.net.profile import load_profile
from testbed.net.realtime import PRESETS


@pytest.mark.bench
@pytest.mark.parametrize("check", bench.CHECKS)
def test_fidelity_targets_on_wifi_profile(check):
    report = bench.run_bench("wifi-5ghz", checks=[check], quick=False, seed=1, progress=False)
    failed = [f"{r['what']}: {r['measured']} (target {r['target']})"
              for r in report["results"] if r["verdict"] == "FAIL"]
    assert not failed, failed


@pytest.mark.bench
def test_admit_datagram_cost(benchmark):
    link = Link(load_profile("wifi-5ghz"), seed=1, start_ns=0)
    t = iter(range(0, 10**15, 1_000_000))
    benchmark(lambda: link.down.admit_datagram(next(t), 1200))


@pytest.mark.bench
def test_admit_stream_chunk_cost(benchmark):
    link = Link(load_profile("mmwave-60ghz"), seed=1, start_ns=0)
    t = iter(range(0, 10**15, 2_000_000))
    benchmark(lambda: link.down.admit_stream(next(t), 262_144))


@pytest.mark.bench
def test_jitter_sample_cost(benchmark):
    link = Link(load_profile("wifi-5ghz"), seed=1, start_ns=0)
    delay = link.down._p.delay
    benchmark(delay.sample_ns)


# ---------------------------------------------------------------------------- timing verdicts (default run)


def test_target_is_relative_to_the_direct_path_with_a_floor():
    assert timing_target_ms(0.05) == 0.3  # a quiet host: the floor
    assert timing_target_ms(0.4) == pytest.approx(0.6)  # a noisy one: 1.5 x its own p99
    assert timing_target_ms(float("nan")) == 0.3


@pytest.mark.parametrize("err, direct, noise, steal, drops, direct_drops, verdict", [
    (0.25, 0.10, 0.0, 0.0, 0, 0, "pass"),
    (0.35, 0.10, 0.0, 0.0, 0, 0, "FAIL"),  # over the 0.3 ms floor
    (0.55, 0.40, 0.0, 0.0, 0, 0, "pass"),  # within 1.5 x a noisy direct path (0.6 ms)
    (0.25, 0.10, 0.0, 0.0, 3, 0, "FAIL"),  # on time, but dropped what it was not asked to
    (5.00, 0.10, 0.9, 0.0, 0, 0, "void"),  # the host wakes a thread 0.9 ms late: beyond any verdict
    (5.00, 0.10, 0.29, 0.0, 0, 0, "FAIL"),  # noise below the target does not excuse the relay
    (5.00, 0.10, 0.0, 0.08, 0, 0, "void"),  # 8 % steal
    (5.00, 0.10, 0.0, 0.0, 9, 4, "void"),  # the direct path dropped too
    (float("nan"), 0.10, 0.0, 0.0, 0, 0, "FAIL"),  # nothing came through
])
def test_judge_timing(err, direct, noise, steal, drops, direct_drops, verdict):
    got, target, why = judge_timing(err, direct, noise, steal, unasked_drops=drops, direct_drops=direct_drops)
    assert got == verdict
    assert target == timing_target_ms(direct)
    assert (why == "") == (verdict == "pass")


def test_variants_name_a_preset_minus_a_mechanism_and_extras():
    v = bench.parse_variant("rt-fifo+log")
    assert v.realtime.sched_fifo_priority == 0 and v.realtime.timerfd and v.packet_log and not v.gil_thread
    assert bench.parse_variant("off+gil").realtime == PRESETS["off"]
    with pytest.raises(UserError, match="unknown extra"):
        bench.parse_variant("rt+turbo")
    with pytest.raises(UserError, match="cannot remove"):
        bench.parse_variant("rt-everything")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split()[2] != "Z"


def _session_members(sessions: set[int]) -> list[int]:
    members = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) in sessions and fields[0] != "Z":
                members.append(int(entry))
    return members


@pytest.mark.parametrize("use_stress_ng", [True, False])
def test_background_load_is_stopped_even_when_the_bench_is_interrupted(monkeypatch, use_stress_ng):
    load = bench.BackgroundLoad(workers=2)
    if not use_stress_ng:
        load.stress_ng = None
    elif load.stress_ng is None:
        pytest.skip("stress-ng not installed")
    pids = []
    with pytest.raises(KeyboardInterrupt):
        with load:
            pids = [p.pid for p in load.procs]
            assert pids and all(_alive(p) for p in pids)
            if use_stress_ng:
                assert len(_session_members(set(pids))) > 1  # the parent and its workers
            raise KeyboardInterrupt  # Ctrl-C in the middle of a check
    assert not any(_alive(p) for p in pids)
    assert not _session_members(set(pids))  # stress-ng's forked workers too
    assert load.procs == []


def test_timing_markdown_sets_variants_side_by_side():
    def row(variant, err, verdict, drops=0):
        return {"check": "timing", "what": "UDP datagram delay error at 1,000/s, busy host, relay " + variant,
                "load": "busy", "variant": variant, "verdict": verdict,
                "values": {"err_p99_ms": err, "err_max_ms": 2 * err, "direct_p99_ms": 0.05, "kernel_drops": drops,
                           "lost": 0}}

    text = bench.timing_markdown({"results": [row("off", 7.5, "FAIL", drops=3), row("rt", 0.21, "pass"),
                                              {"check": "delay"}]})
    header, rule, line = text.splitlines()
    assert header == "| load | case | direct p99 | off | rt |"
    assert line == "| busy | UDP datagram at 1,000/s | 0.050 | 7.50 / 15.0, 3 drop FAIL | 0.21 / 0.4 pass |"
