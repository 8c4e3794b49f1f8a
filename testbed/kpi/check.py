"""Verdicts: each requirement row against what the run measured, and each set's consistency.

A row passes when its statistic of the samples meets the threshold (a range:
its strict end; the other end is reported beside it), fails when it does not,
and is "not measured" when the run has no sample of its KPI: never a pass.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from typing import Any

from testbed.kpi.measure import Measurement
from testbed.kpi.requirements import Requirement, RequirementSet

__all__ = ["Verdict", "judge", "check", "consistency", "format_table", "format_csv", "format_json", "exit_code"]

PASS, FAIL, NOT_MEASURED = "pass", "fail", "not measured"


@dataclass
class Verdict:
    requirement: Requirement
    measured: dict
    judged: float | None
    verdict: str
    reason: str
    other_end: str | None = None

    def row(self) -> dict[str, Any]:
        r = self.requirement
        return {"set": r.set_name, "id": r.id, "kpi": r.kpi, "requirement": r.text(), "statistic": r.statistic,
                "judged": self.judged, "verdict": self.verdict, "reason": self.reason, "other_end": self.other_end,
                **{f"measured_{k}": v for k, v in self.measured.items()},
                "paper": None if r.paper is None else r.paper.get("value"),
                "paper_text": None if r.paper is None else r.paper.get("text")}


def _meets(x: float, op: str, threshold: float) -> bool:
    return x >= threshold if op == ">=" else x <= threshold


def judge(req: Requirement, m: Measurement | None) -> Verdict:
    if m is None or not m.measured:
        why = (m.note if m is not None and m.note else "the run has no sample of this KPI")
        return Verdict(req, (m.stats() if m is not None else {"n": 0}), None, NOT_MEASURED, why)
    x = m.stat(req.statistic)
    if x is None:
        return Verdict(req, m.stats(), None, NOT_MEASURED, f"no {req.statistic} of {req.kpi}")
    ok = _meets(x, req.op, req.threshold)
    word = "meets" if ok else "misses"
    reason = f"{req.statistic} {x:.4g} {req.unit} {word} {req.op} {req.threshold:g}"
    other = None
    if req.range is not None:
        o = req.other_end
        other = f"{'meets' if _meets(x, req.op, o) else 'misses'} the other end ({req.op} {o:g} {req.unit})"
        reason += " (the range's strict end)"
    return Verdict(req, m.stats(), x, PASS if ok else FAIL, reason, other)


def consistency(rs: RequirementSet) -> list[dict[str, Any]]:
    """Does the largest size fit the latency at the rate? (size * 8 / latency vs the rate)."""
    rows = {r.id: r for r in rs.requirements}
    out = []
    for c in rs.consistency:
        size, lat, rate = rows[c["size"]], rows[c["latency"]], rows[c["rate"]]
        size_mb = max(size.range) if size.range else size.value
        ends = [("lenient", max(lat.range)), ("strict", lat.threshold)] if lat.range else [("", lat.value)]
        for label, lat_ms in ends:
            needed = size_mb * 8 / (lat_ms / 1000.0)
            fits_mb = rate.threshold * (lat_ms / 1000.0) / 8
            ok = needed <= rate.threshold * 1.01
            out.append({"set": rs.name, "latency_end": label, "size_mb": size_mb, "latency_ms": lat_ms,
                        "rate_mbps": rate.threshold, "needed_mbps": needed, "fits_mb": fits_mb, "consistent": ok,
                        "text": (f"{size_mb:g} MB in {lat_ms:g} ms needs {needed:.0f} Mbps"
                                 + (f" <= {rate.threshold:g} Mbps: consistent" if ok else
                                    f", not {rate.threshold:g} Mbps; at {rate.threshold:g} Mbps about "
                                    f"{fits_mb:.3g} MB fit in {lat_ms:g} ms"))})
    return out


def check(sets: list[RequirementSet], measured: dict[str, Measurement]) -> list[Verdict]:
    return [judge(r, measured.get(r.kpi)) for s in sets for r in s.requirements]


def exit_code(verdicts: list[Verdict]) -> int:
    return 1 if any(v.verdict == FAIL for v in verdicts) else 0


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.4g}" if isinstance(x, float) else str(x)


def format_table(verdicts: list[Verdict], cons: list[dict]) -> str:
    head = (f"{'set':<24} {'requirement':<22} {'KPI':<26} {'min':>8} {'mean':>8} {'p50':>8} {'p99':>8} {'max':>8} "
            f"{'n':>6} {'verdict':<13} {'paper':>7}  reason")
    lines = [head, "-" * len(head)]
    for v in verdicts:
        m, r = v.measured, v.requirement
        lines.append(f"{r.set_name[:24]:<24} {r.text()[:22]:<22} {r.kpi[:26]:<26} {_f(m.get('min')):>8} "
                     f"{_f(m.get('mean')):>8} {_f(m.get('p50')):>8} {_f(m.get('p99')):>8} {_f(m.get('max')):>8} "
                     f"{m.get('n', 0):>6} {v.verdict:<13} {_f(r.paper and r.paper.get('value')):>7}  {v.reason}"
                     + (f"; {v.other_end}" if v.other_end else ""))
    if cons:
        lines.append("")
        lines.append("consistency of the requirement rows (size, latency, rate):")
        for c in cons:
            end = f" ({c['latency_end']} latency)" if c["latency_end"] else ""
            lines.append(f"  {c['set']}{end}: {c['text']}")
    n = {k: sum(v.verdict == k for v in verdicts) for k in (PASS, FAIL, NOT_MEASURED)}
    lines.append("")
    lines.append(f"{n[PASS]} pass, {n[FAIL]} fail, {n[NOT_MEASURED]} not measured")
    return "\n".join(lines)


def format_json(verdicts: list[Verdict], cons: list[dict]) -> str:
    return json.dumps({"verdicts": [v.row() for v in verdicts], "consistency": cons,
                       "exit_code": exit_code(verdicts)}, indent=1)


def format_csv(verdicts: list[Verdict]) -> str:
    rows = [v.row() for v in verdicts]
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()
