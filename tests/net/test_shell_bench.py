"""``ldt link bench --mode shell``'s plan and verdicts, without namespaces: the checks are stand-ins.

The fidelity under CPU contention is measured per host load and forwarder timing for the delay
and the loss alike, and a figure the host's kernel bent (drops the link never saw) is void,
never a pass or a failure of the link (docs/links.md, Link shell).
"""

from __future__ import annotations

import contextlib

from testbed.net.realtime import PRESETS
from testbed.net.shell import bench


def test_kernel_drops_void_a_verdict_whatever_the_figure():
    assert bench.verdict(True, 0) == "pass"
    assert bench.verdict(False, 0) == "FAIL"
    assert bench.verdict(True, 3) == bench.VOID
    assert bench.verdict(False, 1) == bench.VOID  # the receiver missed them: the host's, not the link's


def test_delay_and_loss_run_per_load_and_timing_and_say_which(monkeypatch):
    calls: list[tuple[str, object, bool]] = []
    busy = {"on": False}

    class Load(contextlib.AbstractContextManager):
        def __enter__(self):
            busy["on"] = True
            return self

        def __exit__(self, *exc):
            busy["on"] = False

    def fake(name):
        def check(profile, quick, seed, config, advance):
            calls.append((name, config, busy["on"]))
            return [{"check": name, "verdict": "pass"}]
        return check

    monkeypatch.setattr(bench, "check_delay", fake("delay"))
    monkeypatch.setattr(bench, "check_loss", fake("loss"))
    monkeypatch.setattr(bench, "check_rate", fake("rate"))
    monkeypatch.setattr("testbed.net.bench.BackgroundLoad", Load)
    rt, off = PRESETS["rt"], PRESETS["off"]
    report = bench.run_shell_bench("wifi-5ghz", quick=True, realtime=rt, loads=("as-is", "busy"),
                                   timings={"rt": rt, "off": off}, progress=False)
    for name in ("delay", "loss"):
        got = [(config, on) for n, config, on in calls if n == name]
        assert got == [(rt, False), (off, False), (rt, True), (off, True)]
    assert [(config, on) for n, config, on in calls if n == "rate"] == [(rt, False)]  # once, as-is
    labelled = [(r["check"], r.get("load"), r.get("timing")) for r in report["results"]]
    assert ("loss", "busy", "off") in labelled and ("delay", "busy", "rt") in labelled
    assert ("rate", None, None) in labelled


def test_the_loss_table_shows_the_load_the_timing_and_both_kinds_of_drops():
    row = {"check": "loss", "model": "bernoulli", "configured_p": 0.01, "count": 20000, "rate_pps": 10000,
           "interval_99": [0.0092, 0.0108], "direct_loss": 0.0, "relay_loss": 0.0101, "relay_kernel_drops": 7,
           "shell_loss": 0.0312, "shell_kernel_drops": 412, "load": "busy", "timing": "off",
           "verdict": bench.VOID}
    ge = {**row, "model": "gilbert-elliott", "configured_p": 0.01, "r": 0.3, "expected_burst": 1 / 0.3,
          "relay_mean_burst": 3.2, "relay_bursts": 98, "shell_mean_burst": 3.3, "shell_bursts": 99,
          "shell_kernel_drops": 0, "timing": "rt", "verdict": "pass"}
    report = {"profile": "wifi-5ghz", "quick": True, "date": "d", "cpus": 2, "loadavg_before": (1.0,),
              "loadavg_after": (2.0,), "elapsed_s": 1.0, "results": [row, ge]}
    text = bench.markdown(report)
    line = next(x for x in text.splitlines() if "Bernoulli" in x)
    assert line.startswith("| busy | off | Bernoulli 0.01 |")
    assert "0.01010 (7)" in line and "| 412 |" in line and bench.VOID in line
    assert next(x for x in text.splitlines() if "p 0.01, r 0.3" in x).startswith("| busy | rt |")


def test_the_shapers_idle_time_is_split_into_forwarder_and_sender_stalls():
    import numpy as np
    import pandas as pd

    ser = 12_000  # a 1500 B packet at 1 Gbps, in ns
    sched = np.arange(3000, dtype=np.int64) * ser
    sched[1000:] += 5_000_000  # 5 ms with nothing scheduled after packet 999 ...
    sched[2000:] += 3_000_000  # ... and 3 ms after packet 1999
    egress = sched + 20_000
    egress[999] += 5_000_000  # packet 999 left 5 ms late: the forwarder had stalled
    log = pd.DataFrame({"direction": "up", "fate": "delivered", "bytes": 1500, "scheduled_ns": sched,
                        "egress_ns": egress})
    out = bench.shaper_idle(log, 1000.0, skip_s=0.0)
    assert out["forwarder_stalls"] == 1 and out["forwarder_stall_ms"] == 5.0
    assert out["sender_stalls"] == 1 and out["sender_stall_ms"] == 3.0
    span = 2999 * ser + 8_000_000
    assert out["idle_share"] == 8_000_000 / span
    assert abs(out["schedule_mbps"] - 2999 * 1500 * 8e3 / span) < 1e-9
    down = bench.shaper_idle(log.assign(direction="down"), 1000.0, skip_s=0.0)
    assert down == {"packets": 0}
