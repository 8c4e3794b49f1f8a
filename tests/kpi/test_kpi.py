"""KPI conformance: verdicts at the thresholds, not-measured and not-applicable handling, reliability
judged with its confidence bounds, requirement files and their sources, the CLI."""

from __future__ import annotations

import copy
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from testbed.cli import main
from testbed.errors import ProfileError
from testbed.kpi.check import (
    FAIL,
    NOT_APPLICABLE,
    NOT_MEASURED,
    NOT_SHOWN,
    PASS,
    VERDICTS,
    RunContext,
    check,
    clopper_pearson,
    consistency,
    exit_code,
    format_table,
    judge,
    run_context,
    trials_to_show,
)
from testbed.kpi.measure import Measurement, measure_run
from testbed.kpi.requirements import (
    KPI_NEEDS,
    KPIS,
    load_requirement_set,
    parse_requirement_set,
    shipped_sets,
)

RUN = Path(__file__).parents[1] / "fixtures" / "run-small"

SET = {
    "name": "t", "title": "test set",
    "source": {"document": "doc", "version": "1", "clause": "c"},
    "requirements": [
        {"id": "lat", "kpi": "cp.latency_ms", "op": "<=", "value": 10.0, "unit": "ms", "statistic": "max"},
        {"id": "rel", "kpi": "cp.reliability", "op": ">=", "value": 90.0, "unit": "%", "statistic": "value"},
        {"id": "dl", "kpi": "download.latency_ms", "op": "<=", "range": [500, 1000], "unit": "ms"},
        {"id": "size", "kpi": "download.data_size_mb", "op": ">=", "range": [2, 40], "unit": "MB"},
        {"id": "rate", "kpi": "download.data_rate_mbps", "op": ">=", "value": 100, "unit": "Mbps",
         "statistic": "min"},
    ],
    "consistency": [{"size": "size", "latency": "dl", "rate": "rate"}],
}


def rows():
    return {r.id: r for r in parse_requirement_set(copy.deepcopy(SET)).requirements}


@pytest.mark.parametrize("x, verdict", [(10.0, PASS), (9.999, PASS), (10.001, FAIL), (0.0, PASS), (1e9, FAIL)])
def test_upper_limit_at_and_around_the_threshold(x, verdict):
    assert judge(rows()["lat"], Measurement(np.array([1.0, x]), None, 2)).verdict == (
        verdict if x >= 1.0 else PASS)


@pytest.mark.parametrize("x, verdict", [(100.0, PASS), (100.001, PASS), (99.999, FAIL), (1000.0, PASS)])
def test_lower_limit_at_and_around_the_threshold(x, verdict):
    assert judge(rows()["rate"], Measurement(np.array([x, 2000.0]), None, 2)).verdict == verdict


@pytest.mark.parametrize("x, verdict, other", [(500.0, PASS, "meets"), (499.0, PASS, "meets"),
                                               (500.5, FAIL, "meets"), (1000.0, FAIL, "meets"),
                                               (1000.5, FAIL, "misses")])
def test_a_latency_range_is_judged_at_its_strict_low_end_and_reported_at_both(x, verdict, other):
    v = judge(rows()["dl"], Measurement(np.array([x]), None, 1))
    assert v.verdict == verdict
    assert v.other_end.startswith(other) and "1000" in v.other_end


@pytest.mark.parametrize("x, verdict, other", [(40.0, PASS, "meets"), (39.9, FAIL, "meets"), (2.0, FAIL, "meets"),
                                               (1.9, FAIL, "misses")])
def test_a_size_range_is_judged_at_its_strict_high_end(x, verdict, other):
    v = judge(rows()["size"], Measurement(np.array([x]), None, 1))
    assert v.verdict == verdict and v.other_end.startswith(other)


def test_not_measured_is_never_a_pass():
    r = rows()
    for m in (None, Measurement(), Measurement(np.zeros(0), None, 0, "no capacity probe ran")):
        v = judge(r["rate"], m)
        assert v.verdict == NOT_MEASURED
    assert "no capacity probe ran" in judge(r["rate"], Measurement(note="no capacity probe ran")).reason
    only_missing = check([parse_requirement_set(copy.deepcopy(SET))], {})
    assert {v.verdict for v in only_missing} == {NOT_MEASURED}
    assert exit_code(only_missing) == 1  # a requested row that was not measured is not a pass
    one_fail = check([parse_requirement_set(copy.deepcopy(SET))],
                     {"cp.latency_ms": Measurement(np.array([11.0]), None, 1)})
    assert exit_code(one_fail) == 1


def test_the_papers_model_transfer_row_is_not_consistent_and_ts22261_is():
    sets = {s.name: s for s in shipped_sets()}
    c = consistency(sets["tr22874-model-transfer"])
    lenient = next(x for x in c if x["latency_end"] == "lenient")
    assert not lenient["consistent"]
    assert lenient["needed_mbps"] == pytest.approx(320.0) and lenient["fits_mb"] == pytest.approx(12.5)
    assert all(x["consistent"] for x in consistency(sets["ts22261-model-download"]))


@pytest.mark.parametrize("mutate, where", [
    (lambda d: d["requirements"][0].update(valeu=3), "requirements[0].valeu"),
    (lambda d: d["requirements"][0].pop("op"), "requirements[0].op"),
    (lambda d: d["requirements"][1].update(confidence=0.4), "requirements[1].confidence"),
    (lambda d: d["requirements"][0].update(confidence=0.99), "requirements[0].confidence"),
    (lambda d: d["requirements"][0].update(op="within"), "requirements[0].op"),
    (lambda d: d["requirements"][0].update(applies_if={"kpi": "cp.latency_ms", "op": ">="}),
     "requirements[0].applies_if.statistic"),
    (lambda d: d["requirements"][0].update(applies_if={"kpi": "x", "statistic": "max", "op": ">=", "value": 1}),
     "requirements[0].applies_if.kpi"),
    (lambda d: d["consistency"][0].update(tolerance_mbps=5), "consistency[0].tolerance_mbps"),
    (lambda d: d["consistency"][0].update(size_mb=5), "consistency[0].size"),
    (lambda d: d["consistency"][0].update(tolerence_mbps=5), "consistency[0].tolerence_mbps"),
    (lambda d: d["requirements"][0].update(kpi="cp.jitter"), "requirements[0].kpi"),
    (lambda d: d["requirements"][0].update(unit="s"), "requirements[0].unit"),
    (lambda d: d["requirements"][0].update(op="=="), "requirements[0].op"),
    (lambda d: d["requirements"][0].update(statistic="p95"), "requirements[0].statistic"),
    (lambda d: d["requirements"][2].update(range=[1000, 500]), "requirements[2].range"),
    (lambda d: d["requirements"][2].update(value=3), "requirements[2].value"),
    (lambda d: d["requirements"].append(dict(d["requirements"][0])), "requirements[5].id"),
    (lambda d: d["consistency"][0].update(rate="lat"), "consistency[0].rate"),
    (lambda d: d["source"].pop("clause"), "source.clause"),
])
def test_requirement_files_are_validated(mutate, where):
    data = copy.deepcopy(SET)
    mutate(data)
    with pytest.raises(ProfileError) as exc:
        parse_requirement_set(data, source="mine.yaml")
    assert f"mine.yaml: {where}" in str(exc.value)


def test_shipped_sets_load_with_sources_and_paper_references():
    sets = {s.name: s for s in shipped_sets()}
    assert {"tr22886-ssms", "tr22874-model-transfer", "ts22261-model-download", "control-loop"} <= set(sets)
    ssms = {r.id: r for r in sets["tr22886-ssms"].requirements}
    assert ssms["ssms.latency"].threshold == 10.0 and ssms["ssms.latency"].paper["value"] == 8.51
    assert "Table 7.10.1-2" in sets["ts22261-model-download"].source["clause"]


def test_measure_the_recorded_run_folder():
    m = measure_run(RUN)
    assert m["cp.latency_ms"].samples > 20 and 5.0 < m["cp.latency_ms"].stat("p50") < 12.0
    assert 80.0 <= m["cp.reliability"].value <= 100.0
    assert m["download.data_size_mb"].stat("max") == pytest.approx(0.3119, abs=1e-3)
    assert m["link.wifi_capacity_mbps"].measured and m["control.deadline_misses"].samples == 90


def test_cli_exit_codes_formats_and_overrides(tmp_path, capsys):
    assert main(["kpi", "check", str(RUN)]) == 1  # the 0.31 MB agent misses the model-size rows
    out = capsys.readouterr().out
    assert "not consistent" not in out and "12.5 MB fit in 1000 ms" in out
    assert main(["kpi", "check", str(RUN), "--format", "json"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert data["exit_code"] == 1 and {v["verdict"] for v in data["verdicts"]} <= set(VERDICTS)
    assert main(["kpi", "check", str(RUN), "--format", "csv", "--only", "tr22886-ssms"]) in (0, 1)
    csv_text = capsys.readouterr().out
    assert csv_text.splitlines()[0].startswith("set,id,kpi") and len(csv_text.splitlines()) == 4
    # a user set replaces the shipped size rows by id
    user = copy.deepcopy(SET)
    user["name"] = "mine"
    user["requirements"] = [{"id": "transfer.data_size", "kpi": "download.data_size_mb", "op": ">=", "value": 0.1,
                             "unit": "MB"}]
    user.pop("consistency")
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(user), encoding="utf-8")
    assert main(["kpi", "check", str(RUN), "--requirements", str(path), "--only", "mine", "--format", "json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["verdicts"]
    assert row["id"] == "transfer.data_size" and row["verdict"] == PASS
    # bad input: exit 2 with one line
    assert main(["kpi", "check", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
    path.write_text("name: x\n", encoding="utf-8")
    assert main(["kpi", "check", str(RUN), "--requirements", str(path)]) == 2


# ----------------------------------------------------------------------------- defect 3: tables refuse

def test_a_row_without_op_is_refused_not_judged_as_at_least():
    data = copy.deepcopy(SET)
    data["requirements"][0].pop("op")  # cp.latency_ms <= 10 ms; once judged as >= 10 ms
    with pytest.raises(ProfileError) as exc:
        parse_requirement_set(data, source="mine.yaml")
    assert "mine.yaml: requirements[0].op" in str(exc.value) and "is required" in str(exc.value)


def test_a_misspelt_value_key_is_named_as_an_unknown_key():
    data = copy.deepcopy(SET)
    data["requirements"][0]["valeu"] = data["requirements"][0].pop("value")
    with pytest.raises(ProfileError) as exc:
        parse_requirement_set(data, source="mine.yaml")
    text = str(exc.value)
    assert "mine.yaml: requirements[0].valeu" in text and "unknown key" in text
    assert "exactly one of" not in text


def test_a_duplicate_key_in_a_requirement_file_is_refused(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text(yaml.safe_dump(SET, sort_keys=False).replace("value: 10.0", "value: 10.0\n  value: 100.0", 1),
                    encoding="utf-8")
    assert path.read_text(encoding="utf-8").count("value: 100.0") == 1
    with pytest.raises(ProfileError) as exc:
        load_requirement_set(path)
    text = str(exc.value)
    assert str(path) in text and "value" in text and "line" in text


def _set_with_rate(rate_mbps: float, **tolerance) -> dict:
    data = {"name": "c", "source": {"document": "d", "version": "1", "clause": "c"}, "requirements": [
        {"id": "lat", "kpi": "download.latency_ms", "op": "<=", "value": 1000.0, "unit": "ms"},
        {"id": "rate", "kpi": "download.data_rate_mbps", "op": ">=", "value": rate_mbps, "unit": "Mbps"}],
        "consistency": [{"size_mb": 138.0, "latency": "lat", "rate": "rate", **tolerance}]}
    return data


def test_consistency_hides_no_tolerance():
    (exact,) = consistency(parse_requirement_set(_set_with_rate(1100.0)))
    assert exact["needed_mbps"] == pytest.approx(1104.0)
    assert not exact["consistent"] and "not 1100 Mbps" in exact["text"]  # 1104 > 1100: no hidden 1 %
    (stated,) = consistency(parse_requirement_set(_set_with_rate(1100.0, tolerance_mbps=50.0,
                                                                 tolerance_why="two significant digits")))
    assert stated["consistent"] and "tolerance of 50 Mbps (two significant digits)" in stated["text"]
    sets = {s.name: s for s in shipped_sets()}
    image = next(c for c in consistency(sets["ts22261-model-download"]) if c["size_mb"] == 138.0)
    assert image["consistent"] and image["tolerance_mbps"] == 50.0 and "significant digits" in image["text"]


# ----------------------------------------------------------------------------- defect 5: sourced levels

def test_ts22261_rows_are_the_table_as_its_text_states_them():
    ts = {r.id: r for r in {s.name: s for s in shipped_sets()}["ts22261-model-download"].requirements}
    assert {s.name: s for s in shipped_sets()}["ts22261-model-download"].source["clause"] == "7.10.1, Table 7.10.1-2"
    # the reliability is of transmitting the weight factors and the topology, not the share of downloads
    assert all(r.kpi != "download.reliability" for r in ts.values())
    assert (ts["image.weights_reliability"].kpi, ts["image.weights_reliability"].threshold) == (
        "download.weights_reliability", 99.9)
    assert (ts["image.topology_reliability"].kpi, ts["image.topology_reliability"].threshold) == (
        "download.topology_reliability", 99.999)
    # the availability column, for both rows the copy gives it
    for row in ("image", "speech"):
        r = ts[f"{row}.service_availability"]
        assert (r.kpi, r.threshold, r.op) == ("download.service_availability", 99.999, ">=")
    # each row is stated for its model size; the third row is there and never judged
    assert {r.applies_if.value for r in ts.values() if r.applies_if} == {138.0, 80.0}
    assert ts["row3.data_rate"].threshold == 512.0 and ts["row3.latency"].threshold == 1000.0
    assert ts["row3.data_rate"].not_applicable and ts["row3.latency"].not_applicable
    v = check([{s.name: s for s in shipped_sets()}["ts22261-model-download"]], measure_run(RUN), run_context(RUN))
    assert {x.requirement.id for x in v if x.verdict == NOT_APPLICABLE} == set(ts)  # a 0.31 MB driving agent


def test_a_ts22261_row_is_judged_on_a_run_that_downloaded_a_model_of_its_size():
    ts = {r.id: r for r in {s.name: s for s in shipped_sets()}["ts22261-model-download"].requirements}
    big = {"download.data_size_mb": Measurement(np.array([150.0]), None, 1),
           "download.latency_ms": Measurement(np.array([900.0]), None, 1),
           "download.data_rate_mbps": Measurement(np.array([1333.0]), None, 1)}
    assert judge(ts["image.latency"], big["download.latency_ms"], RunContext(), big).verdict == PASS
    assert judge(ts["image.data_rate"], big["download.data_rate_mbps"], RunContext(), big).verdict == PASS
    assert judge(ts["image.service_availability"], None, RunContext(), big).verdict == NOT_MEASURED
    small = dict(big, **{"download.data_size_mb": Measurement(np.array([12.0]), None, 1)})
    v = judge(ts["image.latency"], small["download.latency_ms"], RunContext(), small)
    assert v.verdict == NOT_APPLICABLE and "138 MB" in v.reason and "12 MB" in v.reason
    unknown = judge(ts["image.latency"], big["download.latency_ms"], RunContext(), {})
    assert unknown.verdict == NOT_MEASURED  # cannot tell whether the row applies: never a pass


def test_control_loop_cites_sec_v_c_and_marks_its_thresholds_derived(capsys):
    cl = {s.name: s for s in shipped_sets()}["control-loop"]
    assert "V-C" in cl.source["clause"] and "IV-C" not in json.dumps(cl.source) + cl.title
    assert all(r.derived for r in cl.requirements)
    v = check([cl], measure_run(RUN), run_context(RUN))
    assert {x.row()["basis"] for x in v} == {"derived"} and all(x.row()["derived"] for x in v)
    table = format_table(v, [])
    assert "<= 100 ms *" in table and "derived thresholds" in table and "every 100 ms" in table
    assert main(["kpi", "check", str(RUN), "--only", "control-loop", "--format", "json"]) in (0, 1)
    rows = json.loads(capsys.readouterr().out)["verdicts"]
    assert {r["basis"] for r in rows} == {"derived"}


@pytest.mark.parametrize("x, verdict", [(12.0, PASS), (2.0, PASS), (40.0, PASS), (0.3119, FAIL), (41.0, FAIL)])
def test_the_model_transfer_size_row_asks_for_a_model_in_2_to_40_mb(x, verdict):
    size = {r.id: r for r in {s.name: s for s in shipped_sets()}["tr22874-model-transfer"].requirements}[
        "transfer.data_size"]
    assert judge(size, Measurement(np.array([x]), None, 1)).verdict == verdict
    assert judge(size, Measurement(np.array([12.0, x]), None, 2)).verdict == verdict


# ----------------------------------------------------------------------------- reliability from few samples

def _rel(value: float, confidence: float | None = None):
    row = {"id": "rel", "kpi": "download.weights_reliability", "op": ">=", "value": value, "unit": "%"}
    if confidence is not None:
        row["confidence"] = confidence
    return parse_requirement_set({"name": "r", "source": {"document": "d", "version": "1", "clause": "c"},
                                  "requirements": [row]}).requirements[0]


def test_one_download_can_never_pass_a_99_9_percent_reliability():
    v = judge(_rel(99.9), Measurement(np.array([100.0]), 100.0, 1, "1 of 1 weight transmissions"))
    assert v.verdict == NOT_SHOWN and exit_code([v]) == 1
    assert "not enough samples to show 99.9 %" in v.reason and "2995" in v.reason
    assert v.judged == pytest.approx(5.0)  # 0 failures in 1 trial shows >= 5 % at 95 %: (1 - 0.95) ** (1 / 1)


def test_zero_failures_show_p_only_from_ln_alpha_over_ln_p_trials():
    # with n of n successes the one-sided lower bound is (1 - c) ** (1 / n): >= p iff n >= ln(1 - c) / ln(p)
    for p, c in ((0.999, 0.95), (0.9, 0.95), (0.99999, 0.99), (0.999, 0.5 + 1e-9)):
        n = trials_to_show(p, c)
        assert n == math.ceil(math.log(1 - c) / math.log(p))
        assert clopper_pearson(n, n, c)[0] >= p > clopper_pearson(n - 1, n - 1, c)[0]
        assert clopper_pearson(n, n, c)[0] == pytest.approx((1 - c) ** (1 / n))
    assert trials_to_show(0.999, 0.95) == 2995 and trials_to_show(1.0, 0.95) is None
    assert judge(_rel(99.9), Measurement(np.array([100.0]), 100.0, 2995)).verdict == PASS
    assert judge(_rel(99.9), Measurement(np.array([100.0]), 100.0, 2994)).verdict == NOT_SHOWN
    assert judge(_rel(100.0), Measurement(np.array([100.0]), 100.0, 10 ** 6)).verdict == NOT_SHOWN


def test_a_reliability_shown_to_miss_fails_and_the_bounds_match_the_beta_quantiles():
    from scipy.stats import beta

    lo, hi = clopper_pearson(90, 100, 0.95)
    assert lo == pytest.approx(beta.ppf(0.05, 90, 11)) and hi == pytest.approx(beta.ppf(0.95, 91, 10))
    # 90 of 100 can lie no higher than ~94.6 % at 95 %: shown to miss 99.9 %, and 90 % not shown
    v = judge(_rel(99.9), Measurement(np.array([90.0]), 90.0, 100))
    assert v.verdict == FAIL and "misses" in v.reason
    assert judge(_rel(90.0), Measurement(np.array([90.0]), 90.0, 100)).verdict == NOT_SHOWN
    assert judge(_rel(90.0), Measurement(np.array([99.0]), 99.0, 100)).verdict == PASS  # lower ~95.3 %
    # a higher confidence asks for more: 59 of 59 shows 95 % at 95 % confidence, not at 99 %
    assert judge(_rel(95.0), Measurement(np.array([100.0]), 100.0, 59)).verdict == PASS
    assert judge(_rel(95.0, 0.99), Measurement(np.array([100.0]), 100.0, 59)).verdict == NOT_SHOWN


def test_the_recorded_runs_cp_reliability_is_judged_on_its_lower_bound():
    ssms = {r.id: r for r in {s.name: s for s in shipped_sets()}["tr22886-ssms"].requirements}
    m = measure_run(RUN)["cp.reliability"]
    v = judge(ssms["ssms.reliability"], m, run_context(RUN))
    n, x = m.samples, round(m.value / 100 * m.samples)
    assert v.judged == pytest.approx(100 * clopper_pearson(x, n, 0.95)[0]) and v.judged < m.value
    assert v.verdict == (PASS if v.judged >= 90.0 else NOT_SHOWN) and f"{x} of {n}" in v.reason


# ----------------------------------------------------------------------------- not applicable

def test_every_kpi_says_what_a_run_needs_for_its_rows_to_apply():
    assert set(KPI_NEEDS) == set(KPIS)


def test_rows_a_scenario_does_not_have_are_not_applicable_with_the_reason():
    plan = json.loads((RUN / "plan.json").read_text(encoding="utf-8"))
    # the recorded run downloads, probes and drives with its agent; its CP is object lists, not sensor data
    assert set(run_context(RUN).lacks) == {"sensor_stream"}
    no_agents = copy.deepcopy(plan)
    for rsu in no_agents["rsus"].values():
        rsu["agents_source"] = None
    no_probe = copy.deepcopy(plan)
    no_probe["cp"]["probe_seconds"] = 0.0
    sets = shipped_sets()
    m = {k: v for k, v in measure_run(RUN).items() if not k.startswith("download.")}
    v = check(sets, m, RunContext.from_plan(no_agents, local_agent_steps=29))
    dl = [x for x in v if x.requirement.kpi.startswith("download.")]
    assert dl and {x.verdict for x in dl} == {NOT_APPLICABLE}
    assert all("no agent download" in x.reason for x in dl if not x.requirement.not_applicable)
    assert exit_code(v) == 0  # every row that applies passes; the rows that do not apply are no failure
    assert check(sets, m, None)[2].verdict == NOT_MEASURED  # without the context a missing download is missing
    capacity = parse_requirement_set({**copy.deepcopy(SET), "requirements": [
        {"id": "cap", "kpi": "link.wifi_capacity_mbps", "op": ">=", "value": 25, "unit": "Mbps", "statistic": "value"}],
        "consistency": []})
    (probe,) = check([capacity], measure_run(RUN), RunContext.from_plan(no_probe, 29))
    assert probe.verdict == NOT_APPLICABLE and "capacity probe" in probe.reason


def test_inference_rows_do_not_apply_to_a_run_no_local_agent_drove(tmp_path):
    import pandas as pd

    run = tmp_path / "run"
    shutil.copytree(RUN, run)
    path = run / "tables" / "cav_state" / "cav-1.parquet"
    state = pd.read_parquet(path)
    assert (state["mode"] == "local").sum() > 0
    state["mode"] = "conventional"
    state["inference_ms"] = float("nan")
    state.to_parquet(path, index=False)
    cl = {s.name: s for s in shipped_sets()}["control-loop"]
    v = {x.requirement.id: x for x in check([cl], measure_run(run), run_context(run))}
    assert v["control.inference"].verdict == NOT_APPLICABLE and "local agent" in v["control.inference"].reason
    assert v["control.deadlines"].verdict == PASS  # the world's steps are in every run
    assert exit_code(list(v.values())) == 0


def test_verdict_rows_say_what_their_samples_measured():
    v = {x.requirement.id: x.row() for x in check(shipped_sets(), measure_run(RUN), run_context(RUN))}
    assert v["ssms.peak_data_rate"]["measured_what"] == measure_run(RUN)["cp.data_rate_mbps"].note


# ---------------------------------------------------------------------------- SSMS: which traffic a row judges

def _ssms() -> dict:
    return {r.id: r for r in {s.name: s for s in shipped_sets()}["tr22886-ssms"].requirements}


def test_the_ssms_rate_row_does_not_apply_to_object_lists_and_says_why():
    """The recorded run's CP is object lists (~0.02 Mbit/s): it cannot tell whether 25 Mbps of sensor data is
    carried, so the row is not applicable, with the reason; the probed link capacity is shown beside it."""
    v = {x.requirement.id: x for x in check(shipped_sets(), measure_run(RUN), run_context(RUN))}
    rate = v["ssms.peak_data_rate"]
    assert rate.requirement.kpi == "cp.data_rate_mbps" and rate.verdict == NOT_APPLICABLE
    assert rate.reason.startswith("object lists at 0.019 Mbit/s: this row is judged by a run that streams "
                                  "sensor data") and "profiles/scenarios/ssms-load.yaml" in rate.reason
    assert rate.information.startswith("link.wifi_capacity_mbps 28.24 Mbps (link capacity: the saturating probe")
    # the latency and reliability rows are judged, and say they measured object lists
    for rid in ("ssms.latency", "ssms.reliability"):
        assert v[rid].verdict == PASS and "object lists (252 B) at 0.0192 Mbit/s offered" in v[rid].what
    text = format_table(list(v.values()), [])
    assert "measured: one-way, publish call to receipt: object lists (252 B)" in text
    assert "information, not judged: link.wifi_capacity_mbps 28.24 Mbps" in text


@pytest.mark.parametrize("peak, verdict", [(25.00032, PASS), (25.0, PASS), (24.99, FAIL), (0.0, FAIL)])
def test_the_ssms_rate_row_judges_a_sensor_stream_on_its_peak_window(peak, verdict):
    plan = json.loads((RUN / "plan.json").read_text(encoding="utf-8"))
    plan["cp"]["mode"] = "raw"
    context = RunContext.from_plan(plan, 29)
    assert "sensor_stream" not in context.lacks
    m = Measurement(np.array([peak * 0.9, peak, peak * 0.95]), peak * 0.95, 3, "sensor data frames")
    v = judge(_ssms()["ssms.peak_data_rate"], m, context, {"cp.data_rate_mbps": m})
    assert v.verdict == verdict and v.judged == peak and v.what == "sensor data frames"
    assert v.information == "link.wifi_capacity_mbps not measured"  # no probe measurement given


def test_the_capacity_probe_is_link_capacity_under_its_own_name():
    assert "link.wifi_capacity_mbps" in KPIS and "cp.peak_data_rate_mbps" not in KPIS
    assert KPI_NEEDS["link.wifi_capacity_mbps"] == "probe" and KPI_NEEDS["cp.data_rate_mbps"] == "sensor_stream"
    cap = measure_run(RUN)["link.wifi_capacity_mbps"]
    assert cap.value == pytest.approx(28.2414, abs=1e-3) and "link capacity" in cap.note and "not CP" in cap.note
    assert all(r.kpi != "link.wifi_capacity_mbps" for s in shipped_sets() for r in s.requirements)  # no verdict
    old = copy.deepcopy(SET)
    old["requirements"][0] = {"id": "x", "kpi": "cp.peak_data_rate_mbps", "op": ">=", "value": 25, "unit": "Mbps"}
    with pytest.raises(ProfileError) as exc:
        parse_requirement_set(old, source="mine.yaml")
    assert "mine.yaml: requirements[0].kpi" in str(exc.value)
    assert "cp.data_rate_mbps" in str(exc.value) and "link.wifi_capacity_mbps" in str(exc.value)


@pytest.mark.parametrize("info, why", [
    ("link.wifi_capacity_mbps", "a list of distinct KPI names"),
    (["link.capacity"], "not a KPI a run measures"),
    (["cp.latency_ms"], "the KPI the row judges"),
    (["link.wifi_capacity_mbps", "link.wifi_capacity_mbps"], "distinct"),
])
def test_information_kpis_are_validated(info, why):
    data = copy.deepcopy(SET)
    data["requirements"][0]["information"] = info
    with pytest.raises(ProfileError) as exc:
        parse_requirement_set(data, source="mine.yaml")
    assert "mine.yaml: requirements[0].information" in str(exc.value) and why in str(exc.value)


def test_a_real_run_at_25_mbps_is_judged_on_its_sensor_stream(tmp_path, capsys):
    """``ldt run ssms-load`` streams raw frames at 25 Mbit/s; ``ldt kpi check`` judges the SSMS rows on that
    stream (pass or fail: the figures are what the emulated Wi-Fi link delivered)."""
    out = tmp_path / "run"
    assert main(["run", "ssms-load", "--duration", "8", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    code = main(["kpi", "check", str(out), "--format", "json", "--only", "tr22886-ssms"])
    data = json.loads(capsys.readouterr().out)
    assert code == data["exit_code"] and data["complete"]
    v = {x["id"]: x for x in data["verdicts"]}
    rate = v["ssms.peak_data_rate"]
    assert rate["kpi"] == "cp.data_rate_mbps" and rate["verdict"] in (PASS, FAIL) and rate["measured_n"] > 0
    assert "sensor data frames (312,584 B) at" in rate["measured_what"]
    offered = float(rate["measured_what"].split(" B) at ")[1].split(" Mbit/s offered")[0])
    assert offered > 20.0  # 25 Mbit/s less the frames a late world step did not make
    assert rate["information"].startswith("link.wifi_capacity_mbps ")
    for rid in ("ssms.latency", "ssms.reliability"):
        assert "sensor data frames (312,584 B)" in v[rid]["measured_what"]
    print({k: (x["verdict"], x["judged"], x["reason"]) for k, x in v.items()}, rate["information"])
