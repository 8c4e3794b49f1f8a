"""The V2I bench's table: the 10 Hz rows that the targets are judged on and the warm-host row."""

from __future__ import annotations

import argparse
import math

import pytest

from testbed.errors import UserError
from testbed.nodes.bench import CP_RATE_HZ, format_table
from testbed.nodes.commands import cmd_bench


def _row(rate_hz: float, p50: float, link: float) -> dict:
    return {"cavs": 1, "objects": 1, "rate_hz": rate_hz, "bytes": 124, "messages": 100,
            "latency_p50_ms": p50, "latency_p99_ms": p50 + 1.5, "pdr_mean": 0.98, "pdr_min": 0.98,
            "direct_p50_ms": 0.41, "direct_p99_ms": 0.88, "link_delay_p50_ms": link, "link_delay_p99_ms": link + 1}


def test_table_shows_each_rows_rate_and_its_excess_over_the_link():
    result = {"cp": [_row(CP_RATE_HZ, 7.13, 6.61)], "cp_warm": [_row(200.0, 6.85, 6.60)], "downloads": [],
              "wifi": "wifi-5ghz", "mmwave": "mmwave-60ghz", "seconds": 10.0, "warm_probe_hz": 200.0}
    lines = format_table(result).splitlines()
    (ten,) = [ln for ln in lines if "+0.52" in ln]
    (warm,) = [ln for ln in lines if "+0.25" in ln]
    assert ten.split()[3] == "10" and warm.split()[3] == "200"
    assert any("judged on the 10 Hz rows" in ln for ln in lines)


def test_table_without_a_warm_row_says_nothing_of_it():
    result = {"cp": [_row(CP_RATE_HZ, 7.13, 6.61)], "downloads": [], "wifi": "w", "mmwave": "m", "seconds": 5.0}
    assert "awake" not in format_table(result)


def test_bench_rejects_a_warm_probe_rate_out_of_range():
    args = argparse.Namespace(cavs="1", objects="1", seconds=5.0, downloads=None, transports="tcp",
                              chunk_kib=256, depth=6, warm_probe_hz=5.0, json=False)
    with pytest.raises(UserError, match="--warm-probe-hz"):
        cmd_bench(args)


def test_download_window_is_what_the_link_offered_from_the_request_on():
    from testbed.net.profile import load_profile
    from testbed.nodes.bench import download_window_ms

    const = load_profile("example")  # 32 Mbps, 5 ms base delay
    segments = -(-400_000 // (const.down.mtu - 40))  # full-size TCP segments, each with 40 B of headers
    assert download_window_ms(const, 400_000, 10**18, 10**18 + 123) == \
        pytest.approx((400_000 + 40 * segments) * 8 / 32e3 + 5.0, abs=1e-6)
    mm = load_profile("mmwave-60ghz")  # a capacity trace with two blockages per 5 s period
    n, epoch = 11_840_000, 1_700_000_000_000_000_000
    period_ms = mm.down.rate.trace.period_ms
    windows = [download_window_ms(mm, n, epoch, epoch + t * 1_000_000) for t in range(0, period_ms, 10)]
    mean_rate_ms = n * 8 / (mm.down.rate.trace.mean_mbps(mm.down.mtu) * 1e3) + mm.down.delay.base_ms
    assert min(windows) < mean_rate_ms < max(windows)
    assert max(windows) > 1.4 * min(windows)  # a download that meets a blockage takes longer
    assert sum(windows) / len(windows) == pytest.approx(mean_rate_ms, rel=0.05)
    # the profile's calibration: any whole 11.8 MB download still gets >= 711 Mbps (the paper's minimum)
    assert n * 8 / ((max(windows) - mm.down.delay.base_ms) * 1e3) >= 711
    # the link's clock origin matters: the same request instant, a period later, is the same window
    assert download_window_ms(mm, n, epoch, epoch + 1_234_000_000) == \
        download_window_ms(mm, n, epoch, epoch + 1_234_000_000 + period_ms * 1_000_000)


def test_table_shows_both_download_yardsticks():
    d = {"transport": "tcp", "cavs": 1, "ok": 1, "bytes": 11_840_000, "expected_ms": 76.9, "window_expected_ms": 104.0,
         "mean_ms": 108.0, "max_ms": 108.0, "x_window_mean": 1.04, "x_window_max": 1.04, "loaded_mean_ms": 200.0,
         "rate_mbps_mean": 877.0, "retries": 0}
    text = format_table({"cp": [], "downloads": [d], "wifi": "w", "mmwave": "mmwave-60ghz", "seconds": 5.0})
    (line,) = [ln for ln in text.splitlines() if ln.split()[1:2] == ["tcp"]]
    assert "104.0" in line and "1.40" in line and "1.04" in line  # window, x expected, x window


def test_paired_excess_is_each_messages_latency_less_its_own_datagrams_link_delay():
    import numpy as np

    from testbed.nodes.bench import paired_excess_ms

    ms = 1_000_000
    # three messages 100 ms apart; the link held them 6, 9 and 6 ms; each reached the app 0.4 ms after the link
    sends = [0, 100 * ms, 200 * ms]
    ingress = np.array([s + ms // 10 for s in sends], dtype=np.int64)
    egress = ingress + np.array([6 * ms, 9 * ms, 6 * ms])
    recv = [int(e + 3 * ms // 10) for e in egress]  # 0.1 ms to the relay, 0.3 ms from it
    added = paired_excess_ms(list(zip(sends, recv)), ingress, egress)
    assert np.allclose(added, 0.4)
    # a lost datagram (no row) matches nothing: a message is never paired with its neighbour's datagram
    assert np.allclose(paired_excess_ms(list(zip(sends, recv)), ingress[[0, 2]], egress[[0, 2]]), [0.4, 0.4])


def test_table_shows_the_paired_figure_beside_the_difference_of_medians():
    row = {**_row(CP_RATE_HZ, 7.13, 6.61), "added_p50_ms": 0.43}
    result = {"cp": [row], "downloads": [], "wifi": "w", "mmwave": "m", "seconds": 5.0}
    (line,) = [ln for ln in format_table(result).splitlines() if "+0.52" in ln]
    assert "+0.43" in line.split()


def test_the_download_bench_is_a_node_command_and_no_longer_an_agents_one(capsys):
    """It measures the nodes' transport, so it lives in the node CLI (rl never imports nodes)."""
    from testbed.cli import main

    assert main(["node", "download-bench", "--repeat", "0"]) == 2
    assert "--repeat 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["agents", "download-bench", "--repeat", "1"])
    assert e.value.code == 2


def test_security_modes_alternate_which_goes_first_row_by_row():
    from testbed.nodes.bench import SECURITY_MODES, interleave

    assert [interleave(SECURITY_MODES, j) for j in range(4)] == [("on", "off"), ("off", "on")] * 2
    assert [interleave(("off",), j) for j in range(2)] == [("off",), ("off",)]


def test_the_security_option_is_on_off_or_both_and_nothing_else():
    from testbed.cli import main
    from testbed.nodes.commands import security_modes

    assert security_modes("both") == ("on", "off") and security_modes("on") == ("on",)
    assert security_modes("off") == ("off",)
    with pytest.raises(UserError, match="--security 'tls'"):
        security_modes("tls")
    with pytest.raises(SystemExit) as e:  # the parser refuses it before anything starts
        main(["node", "bench", "--security", "tls"])
    assert e.value.code == 2


def test_run_bench_refuses_an_unknown_or_doubled_security_mode():
    from testbed.nodes.bench import run_bench

    for bad in ((), ("on", "on"), ("closed",)):
        with pytest.raises(ValueError, match="security"):
            run_bench(security=bad)


def test_table_has_a_row_per_security_mode_with_its_own_verdict():
    on, off = {**_row(CP_RATE_HZ, 7.21, 6.60), "security": "on", "refused": 0}, \
        {**_row(CP_RATE_HZ, 6.95, 6.61), "security": "off", "refused": 0}
    warm = {**_row(200.0, 7.9, 6.6), "security": "on"}  # over by 1.3 ms, but not a 10 Hz row: no verdict
    dl = {"transport": "tcp", "cavs": 1, "ok": 1, "bytes": 11_840_000, "expected_ms": 76.9, "window_expected_ms": 100.0,
          "mean_ms": 108.0, "max_ms": 108.0, "x_window_mean": 1.08, "x_window_max": 1.08, "loaded_mean_ms": 200.0,
          "rate_mbps_mean": 877.0, "retries": 0}
    downloads = [{**dl, "security": "on", "mean_ms": 115.0, "x_window_max": 1.15},
                 {**dl, "security": "off"},
                 {**dl, "security": "on", "ok": 0, "mean_ms": None, "max_ms": None, "x_window_max": None,
                  "failed": ["wrong_target"]}]
    text = format_table({"cp": [on, off], "cp_warm": [warm], "downloads": downloads, "wifi": "w", "mmwave": "m",
                         "seconds": 5.0, "warm_probe_hz": 200.0, "security": ["on", "off"]})
    lines = text.splitlines()
    (cp_on,) = [ln for ln in lines if "+0.61" in ln]
    (cp_off,) = [ln for ln in lines if "+0.34" in ln]
    (cp_warm,) = [ln for ln in lines if "+1.30" in ln]
    assert cp_on.split()[0] == "on" and cp_on.split()[-1] == "MISS/-"  # no accepted figure in these rows
    assert cp_off.split()[0] == "off" and cp_off.split()[-1] == "ok/-"
    assert cp_warm.split()[-1] == "-"
    # at the receipt within the target, the checks after it past it: each verdict says its own
    checked = {**off, "accepted_p50_ms": 7.20, "check_p50_us": 260.0}
    (line,) = [ln for ln in format_table({"cp": [checked], "downloads": [], "wifi": "w", "mmwave": "m",
                                          "seconds": 5.0}).splitlines() if "+0.34" in ln]
    assert line.split()[-4:] == ["+0.59", "260", "0", "ok/MISS"]
    dl_rows = [ln.split() for ln in lines if ln.split()[1:2] == ["tcp"]]
    assert [(r[0], r[-1]) for r in dl_rows[:2]] == [("on", "MISS"), ("off", "ok")]
    assert dl_rows[2][0] == "on" and dl_rows[2][-3:] == ["MISS", "failed:", "wrong_target"]
    assert "closed bus" in text and "signed-index" in text


def test_starved_time_is_what_the_link_could_have_sent_with_nothing_queued(tmp_path):
    """A download's starved time (``bench.starved_ms``): the gaps between the link being free again and
    the next packet reaching the relay, plus the wait for the first one; a queue that never runs dry
    adds nothing, whatever the link's own pace."""
    from testbed.net.packet_log import DIRECTIONS, FATES, PacketLog
    from testbed.nodes.bench import starved_ms

    ms = 1_000_000
    t0 = 10_000 * ms
    down, up, ok = DIRECTIONS.index("down"), DIRECTIONS.index("up"), FATES.index("delivered")
    path = tmp_path / "links" / "l.parquet"
    path.parent.mkdir()
    with PacketLog(path) as log:
        flow = log.flow_id("tcp a>b")
        # first packet in 2 ms after the request, busy until 5; the next one queued (in at 4): no gap;
        # free at 7, the third in at 10: 3 ms starved; an up packet and one before t0 count for nothing
        for ing, sch in ((2, 5), (4, 7), (10, 12)):
            log.record(t0 + ing * ms, t0 + sch * ms, 1500, down, ok, flow, 0, False, t0 + sch * ms)
        log.record(t0 + 8 * ms, t0 + 9 * ms, 100, up, ok, flow, 0, False, t0 + 9 * ms)
        log.record(t0 - 50 * ms, t0 - 40 * ms, 1500, down, ok, flow, 0, False, t0 - 40 * ms)
    assert starved_ms(path, t0, t0 + 20 * ms) == pytest.approx(2.0 + 3.0)
    # the scheduled egress includes the link's base delay: the link itself was free that much earlier
    assert starved_ms(path, t0, t0 + 20 * ms, delay_ms=1.0) == pytest.approx(2.0 + 4.0)
    assert math.isnan(starved_ms(tmp_path / "none.parquet", t0, t0 + 20 * ms))  # no log: no figure


def test_download_rows_show_the_downloaders_own_work_and_the_starved_link():
    d = {"transport": "tcp", "cavs": 1, "ok": 1, "bytes": 11_840_000, "expected_ms": 76.9, "window_expected_ms": 72.0,
         "mean_ms": 90.0, "max_ms": 90.0, "x_window_mean": 1.25, "x_window_max": 1.25, "loaded_mean_ms": 200.0,
         "rate_mbps_mean": 877.0, "retries": 0, "work_mean_ms": 23.4, "starved_mean_ms": 17.6}
    text = format_table({"cp": [], "downloads": [d], "wifi": "w", "mmwave": "mmwave-60ghz", "seconds": 5.0})
    (line,) = [ln for ln in text.splitlines() if ln.split()[1:2] == ["tcp"]]
    assert "23.4" in line and "17.6" in line and "MISS" in line


def test_table_names_the_collectors_passes_of_the_measuring_process():
    result = {"cp": [], "downloads": [], "wifi": "w", "mmwave": "m", "seconds": 5.0,
              "gc": {"passes": [311, 27, 0], "longest_ms": [0.9, 2.5, 0.0], "total_ms": [40.0, 30.0, 0.0]}}
    text = format_table(result)
    assert "generation 1: 27 passes, longest 2.5 ms" in text and "generation 2: 0 passes" in text
    assert "garbage collector" not in format_table({k: v for k, v in result.items() if k != "gc"})
