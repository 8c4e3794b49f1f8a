"""Verdicts: each requirement row against what the run measured, and each set's consistency.

A row is judged in this order:

1. **not applicable**, with the reason, when the row does not apply to the run:
   its KPI needs something the run's plan does not have (``requirements.KPI_NEEDS``:
   no agent download, no capacity probe, no step driven by a local agent, a CP
   stream of object lists for a sensor-data rate, ..., see ``RunContext``), its
   ``applies_if`` condition is false (a TS 22.261 row stated for a 138 MB model,
   a run that downloaded 12 MB), or the row says so itself (``not_applicable``).
   It neither passes nor fails the exit code.
2. **not measured** when it applies but the run has no sample of its KPI:
   never a pass, and the exit code is not 0.
3. A reliability (a share of trials, ``requirements.PROPORTIONS``) is judged on
   its one-sided Clopper-Pearson bounds at the row's confidence (default 95 %):
   **pass** when the lower bound meets the level, **fail** when the upper bound
   misses it, else **not shown** ("not enough samples to show 99.9 %"): 0
   failures in n trials shows >= p only once n >= ln(1 - confidence) / ln(p),
   2,995 trials for 99.9 %. One download can never show 99.9 %.
4. Otherwise **pass**/**fail**: the statistic of the samples against the
   threshold (a range: its strict end, the other end reported beside it;
   ``within``: every sample in the range).
5. The emulator's own error (``Measurement.emulator``, from the run's
   ``link_timing``, docs/kpi.md) is weighed last, for the KPIs whose samples
   crossed an emulated link: a latency pass or fail whose margin
   |statistic - threshold| is smaller than the error that applies to that
   statistic (``testbed.runs.measure.ERROR_STATISTIC``: p99 against the
   error's p99 of the links crossed, max against its max) is **at risk**; one
   whose error is as large as the threshold itself is **void**: the emulator
   could have made or unmade it. A reliability whose Clopper-Pearson verdict
   changes when the packets the emulator lost by its own fault (kernel drops,
   failed sends) are counted as delivered is **at risk** too. Neither is a
   clean pass or fail (exit 3 when nothing else keeps the code from 0).

Every verdict says what its samples measured (``Verdict.what``, ``measured_what``: the CP
traffic, "sensor data frames (312,504 B) at 25 Mbit/s offered, ..." or "object lists ...")
and shows the row's ``information`` KPIs beside it, unjudged (the probed link capacity beside
the CP data rate).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.kpi.measure import Measurement
from testbed.kpi.requirements import KPI_NEEDS, KPIS, Requirement, RequirementSet
from testbed.runs.measure import EmulatorError, KpiEmulatorError, LinkTiming, measure
from testbed.runs.reader import open_run
from testbed.runs.tables import read_table

__all__ = [
    "AT_RISK",
    "FAIL",
    "NOT_APPLICABLE",
    "NOT_MEASURED",
    "NOT_SHOWN",
    "PASS",
    "VERDICTS",
    "VOID",
    "RunContext",
    "Verdict",
    "check",
    "clopper_pearson",
    "consistency",
    "counts",
    "exit_code",
    "emulator_lines",
    "format_csv",
    "format_emulator_csv",
    "format_json",
    "format_table",
    "judge",
    "run_context",
    "trials_to_show",
]

PASS, FAIL, NOT_SHOWN, NOT_MEASURED, NOT_APPLICABLE = "pass", "fail", "not shown", "not measured", "not applicable"
AT_RISK, VOID = "at risk", "void"
VERDICTS = (PASS, FAIL, AT_RISK, VOID, NOT_SHOWN, NOT_MEASURED, NOT_APPLICABLE)
#: verdicts that keep the exit code from 0: a requirement not shown to hold is not a pass (exit 1)
NOT_PASSING = (FAIL, NOT_SHOWN, NOT_MEASURED)
#: verdicts the emulator's own error decided: no clean pass either (exit 3 when no row is NOT_PASSING)
EMULATOR_DECIDED = (AT_RISK, VOID)


@dataclass(frozen=True)
class RunContext:
    """What the run had, for deciding which rows apply: each need of ``requirements.KPI_NEEDS``
    the run lacks, with the reason (``lacks``); every other need is present."""

    lacks: Mapping[str, str] = field(default_factory=dict)
    source: str = ""

    def reason_lacking(self, need: str) -> str | None:
        return self.lacks.get(need)

    @classmethod
    def from_plan(cls, plan: Any, local_agent_steps: int | None = None, source: str = "",
                  cp_traffic: str = "") -> RunContext:
        """From a run's plan (``plan.json``'s data or a ``testbed.runs.plan.Plan``), the number of
        control steps a local agent drove (None: unknown, the rows then apply) and what its CP carried
        (``testbed.runs.measure.CpTraffic.text``, for the reasons)."""
        rsus = dict(_get(plan, "rsus") or {})
        cavs = dict(_get(plan, "cavs") or {})
        cp = _get(plan, "cp") or {}
        lacks: dict[str, str] = {}
        if not rsus or not cavs:
            lacks["cp"] = "the plan has no RSU sending cooperative perception to a CAV"
        if _get(cp, "mode") != "raw":
            what = cp_traffic or f"CP of mode {_get(cp, 'mode') or 'objects'}"
            lacks["sensor_stream"] = (f"{what}: this row is judged by a run that streams sensor data "
                                      "(cp.mode: raw at the requirement's rate), e.g. "
                                      "profiles/scenarios/ssms-load.yaml")
        probing = [c for c, spec in cavs.items() if _get(spec, "probe")]
        if not float(_get(cp, "probe_seconds") or 0.0) > 0.0 or not probing:
            lacks["probe"] = "the plan runs no capacity probe (cp.probe_seconds is 0 or no CAV probes)"
        serving = [r for r, spec in rsus.items() if _get(spec, "agents_source")]
        if not serving or not cavs:
            lacks["download"] = "no agent download in this scenario (no RSU serves agents to a CAV)"
        elif all(_get(spec, "agent") == "none" for spec in cavs.values()):
            lacks["download"] = "no agent download in this scenario (every CAV has agent: none)"
        if local_agent_steps is not None and local_agent_steps <= 0:
            lacks["local_agent"] = ("no control step was driven by a local agent (no CAV was inside its local "
                                    "driving range with an agent loaded), so there is no inference sample")
        return cls(lacks, source)


def _get(obj: Any, key: str) -> Any:
    return obj.get(key) if isinstance(obj, Mapping) else getattr(obj, key, None)


def run_context(run_dir: str | Path) -> RunContext:
    """The ``RunContext`` of a run folder: its plan.json, the CAV state table for the steps a
    local agent drove (``mode == "local"``), and, for a run whose CP is not a sensor stream,
    what its CP carried (the reason its sensor-data rows do not apply)."""
    run_dir = Path(run_dir)
    plan = json.loads((run_dir / "plan.json").read_text(encoding="utf-8"))
    state = read_table(run_dir, "cav_state")
    steps = int((state["mode"] == "local").sum()) if len(state) and "mode" in state else 0
    traffic = ""
    if (plan.get("cp") or {}).get("mode") != "raw":
        traffic = _compact(measure(open_run(run_dir)).cp_traffic)
    return RunContext.from_plan(plan, steps, source=str(run_dir / "plan.json"), cp_traffic=traffic)


def _compact(t: Any) -> str:
    """"object lists at 0.07 Mbit/s" (the rate delivered in range; offered where nothing arrived)."""
    rate = t.delivered_mbps if t.delivered_mbps else t.offered_mbps
    return t.kind if rate is None else f"{t.kind} at {rate:.2g} Mbit/s"


@dataclass
class Verdict:
    requirement: Requirement
    measured: dict
    judged: float | None
    verdict: str
    reason: str
    other_end: str | None = None
    what: str = ""
    """What the KPI's samples are (the traffic or event measured), from the measurement."""
    information: str = ""
    """The row's ``information`` KPIs as measured, shown beside the verdict and never judged."""
    emulator_error_ms: float | None = None
    """The emulator's error weighed against the judged statistic (ms; None: not weighed)."""
    emulator: str = ""
    """Which error of which links (``KpiEmulatorError.basis``), or "emulator error not measured"; "" for a
    KPI whose samples cross no emulated link."""
    emulator_faults: int | None = None
    """Packets the emulator lost by its own fault on those links (a reliability row)."""
    without_emulator: str | None = None
    """The verdict the samples alone give, where the emulator's error made it at risk or void."""

    def row(self) -> dict[str, Any]:
        r = self.requirement
        return {"set": r.set_name, "id": r.id, "kpi": r.kpi, "requirement": r.text(), "statistic": r.statistic,
                "judged": self.judged, "verdict": self.verdict, "reason": self.reason, "other_end": self.other_end,
                "basis": "derived" if r.derived else "quoted", "derived": r.derived or None,
                "measured_what": self.what or None, "information": self.information or None,
                "emulator_error_ms": self.emulator_error_ms, "emulator_error": self.emulator or None,
                "emulator_faults": self.emulator_faults, "verdict_without_emulator_error": self.without_emulator,
                **{f"measured_{k}": v for k, v in self.measured.items()},
                "paper": None if r.paper is None else r.paper.get("value"),
                "paper_text": None if r.paper is None else r.paper.get("text")}


def _meets(x: float, op: str, threshold: float) -> bool:
    return x >= threshold if op == ">=" else x <= threshold


def clopper_pearson(successes: int, trials: int, confidence: float) -> tuple[float, float]:
    """One-sided Clopper-Pearson bounds of a success probability, each at ``confidence``:
    (lower, upper) with P(p < lower) <= 1 - confidence and likewise above upper (scipy.stats.beta)."""
    from scipy.stats import beta

    if not 0 <= successes <= trials or trials <= 0:
        raise ValueError(f"{successes} successes in {trials} trials")
    a = 1.0 - confidence
    lower = 0.0 if successes == 0 else float(beta.ppf(a, successes, trials - successes + 1))
    upper = 1.0 if successes == trials else float(beta.ppf(confidence, successes + 1, trials - successes))
    return lower, upper


def trials_to_show(p: float, confidence: float) -> int | None:
    """Trials without a failure needed before the lower bound reaches ``p`` (None: never, p >= 1)."""
    if p >= 1.0:
        return None
    if p <= 0.0:
        return 1
    return math.ceil(math.log(1.0 - confidence) / math.log(p) - 1e-12)


def _judge_proportion(req: Requirement, m: Measurement, stats: dict) -> Verdict:
    n = int(m.samples)
    share = m.stat("value")
    if share is None or n <= 0:
        return Verdict(req, stats, None, NOT_MEASURED, f"no overall share of {req.kpi} over its trials")
    return _proportion_verdict(req, _successes(share, n), n, stats)


def _successes(share_pct: float, n: int) -> int:
    return round(share_pct / 100.0 * n)


def _proportion_verdict(req: Requirement, x: int, n: int, stats: dict) -> Verdict:
    """The Clopper-Pearson verdict of ``x`` successes in ``n`` trials."""
    share = 100.0 * x / n
    p = req.threshold / 100.0
    c = req.confidence
    lo, hi = clopper_pearson(x, n, c)
    obs = f"{share:.4g} % ({x} of {n})"
    at = f"at {c * 100:g} % confidence (Clopper-Pearson)"
    if lo >= p:
        return Verdict(req, stats, lo * 100, PASS, f"{obs}: >= {lo * 100:.4g} % {at}, meets >= {req.threshold:g} %")
    if hi < p:
        return Verdict(req, stats, hi * 100, FAIL, f"{obs}: <= {hi * 100:.4g} % {at}, misses >= {req.threshold:g} %")
    need = trials_to_show(p, c)
    more = ("no number of trials shows 100 %" if need is None else
            f"0 failures in {need} trials would show it")
    return Verdict(req, stats, lo * 100, NOT_SHOWN,
                   f"not enough samples to show {req.threshold:g} %: {obs} shows only >= {lo * 100:.4g} % {at} "
                   f"({more})")


def _applicability(req: Requirement, context: RunContext | None,
                    measured: Mapping[str, Measurement] | None) -> tuple[str | None, str | None]:
    """(verdict, reason) when the row is not judged on the samples: not applicable, or not
    measured because the run cannot tell whether it applies; (None, None) to judge it."""
    if req.not_applicable:
        return NOT_APPLICABLE, req.not_applicable
    need = KPI_NEEDS[req.kpi]
    if context is not None and context.reason_lacking(need):
        return NOT_APPLICABLE, context.reason_lacking(need)
    cond = req.applies_if
    if cond is None or measured is None:
        return None, None
    cm = measured.get(cond.kpi)
    x = cm.stat(cond.statistic) if cm is not None and cm.measured else None
    stated = f"the row is stated for {cond.describe()}" + (f" ({cond.text})" if cond.text else "")
    if x is None:
        return NOT_MEASURED, f"{stated}; the run has no sample of {cond.kpi} to tell whether it applies"
    if not _meets(x, cond.op, cond.value):
        return NOT_APPLICABLE, f"{stated}; this run's {cond.statistic} is {x:.4g} {KPIS[cond.kpi]}"
    return None, None


def _information(req: Requirement, measured: Mapping[str, Measurement] | None) -> str:
    """Each ``information`` KPI of the row as the run measured it, with what it measured."""
    parts = []
    for kpi in req.information:
        m = (measured or {}).get(kpi)
        x = m.stat("value") if m is not None and m.measured else None
        if x is None and m is not None and m.measured:
            x = m.stat("mean")
        note = f" ({m.note})" if m is not None and m.note else ""
        parts.append(f"{kpi} {'not measured' if x is None else f'{x:.4g} {KPIS[kpi]}'}{note}")
    return "; ".join(parts)


def judge(req: Requirement, m: Measurement | None, context: RunContext | None = None,
          measured: Mapping[str, Measurement] | None = None) -> Verdict:
    """The verdict of one row on its KPI's measurement ``m``; ``context`` and the run's other
    measurements (``measured``, for ``applies_if``) decide whether it applies at all."""
    v = _judge(req, m, context, measured)
    v.information = _information(req, measured)
    if m is not None and m.emulator is not None:
        _weigh_emulator(v, req, m, m.emulator)
    return v


def _weigh_emulator(v: Verdict, req: Requirement, m: Measurement, e: KpiEmulatorError) -> None:
    """Make ``v`` at risk or void where the emulator's own error could have decided it (module docstring, 5)."""
    if v.verdict not in (PASS, FAIL, NOT_SHOWN):
        return  # nothing judged on the samples
    v.emulator = e.basis(req.statistic) if e.measured else e.note
    if not e.measured:
        return
    if e.note:
        v.emulator += f" ({e.note})"
    if req.is_proportion:
        _weigh_faults(v, req, m, e)
        return
    if v.verdict == NOT_SHOWN or v.judged is None:
        return
    if req.op == "within":
        lo, hi = req.range
        lo_x, hi_x = m.stat("min"), m.stat("max")
        if lo_x is None or hi_x is None:
            lo_x = hi_x = m.stat("value")
        err, limit = e.error_ms("max"), max(abs(lo), abs(hi))
        margin = min(abs(lo_x - lo), abs(hi_x - hi))
    else:
        err, limit = e.error_ms(req.statistic), abs(req.threshold)
        margin = abs(v.judged - req.threshold)
    if err is None:
        v.emulator = (f"emulator error not measured: no actual - scheduled egress on the links crossed (no packet "
                      f"delivered, or a log without scheduled egress; {v.emulator.removeprefix('emulator error ')})")
        return
    v.emulator_error_ms = err
    unit = req.unit
    if err >= limit:
        v.without_emulator, v.verdict = v.verdict, VOID
        v.reason = (f"void: the {v.emulator}, {err:.4g} {unit}, is as large as the threshold {limit:g} {unit} "
                    f"itself (the samples alone: {v.without_emulator}, {v.reason})")
    elif margin < err:
        v.without_emulator, v.verdict = v.verdict, AT_RISK
        v.reason = (f"at risk: {v.reason} by {margin:.4g} {unit}, less than the {v.emulator}, {err:.4g} {unit} "
                    f"(the samples alone: {v.without_emulator})")
    else:
        v.reason += f"; margin {margin:.4g} {unit} >= the {v.emulator}, {err:.4g} {unit}"


def _weigh_faults(v: Verdict, req: Requirement, m: Measurement, e: KpiEmulatorError) -> None:
    """A reliability: at risk when counting the packets the emulator lost by its own fault as delivered
    changes its verdict. One lost datagram loses at most one message, so ``faults`` more successes is the
    most those faults can have taken."""
    n, share = int(m.samples), m.stat("value")
    faults = e.faults
    v.emulator_faults = faults
    kd, se = sum(r.kernel_drops for r in e.links), sum(r.send_errors for r in e.links)
    what = f"{faults} packets the emulator lost by its own fault ({kd} kernel drops, {se} send errors)"
    if share is None or n <= 0:
        return
    x = _successes(share, n)
    if faults == 0 or x >= n:
        v.reason += f"; {what}"
        return
    alt = _proportion_verdict(req, min(n, x + faults), n, v.measured)
    if alt.verdict != v.verdict:
        v.without_emulator, v.verdict = v.verdict, AT_RISK
        v.reason = (f"at risk: {v.reason}; {what}: counted as delivered, it would be {alt.verdict} "
                    f"({alt.reason})")
    else:
        v.reason += f"; {what} cannot change it"


def _judge(req: Requirement, m: Measurement | None, context: RunContext | None,
           measured: Mapping[str, Measurement] | None) -> Verdict:
    stats = m.stats() if m is not None else {"n": 0}
    what = m.note if m is not None else ""
    verdict, why = _applicability(req, context, measured)
    if verdict is not None:
        return Verdict(req, stats, None, verdict, why, what=what)
    if m is None or not m.measured:
        why = (m.note if m is not None and m.note else "the run has no sample of this KPI")
        return Verdict(req, stats, None, NOT_MEASURED, why, what=what)
    if req.is_proportion:
        v = _judge_proportion(req, m, stats)
        v.what = what
        return v
    if req.op == "within":
        lo_x, hi_x = m.stat("min"), m.stat("max")
        if lo_x is None or hi_x is None:
            lo_x = hi_x = m.stat("value")
        lo, hi = req.range
        ok = lo <= lo_x and hi_x <= hi
        span = f"{lo_x:.4g} {req.unit}" if lo_x == hi_x else f"{lo_x:.4g}-{hi_x:.4g} {req.unit}"
        reason = f"samples {span} {'all in' if ok else 'not all in'} {lo:g}-{hi:g} {req.unit}"
        judged = lo_x if lo_x < lo and hi_x <= hi else hi_x  # the sample furthest out
        return Verdict(req, stats, judged, PASS if ok else FAIL, reason, what=what)
    x = m.stat(req.statistic)
    if x is None:
        return Verdict(req, stats, None, NOT_MEASURED, f"no {req.statistic} of {req.kpi}", what=what)
    ok = _meets(x, req.op, req.threshold)
    word = "meets" if ok else "misses"
    reason = f"{req.statistic} {x:.4g} {req.unit} {word} {req.op} {req.threshold:g}"
    other = None
    if req.range is not None:
        o = req.other_end
        other = f"{'meets' if _meets(x, req.op, o) else 'misses'} the other end ({req.op} {o:g} {req.unit})"
        reason += " (the range's strict end)"
    return Verdict(req, stats, x, PASS if ok else FAIL, reason, other, what=what)


def consistency(rs: RequirementSet) -> list[dict[str, Any]]:
    """Does the size fit the latency at the rate? (size * 8 / latency vs the rate, within the
    row's stated tolerance, 0 unless the set gives one and says where it comes from)."""
    rows = {r.id: r for r in rs.requirements}
    out = []
    for c in rs.consistency:
        lat, rate = rows[c["latency"]], rows[c["rate"]]
        if "size" in c:
            size = rows[c["size"]]
            size_mb = max(size.range) if size.range else size.value
        else:
            size_mb = c["size_mb"]
        tol, why = c.get("tolerance_mbps", 0.0), c.get("tolerance_why", "")
        ends = [("lenient", max(lat.range)), ("strict", lat.threshold)] if lat.range else [("", lat.value)]
        for label, lat_ms in ends:
            needed = size_mb * 8 / (lat_ms / 1000.0)
            fits_mb = rate.threshold * (lat_ms / 1000.0) / 8
            ok = needed <= rate.threshold + tol
            head = f"{size_mb:g} MB in {lat_ms:g} ms needs {needed:.0f} Mbps"
            if ok and needed > rate.threshold:
                text = (f"{head}, the rate row gives {rate.threshold:g} Mbps: consistent within the stated tolerance "
                        f"of {tol:g} Mbps ({why})")
            elif ok:
                text = f"{head} <= {rate.threshold:g} Mbps: consistent"
            else:
                text = (f"{head}, not {rate.threshold:g} Mbps" + (f" (+ {tol:g} Mbps tolerance)" if tol else "")
                        + f"; at {rate.threshold:g} Mbps about {fits_mb:.3g} MB fit in {lat_ms:g} ms")
            out.append({"set": rs.name, "latency_end": label, "size_mb": size_mb, "latency_ms": lat_ms,
                        "rate_mbps": rate.threshold, "needed_mbps": needed, "fits_mb": fits_mb, "consistent": ok,
                        "tolerance_mbps": tol, "tolerance_why": why or None, "text": text})
    return out


def check(sets: list[RequirementSet], measured: Mapping[str, Measurement],
          context: RunContext | None = None) -> list[Verdict]:
    """Every row of ``sets`` judged; without a ``context`` every row's needs count as present."""
    return [judge(r, measured.get(r.kpi), context, measured) for s in sets for r in s.requirements]


def counts(verdicts: list[Verdict]) -> dict[str, int]:
    return {k: sum(v.verdict == k for v in verdicts) for k in VERDICTS}


def exit_code(verdicts: list[Verdict]) -> int:
    """0 when every row that applies passes cleanly; 1 when one fails, is not shown or is not measured; 3 when
    none does but a row is at risk or void: the emulator's own error, not the system, decided it (rerun on a
    quieter host). A failure outranks the emulator's doubt: 1 says the system missed a requirement."""
    if any(v.verdict in NOT_PASSING for v in verdicts):
        return 1
    return 3 if any(v.verdict in EMULATOR_DECIDED for v in verdicts) else 0


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.4g}" if isinstance(x, float) else str(x)


def _emu(v: Verdict) -> str:
    """The table's emulator error cell: ms weighed, "not meas." where the run did not measure it, "-" where
    no emulated link is crossed or nothing was judged."""
    if v.emulator_error_ms is not None:
        return f"{v.emulator_error_ms:.3g}"
    if v.emulator_faults is not None:
        return f"{v.emulator_faults} lost"
    return "not meas." if v.emulator.startswith("emulator error not measured") else "-"


#: the emulator section's columns: (row key, header, width)
_EMU_COLS = (("link", "link", 16), ("transport", "tr", 4), ("direction", "dir", 5), ("packets", "packets", 8),
             ("delivered", "delivered", 9), ("emulated_drops", "emul.drop", 9), ("kernel_drops", "kern.drop", 9),
             ("send_errors", "send.err", 8), ("late", "late", 6), ("err_p50_ms", "err p50", 8),
             ("err_p99_ms", "err p99", 8), ("err_max_ms", "err max", 8))


def emulator_lines(emulator: EmulatorError | None) -> list[str]:
    """The check's section on the emulator's own error: per link, direction and transport, actual - scheduled
    egress (ms) and the packets it lost by its own fault, counted apart from the emulated loss."""
    if emulator is None:
        return []
    lines = ["emulator timing error (actual - scheduled egress, ms, per link; kernel drops, send errors and late "
             "packets are the emulator's faults, apart from the emulated loss):"]
    if not emulator.measured:
        return [*lines, f"  {emulator.note}"]
    if not emulator.links:
        return [*lines, "  the run's link_timing table has no row (no link carried traffic)"]
    lines.append("  " + " ".join(f"{h:<{w}}" if k == "link" else f"{h:>{w}}" for k, h, w in _EMU_COLS))
    late_after = sorted({r.late_after_ms for r in emulator.links if math.isfinite(r.late_after_ms)})
    for r in emulator.rows():
        lines.append("  " + " ".join(f"{str(r[k])[:w]:<{w}}" if k == "link" else f"{_f(r[k]):>{w}}"
                                     for k, _, w in _EMU_COLS))
    if late_after:
        lines.append(f"  late: delivered more than {', '.join(f'{x:g}' for x in late_after)} ms after scheduled")
    return lines


def format_table(verdicts: list[Verdict], cons: list[dict], emulator: EmulatorError | None = None) -> str:
    """The verdict table, the derived thresholds, the consistency lines, the emulator's error per link
    (``emulator``: None leaves the section out) and the counts."""
    head = (f"{'set':<24} {'requirement':<22} {'KPI':<30} {'min':>8} {'mean':>8} {'p50':>8} {'p99':>8} {'max':>8} "
            f"{'n':>6} {'emu.err':>9} {'verdict':<14} {'paper':>7}  reason")
    lines = [head, "-" * len(head)]
    for v in verdicts:
        m, r = v.measured, v.requirement
        req = r.text() + (" *" if r.derived else "")
        lines.append(f"{r.set_name[:24]:<24} {req[:22]:<22} {r.kpi[:30]:<30} {_f(m.get('min')):>8} "
                     f"{_f(m.get('mean')):>8} {_f(m.get('p50')):>8} {_f(m.get('p99')):>8} {_f(m.get('max')):>8} "
                     f"{m.get('n', 0):>6} {_emu(v):>9} {v.verdict:<14} {_f(r.paper and r.paper.get('value')):>7}  "
                     f"{v.reason}"
                     + (f"; {v.other_end}" if v.other_end else "")
                     + (f"; measured: {v.what}" if v.what and v.what not in v.reason else "")
                     + (f"; information, not judged: {v.information}" if v.information else ""))
    derived = [v.requirement for v in verdicts if v.requirement.derived]
    if derived:
        lines.append("")
        lines.append("* derived thresholds (the source states no number for them):")
        lines.extend(f"  {r.set_name} {r.id}: {r.derived}" for r in derived)
    if cons:
        lines.append("")
        lines.append("consistency of the requirement rows (size, latency, rate):")
        for c in cons:
            end = f" ({c['latency_end']} latency)" if c["latency_end"] else ""
            lines.append(f"  {c['set']}{end}: {c['text']}")
    emu = emulator_lines(emulator)
    if emu:
        lines.append("")
        lines.extend(emu)
    n = counts(verdicts)
    lines.append("")
    lines.append(", ".join(f"{n[k]} {k}" for k in VERDICTS))
    return "\n".join(lines)


def format_json(verdicts: list[Verdict], cons: list[dict], emulator: EmulatorError | None = None) -> str:
    """The verdict rows, the consistency rows, the counts, the exit code and (``emulator``) the emulator's
    error: ``{"measured": ..., "note": ..., "links": [link_timing rows]}``."""
    data: dict[str, Any] = {"verdicts": [v.row() for v in verdicts], "consistency": cons,
                            "counts": counts(verdicts), "exit_code": exit_code(verdicts)}
    if emulator is not None:
        data["emulator"] = {"measured": emulator.measured, "note": emulator.note or None, "links": emulator.rows()}
    return json.dumps(data, indent=1)


def format_emulator_csv(emulator: EmulatorError) -> str:
    """The emulator's error per link as CSV (the ``link_timing`` columns); only a header when not measured."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LinkTiming.COLUMNS)
    w.writeheader()
    w.writerows(emulator.rows())
    return buf.getvalue()


def format_csv(verdicts: list[Verdict]) -> str:
    rows = [v.row() for v in verdicts]
    buf = io.StringIO()
    if rows:
        names: list[str] = []
        for row in rows:
            names.extend(k for k in row if k not in names)
        w = csv.DictWriter(buf, fieldnames=names)
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()
