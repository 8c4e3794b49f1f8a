"""Requirement sets as data: ``kpi/*.yaml``, validated on load like every profile.

A set names its source (document, version, clause) and lists rows. A row
names the KPI it judges (one of ``KPIS``, what ``testbed.kpi.measure`` takes
from a run folder), the comparison (``>=``, ``<=`` or ``range`` with ``min``,
``max`` and which end is ``strict``), the unit, the statistic of the samples
it is judged on (``value`` for a KPI that is one number, else ``min``,
``mean``, ``p50``, ``p99``, ``max``), and optionally the source paper's
measured value (``paper``) as a reference column. ``consistency`` rows name a
size, a latency and a rate row of the set: ``ldt kpi check`` reports whether
the largest size fits the latency at the rate.

User sets (``--requirements FILE``) add rows, or replace rows of the same
``id`` in the shipped sets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from testbed.config import REPO_ROOT, Reader, kind, read_yaml
from testbed.errors import ProfileError

__all__ = ["Requirement", "RequirementSet", "KPIS", "STATISTICS", "load_requirement_set", "parse_requirement_set",
           "shipped_sets", "KPI_DIR"]

KPI_DIR = REPO_ROOT / "kpi"
#: the KPIs a run folder can give, with their unit
KPIS = {
    "cp.reliability": "%", "cp.latency_ms": "ms", "cp.peak_data_rate_mbps": "Mbps",
    "download.data_size_mb": "MB", "download.latency_ms": "ms", "download.loaded_latency_ms": "ms",
    "download.data_rate_mbps": "Mbps", "download.reliability": "%",
    "control.inference_ms": "ms", "control.deadline_misses": "steps",
}
STATISTICS = ("value", "min", "mean", "p50", "p99", "max")
OPS = (">=", "<=")


@dataclass(frozen=True)
class Requirement:
    """One row: ``measured <op> value``, or a range ``[lo, hi]`` judged at its strict end.

    A range's strict end follows the comparison: an upper limit (``<=``, a latency of
    500-1000 ms) is strictest at its low end, a lower limit (``>=``, a size of 2-40 MB the
    system must carry) at its high end. Both ends are reported."""

    id: str
    kpi: str
    op: str
    unit: str
    statistic: str
    description: str = ""
    value: float | None = None
    range: tuple[float, float] | None = None
    paper: dict | None = None
    set_name: str = ""

    @property
    def threshold(self) -> float:
        if self.range is None:
            return float(self.value)
        return min(self.range) if self.op == "<=" else max(self.range)

    @property
    def other_end(self) -> float | None:
        if self.range is None:
            return None
        return max(self.range) if self.op == "<=" else min(self.range)

    def text(self) -> str:
        if self.range is not None:
            return f"{self.op} {self.range[0]:g}-{self.range[1]:g} {self.unit}"
        return f"{self.op} {self.value:g} {self.unit}"


@dataclass(frozen=True)
class RequirementSet:
    name: str
    title: str
    source: dict
    requirements: tuple[Requirement, ...]
    consistency: tuple[dict, ...] = ()
    path: str = ""


def _num(r: Reader, key: str, required: bool = False) -> float | None:
    return r.number(key, None, required=required)


def parse_requirement_set(data: Any, source: str = "<memory>") -> RequirementSet:
    r = Reader(source, "", data)
    name = r.text("name", required=True)
    title = r.text("title", name)
    if not r.has("source"):
        r.fail("source", "is required: document, version and clause the rows come from")
    src = r.sub("source")
    srcd = {k: src.text(k, required=True) for k in ("document", "version", "clause")}
    src.finish(("document", "version", "clause"))
    if not r.has("requirements") or not isinstance(r.raw("requirements"), list) or not r.raw("requirements"):
        r.fail("requirements", "is required: a list of at least one requirement row")
    rows: list[Requirement] = []
    for i, item in enumerate(r.raw("requirements")):
        q = Reader(source, f"requirements[{i}]", item)
        rid = q.text("id", required=True)
        if any(x.id == rid for x in rows):
            q.fail("id", f"{rid!r} is used twice in this set")
        kpi = q.text("kpi", required=True)
        if kpi not in KPIS:
            q.fail("kpi", f"{kpi!r} is not a KPI a run measures; known: {', '.join(KPIS)}")
        op = q.choice("op", ">=", OPS)
        unit = q.text("unit", required=True)
        if unit != KPIS[kpi]:
            q.fail("unit", f"{unit!r}: {kpi} is measured in {KPIS[kpi]}")
        statistic = q.choice("statistic", "value" if KPIS[kpi] in ("%", "steps") else "max", STATISTICS)
        paper = None
        if q.has("paper") and q.raw("paper") is not None:
            pr = q.sub("paper")
            paper = {"value": pr.number("value", None, required=True), "text": pr.text("text", "")}
            pr.finish(("value", "text"))
        common = dict(id=rid, kpi=kpi, op=op, unit=unit, statistic=statistic,
                      description=q.text("description", ""), paper=paper, set_name=name)
        keys = ("id", "kpi", "op", "unit", "statistic", "description", "paper", "value", "range")
        if q.has("range") == q.has("value"):
            q.fail("value", "give exactly one of 'value' (a limit) or 'range' ([lo, hi], judged at its strict end)")
        if q.has("range"):
            raw = q.raw("range")
            if (not isinstance(raw, list) or len(raw) != 2 or any(isinstance(x, bool) or not isinstance(x, (int, float))
                                                                 for x in raw) or not raw[0] < raw[1]):
                q.fail("range", f"expected [lo, hi] with lo < hi, got {raw!r}")
            rows.append(Requirement(range=(float(raw[0]), float(raw[1])), **common))
        else:
            rows.append(Requirement(value=_num(q, "value", True), **common))
        q.finish(keys)
    cons: list[dict] = []
    if r.has("consistency"):
        raw = r.raw("consistency")
        if not isinstance(raw, list):
            r.fail("consistency", f"expected a list, got {kind(raw)}")
        ids = {x.id: x for x in rows}
        for i, item in enumerate(raw):
            c = Reader(source, f"consistency[{i}]", item)
            row = {k: c.text(k, required=True) for k in ("size", "latency", "rate")}
            c.finish(("size", "latency", "rate"))
            for k, want in (("size", "download.data_size_mb"), ("latency", "download.latency_ms"),
                            ("rate", "download.data_rate_mbps")):
                if row[k] not in ids or ids[row[k]].kpi != want:
                    c.fail(k, f"{row[k]!r} is not a {want} row of this set")
            cons.append(row)
    r.finish(("name", "title", "source", "requirements", "consistency"))
    return RequirementSet(name=name, title=title, source=srcd, requirements=tuple(rows), consistency=tuple(cons),
                          path=source)


def load_requirement_set(path: str | Path) -> RequirementSet:
    p = Path(path)
    if not p.is_file():
        raise ProfileError(str(p), "", "requirement file does not exist")
    return parse_requirement_set(read_yaml(p), source=str(p))


def shipped_sets() -> list[RequirementSet]:
    return [load_requirement_set(p) for p in sorted(KPI_DIR.glob("*.yaml"))]
