"""KPI conformance: verdicts at the thresholds, not-measured handling, requirement files, the CLI."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from testbed.cli import main
from testbed.errors import ProfileError
from testbed.kpi.check import FAIL, NOT_MEASURED, PASS, check, consistency, exit_code, judge
from testbed.kpi.measure import Measurement, measure_run
from testbed.kpi.requirements import parse_requirement_set, shipped_sets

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


@pytest.mark.parametrize("x, verdict", [(90.0, PASS), (90.001, PASS), (89.999, FAIL), (100.0, PASS)])
def test_lower_limit_at_and_around_the_threshold(x, verdict):
    assert judge(rows()["rel"], Measurement(np.array([x]), x, 100)).verdict == verdict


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
    assert exit_code(only_missing) == 0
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
    assert sets["ts22261-model-download"].source["clause"] == "Table 7.10.1-2"


def test_measure_the_recorded_run_folder():
    m = measure_run(RUN)
    assert m["cp.latency_ms"].samples > 20 and 5.0 < m["cp.latency_ms"].stat("p50") < 12.0
    assert 80.0 <= m["cp.reliability"].value <= 100.0
    assert m["download.data_size_mb"].stat("max") == pytest.approx(0.3119, abs=1e-3)
    assert m["cp.peak_data_rate_mbps"].measured and m["control.deadline_misses"].samples == 90


def test_cli_exit_codes_formats_and_overrides(tmp_path, capsys):
    assert main(["kpi", "check", str(RUN)]) == 1  # the 0.31 MB agent misses the model-size rows
    out = capsys.readouterr().out
    assert "not consistent" not in out and "12.5 MB fit in 1000 ms" in out
    assert main(["kpi", "check", str(RUN), "--format", "json"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert data["exit_code"] == 1 and {v["verdict"] for v in data["verdicts"]} <= {PASS, FAIL, NOT_MEASURED}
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
