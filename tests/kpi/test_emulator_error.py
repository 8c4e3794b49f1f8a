"""The emulator's own error in the KPI check: a verdict closer to its limit than the run's emulator error is at
risk, one whose error reaches the threshold is void, a reliability the emulator's own packet losses could flip is
at risk; the check lists the error per link; a run without ``link_timing`` says it was not measured."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from testbed.cli import main
from testbed.kpi.check import AT_RISK, FAIL, NOT_SHOWN, PASS, VOID, clopper_pearson, exit_code, judge
from testbed.kpi.commands import run_check
from testbed.kpi.requirements import parse_requirement_set
from testbed.runs.measure import EmulatorError, LinkTiming, Measurement, emulator_error, measure
from testbed.runs.reader import open_run
from tests.run_folders import fixture_with_link_timing

RUN = Path(__file__).parents[1] / "fixtures" / "run-small"

SET = {
    "name": "t", "title": "test set",
    "source": {"document": "doc", "version": "1", "clause": "c"},
    "requirements": [
        {"id": "lat99", "kpi": "cp.latency_ms", "op": "<=", "value": 10.0, "unit": "ms", "statistic": "p99"},
        {"id": "latmax", "kpi": "cp.latency_ms", "op": "<=", "value": 10.0, "unit": "ms", "statistic": "max"},
        {"id": "rel", "kpi": "cp.reliability", "op": ">=", "value": 90.0, "unit": "%", "statistic": "value"},
        {"id": "dl", "kpi": "download.latency_ms", "op": "<=", "value": 100.0, "unit": "ms", "statistic": "max"},
        {"id": "inf", "kpi": "control.inference_ms", "op": "<=", "value": 1.0, "unit": "ms", "statistic": "max"},
    ],
}


def rows():
    return {r.id: r for r in parse_requirement_set(copy.deepcopy(SET)).requirements}


def timing(link: str = "cav-1.wifi", direction: str = "down", transport: str = "udp", p50: float = 0.05,
           p99: float = 0.5, mx: float = 2.0, kernel_drops: int = 0, send_errors: int = 0, late: int = 0,
           packets: int = 1000) -> LinkTiming:
    return LinkTiming(link, direction, transport, "compiled", packets, packets - kernel_drops - send_errors, 0,
                      kernel_drops, send_errors, late, 1.0, p50, p99, mx)


def cp_error(*links: LinkTiming):
    return EmulatorError(links or (timing(),), True, "").for_kpi("cp.latency_ms", [[("cav-1.wifi", "down", "udp")]])


def latency(p99: float, mx: float, e=None) -> Measurement:
    """Samples whose p99 and max are the given values (ms), with the emulator error ``e`` on them."""
    v = np.concatenate([np.full(98, 1.0), [p99, p99, mx]])
    m = Measurement(v, None, len(v), emulator=cp_error() if e is None else e)
    assert m.stat("p99") == pytest.approx(p99) and m.stat("max") == mx
    return m


# ----------------------------------------------------------------------------- latency: at risk, void, clean


@pytest.mark.parametrize("p99, clean", [(9.8, PASS), (10.3, FAIL)])
def test_a_verdict_closer_to_its_limit_than_the_runs_emulator_error_is_at_risk(p99, clean):
    """p99 9.8 ms against <= 10 ms is 0.2 ms from its limit; the emulator's p99 error on the CAV's Wi-Fi link
    was 0.5 ms: it could have made or unmade the pass. Likewise a fail 0.3 ms over."""
    v = judge(rows()["lat99"], latency(p99, 11.0))
    assert v.verdict == AT_RISK and v.without_emulator == clean
    assert v.emulator_error_ms == pytest.approx(0.5) and "p99 of cav-1.wifi udp down" in v.emulator
    assert v.reason.startswith("at risk") and "0.5" in v.reason
    assert exit_code([v]) == 3  # no clean pass, no outright fail either
    row = v.row()
    assert row["verdict"] == AT_RISK and row["emulator_error_ms"] == pytest.approx(0.5)
    assert row["verdict_without_emulator_error"] == clean


@pytest.mark.parametrize("p99, verdict", [(5.0, PASS), (10.6, FAIL)])
def test_a_verdict_with_a_margin_larger_than_the_error_stays_pass_or_fail(p99, verdict):
    v = judge(rows()["lat99"], latency(p99, 11.0))
    assert v.verdict == verdict and v.without_emulator is None and v.emulator_error_ms == pytest.approx(0.5)
    assert "margin" in v.reason
    assert exit_code([v]) == (0 if verdict == PASS else 1)


def test_the_error_weighed_is_that_of_the_judged_statistic():
    """p99 against the error's p99, max against its max: a max of 9 ms is 1 ms from 10 ms, the emulator's
    worst packet was 2 ms late, so the max row is at risk while the p99 row (5 ms, error p99 0.5 ms) is not."""
    m = latency(5.0, 9.0)
    assert judge(rows()["lat99"], m).verdict == PASS
    v = judge(rows()["latmax"], m)
    assert v.verdict == AT_RISK and v.emulator_error_ms == pytest.approx(2.0) and "max of" in v.emulator


def test_an_error_as_large_as_the_threshold_voids_the_row():
    e = cp_error(timing(p99=12.0, mx=30.0))
    for p99 in (1.0, 9.9, 50.0):  # whatever the margin
        v = judge(rows()["lat99"], latency(p99, 60.0, e))
        assert v.verdict == VOID and v.reason.startswith("void") and v.without_emulator in (PASS, FAIL)
    assert exit_code([v]) == 3
    assert exit_code([v, judge(rows()["lat99"], latency(11.0, 12.0))]) == 1  # an outright fail outranks it


def test_a_download_crosses_its_link_twice_request_up_and_reply_down():
    e = EmulatorError((timing("cav-1.mmwave", "up", "tcp", mx=3.0), timing("cav-1.mmwave", "down", "tcp", mx=4.0),
                       timing(mx=50.0)), True, "")
    k = e.for_kpi("download.latency_ms", [[("cav-1.mmwave", "up", None), ("cav-1.mmwave", "down", None)]])
    assert k.error_ms("max") == pytest.approx(7.0)  # the Wi-Fi link's 50 ms is not on the download's path
    near = judge(rows()["dl"], Measurement(np.array([94.0]), None, 1, emulator=k))
    far = judge(rows()["dl"], Measurement(np.array([92.0]), None, 1, emulator=k))
    assert near.verdict == AT_RISK and far.verdict == PASS


def test_a_kpi_that_crosses_no_emulated_link_is_not_weighed():
    m = Measurement(np.array([0.99]), None, 1)
    v = judge(rows()["inf"], m)
    assert v.verdict == PASS and v.emulator == "" and v.emulator_error_ms is None


def test_several_cavs_pool_their_samples_and_the_worst_link_counts():
    e = EmulatorError((timing(p99=0.1), timing("cav-2.wifi", p99=0.9)), True, "")
    k = e.for_kpi("cp.latency_ms", [[("cav-1.wifi", "down", "udp")], [("cav-2.wifi", "down", "udp")]])
    assert k.error_ms("p99") == pytest.approx(0.9)
    assert "cav-1.wifi udp down, cav-2.wifi udp down" in k.basis("p99")


# ----------------------------------------------------------------------------- reliability: emulator faults


def _pdr(received: int, sent: int, **faults) -> Measurement:
    e = EmulatorError((timing(**faults),), True, "").for_kpi("cp.reliability", [[("cav-1.wifi", "down", "udp")]])
    return Measurement(np.array([100.0 * received / sent]), 100.0 * received / sent, sent, emulator=e)


def test_a_pdr_that_the_kernels_drops_could_flip_is_at_risk():
    """880 of 1,000 fails >= 90 % at 95 % (upper bound 89.7 %); 40 datagrams the kernel dropped before the relay
    read them are the emulator's fault, not the link's loss: counted as delivered, 920 of 1,000 passes (lower
    bound 90.4 %). One lost datagram loses at most one message, so 40 is the most they could have taken."""
    assert clopper_pearson(880, 1000, 0.95)[1] < 0.90 < clopper_pearson(920, 1000, 0.95)[0]
    clean = judge(rows()["rel"], _pdr(880, 1000))
    assert clean.verdict == FAIL and clean.emulator_faults == 0
    v = judge(rows()["rel"], _pdr(880, 1000, kernel_drops=40))
    assert v.verdict == AT_RISK and v.without_emulator == FAIL and v.emulator_faults == 40
    assert "40 kernel drops" in v.reason and "it would be pass" in v.reason
    sent_errors = judge(rows()["rel"], _pdr(880, 1000, kernel_drops=20, send_errors=20))
    assert sent_errors.verdict == AT_RISK and "20 send errors" in sent_errors.reason


def test_emulator_faults_too_few_to_flip_a_pdr_leave_it_alone():
    v = judge(rows()["rel"], _pdr(880, 1000, kernel_drops=3))
    assert v.verdict == FAIL and "cannot change it" in v.reason
    passing = judge(rows()["rel"], _pdr(990, 1000, kernel_drops=500))  # more delivered can only help a pass
    assert passing.verdict == PASS


def test_a_pdr_not_shown_that_the_faults_could_show_is_at_risk():
    assert judge(rows()["rel"], _pdr(27, 29)).verdict == NOT_SHOWN
    v = judge(rows()["rel"], _pdr(27, 29, kernel_drops=2))  # 29 of 29 shows >= 90 %
    assert v.verdict == AT_RISK and v.without_emulator == NOT_SHOWN


# ----------------------------------------------------------------------------- run folders


def _run_with(tmp_path: Path, *links: LinkTiming) -> Path:
    return fixture_with_link_timing(tmp_path, [r.row() for r in links])


def test_a_run_without_link_timing_says_its_emulator_error_was_not_measured(capsys):
    run = open_run(RUN)
    e = emulator_error(run)
    assert not e.measured and "not measured" in e.note
    k = measure(run).kpis()
    assert not k["cp.latency_ms"].emulator.measured and k["control.inference_ms"].emulator is None
    text, code = run_check(str(RUN), only=["tr22886-ssms"])
    assert code == 0 and "emulator error not measured" in text and "not meas." in text
    data = json.loads(run_check(str(RUN), only=["tr22886-ssms"], fmt="json")[0])
    assert data["emulator"] == {"measured": False, "note": e.note, "links": []}
    lat = next(v for v in data["verdicts"] if v["kpi"] == "cp.latency_ms")
    assert lat["verdict"] == PASS and lat["emulator_error_ms"] is None and "not measured" in lat["emulator_error"]


def test_the_check_lists_the_emulator_error_per_link_and_weighs_it(tmp_path, capsys):
    """The recorded run's CP latency max is 9.30 ms against TR 22.886's <= 10 ms; with a Wi-Fi link whose worst
    packet left 1.2 ms after its schedule the row is at risk, and the check says so with its exit code 3."""
    wifi = timing(p50=0.08, p99=0.47, mx=1.2, kernel_drops=3, send_errors=1, late=7)
    run = _run_with(tmp_path, wifi, timing("cav-1.mmwave", "up", "tcp", 0.02, 0.1, 0.2),
                    timing("cav-1.mmwave", "down", "tcp", 0.03, 0.2, 0.4))
    text, code = run_check(str(run), only=["tr22886-ssms"])
    assert code == 3, text
    lines = text.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("emulator timing error"))
    table = lines[head + 1:head + 5]
    assert "err p99" in table[0] and "kern.drop" in table[0] and "send.err" in table[0] and "late" in table[0]
    wifi_line = next(ln for ln in table if ln.split()[0] == "cav-1.wifi")
    assert wifi_line.split()[1:] == ["udp", "down", "1000", "996", "0", "3", "1", "7", "0.08", "0.47", "1.2"]
    assert any(ln.split()[:3] == ["cav-1.mmwave", "tcp", "up"] for ln in table)
    lat = next(ln for ln in lines if "cp.latency_ms" in ln)
    assert " at risk " in lat and "1.2" in lat
    data = json.loads(run_check(str(run), only=["tr22886-ssms"], fmt="json")[0])
    assert data["exit_code"] == 3 and data["counts"][AT_RISK] == 1
    assert data["emulator"]["measured"] and {r["link"] for r in data["emulator"]["links"]} == {"cav-1.wifi",
                                                                                             "cav-1.mmwave"}
    row = next(v for v in data["verdicts"] if v["kpi"] == "cp.latency_ms")
    assert row["verdict"] == AT_RISK and row["verdict_without_emulator_error"] == PASS
    assert row["emulator_error_ms"] == pytest.approx(1.2)
    rel = next(v for v in data["verdicts"] if v["kpi"] == "cp.reliability")
    assert rel["verdict"] == PASS and rel["emulator_faults"] == 4
    csv_text, _ = run_check(str(run), only=["tr22886-ssms"], fmt="csv", table="emulator")
    assert csv_text.splitlines()[0].split(",") == list(LinkTiming.COLUMNS) and len(csv_text.splitlines()) == 4
    assert "emulator_error_ms" in run_check(str(run), only=["tr22886-ssms"], fmt="csv")[0].splitlines()[0]
    assert main(["kpi", "check", str(run), "--only", "tr22886-ssms"]) == 3
    capsys.readouterr()


def test_a_small_emulator_error_leaves_the_recorded_verdicts_clean(tmp_path):
    run = _run_with(tmp_path, timing(p99=0.1, mx=0.3), timing("cav-1.mmwave", "up", "tcp"),
                    timing("cav-1.mmwave", "down", "tcp"))
    text, code = run_check(str(run), only=["tr22886-ssms"])
    assert code == 0 and " at risk " not in text and "margin 0.695" in text


def test_a_link_timing_without_the_kpis_link_says_which_row_is_missing(tmp_path):
    run = _run_with(tmp_path, timing("cav-1.mmwave", "down", "tcp"))  # no Wi-Fi row
    k = measure(open_run(run)).kpis()["cp.latency_ms"].emulator
    assert not k.measured and "no link_timing row for cav-1.wifi udp down" in k.note


def test_the_rows_the_links_node_computes_from_its_packet_log_are_weighed(tmp_path):
    """From the producer's side: ``testbed.net.timing.timing_rows`` on a Wi-Fi link's packet log in which 2 % of
    the datagrams left 0.9-1.2 ms after their schedule and the kernel dropped 5, written as the run's table: the
    recorded CP latency max (0.695 ms inside its 10 ms) is at risk, and its faults are counted apart."""
    import pandas as pd

    from testbed.net.timing import timing_rows

    rng = np.random.default_rng(23)
    n = 1000
    ingress = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 1_000_000
    scheduled = ingress + 5_000_000
    err = np.where(rng.random(n) < 0.02, rng.uniform(900_000, 1_200_000, n), rng.uniform(20_000, 80_000, n))
    log = pd.DataFrame({"ingress_ns": ingress, "egress_ns": scheduled + err.astype(np.int64),
                        "scheduled_ns": scheduled, "bytes": 300, "direction": "down", "fate": "delivered",
                        "flow": "udp 127.0.0.1:4000>127.0.0.1:7447", "copy": 0, "corrupted": False})
    produced = timing_rows(log, {"down": 5}, link="cav-1.wifi")
    run = fixture_with_link_timing(tmp_path, produced)
    k = measure(open_run(run)).kpis()["cp.latency_ms"].emulator
    assert k.measured and 0.9 < k.error_ms("max") <= 1.2 and k.error_ms("p50") < 0.1 and k.faults == 5
    data = json.loads(run_check(str(run), only=["tr22886-ssms"], fmt="json")[0])
    lat = next(v for v in data["verdicts"] if v["kpi"] == "cp.latency_ms")
    assert lat["verdict"] == AT_RISK and data["exit_code"] == 3
    (wifi,) = data["emulator"]["links"]
    assert (wifi["kernel_drops"], wifi["emulated_drops"], wifi["delivered"]) == (5, 0, n)
