"""The HiL matrix's evaluation protocol: world seeds, distinct starts, agents as sets of seeds, the verdict.

- **World seeds** (issue 18, "World seeds ... disjoint"): training (dataset recording,
  training-time evaluation, seed selection) uses world seeds below ``HIL_SEED_MIN``; the HiL
  matrix uses world seeds from ``HIL_SEED_MIN`` on (default ``DEFAULT_HIL_SEED``). A matrix
  with a lower seed is refused, and so is one whose seed a bundle's manifest records as used
  in its training (any manifest key naming a ``world_seed``, ``recorded_world_seeds``): an
  agent is never judged on the traffic it was selected on.
- **Distinct starts**: two episode seeds whose start search ends on the same frame start the
  same traffic; counting both gives one start twice the weight and the bootstrap a false
  precision. ``distinct_starts`` walks the episode seeds in order, keeps the first of each
  start, and goes on to further seeds until the cell has its N distinct starts; the removed
  duplicates are counted (matrix.json, the summary).
- **Every trained seed**: a local agent is one bundle or a folder of bundles (one per
  training seed, as ``ldt agents train --seeds`` leaves them under its runs folder,
  ``lambda-<l>/seed_<s>/bundle``); ``resolve_agent`` finds them, and every seed runs the
  whole matrix.
- **The verdict** on the paper's claim, from the summary's numbers by a written rule
  (``VERDICT_RULE``, ``verdict``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from testbed.errors import UserError

__all__ = ["AGENTS", "ROUTES", "DENSITIES", "MODES", "HIL_SEED_MIN", "DEFAULT_HIL_SEED", "AgentBundle",
           "resolve_agent", "recorded_world_seeds",
           "check_world_seed", "check_traffic_sides",
           "check_agent_routes", "distinct_starts", "DistinctStarts", "VERDICT_RULE", "verdict",
           "ALPHA"]

#: the paper's agents: RSU #1's and RSU #2's right-turn agents, and the conventional planner
AGENTS = {"local1": "agents/intersection-1-right", "local2": "agents/intersection-2-right", "conventional": None}
#: the paper's routes: route number -> (intersection, direction); the route is the intersection's default
ROUTES = {1: (1, "right"), 2: (2, "right")}
DENSITIES = ("low", "middle", "high")
MODES = {
    "fast": "fast (no network; closed loop in the twin, faster than real time)",
    "networked": "networked (real time: the CAV process drives over zenoh, CP and the agent across the emulated "
                 "links; the world measures each pass on ground truth)",
}

#: world seeds below this are training's (dataset, training-time evaluation, seed selection); the HiL's from it on
HIL_SEED_MIN = 1000
DEFAULT_HIL_SEED = 1000
ALPHA = 0.05


@dataclass(frozen=True)
class AgentBundle:
    """One trained seed of a local agent."""

    path: str
    #: the manifest's training seed (None: not recorded)
    train_seed: int | None
    #: world seeds the manifest records as used by its training (dataset, evaluation, selection)
    world_seeds: tuple[int, ...]
    intersection: str | None
    lambda_: float | None
    #: the side of the road its training data drove on (manifest ``traffic_side``; None: not recorded)
    traffic_side: str | None = None
    #: the movement and approach it was trained for (manifest ``direction``, ``approach``; None: not recorded)
    direction: str | None = None
    approach: str | None = None
    #: the local range its training evaluation drove (manifest ``evaluation.local_range.reference``: centre or
    #: rsu; None: not recorded, a bundle made before 2026-12-21, whose range was around the RSU)
    range_reference: str | None = None


def trained_range_reference(manifest: Mapping[str, Any]) -> str | None:
    """The range centre a bundle's training evaluation used (``centre`` / ``rsu``), None if not recorded."""
    ev = manifest.get("evaluation")
    lr = ev.get("local_range") if isinstance(ev, Mapping) else None
    ref = lr.get("reference") if isinstance(lr, Mapping) else None
    return str(ref) if ref is not None else None


def recorded_world_seeds(manifest: Mapping[str, Any]) -> set[int]:
    """Every world seed a manifest records: the values of any key whose name contains ``world_seed``,
    at any depth (an int, a list of ints, or a mapping of those). The training seed (``seed``) is not one."""
    out: set[int] = set()

    def values(v: Any) -> Iterable[int]:
        if isinstance(v, bool):
            return
        if isinstance(v, int):
            yield v
        elif isinstance(v, (list, tuple)):
            for x in v:
                yield from values(x)
        elif isinstance(v, Mapping):
            for x in v.values():
                yield from values(x)

    def walk(o: Any) -> None:
        if isinstance(o, Mapping):
            for k, v in o.items():
                if "world_seed" in str(k):
                    out.update(values(v))
                else:
                    walk(v)
        elif isinstance(o, (list, tuple)):
            for x in o:
                walk(x)

    walk(manifest)
    return out


def _bundle(manifest_path: Path) -> AgentBundle:
    try:
        m = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UserError(f"{manifest_path}: not a readable bundle manifest ({exc})") from None
    seed = m.get("seed")
    lam = m.get("lambda")
    return AgentBundle(path=str(manifest_path.parent), train_seed=int(seed) if isinstance(seed, int) else None,
                       world_seeds=tuple(sorted(recorded_world_seeds(m))), intersection=m.get("intersection"),
                       lambda_=float(lam) if isinstance(lam, (int, float)) else None,
                       traffic_side=m.get("traffic_side"), direction=m.get("direction"), approach=m.get("approach"),
                       range_reference=trained_range_reference(m))


def resolve_agent(name: str, path: str | Path) -> list[AgentBundle]:
    """The bundles of local agent ``name``: ``path`` itself if it is a bundle (has manifest.json), else every
    bundle below it, ordered by training seed. A set must be one recipe: one intersection, one lambda, and
    every training seed once."""
    p = Path(path)
    if (p / "manifest.json").is_file():
        return [_bundle(p / "manifest.json")]
    if not p.is_dir():
        raise UserError(f"agent {name}: {p} is neither an agent bundle nor a folder of bundles")
    found = [_bundle(m) for m in sorted(p.rglob("manifest.json"))]
    if not found:
        raise UserError(f"agent {name}: no agent bundle (manifest.json) under {p}")
    seeds = [b.train_seed for b in found]
    if None in seeds or len(set(seeds)) != len(seeds):
        raise UserError(f"agent {name}: the bundles under {p} must each record a distinct training seed "
                        f"(manifest 'seed'): {seeds}")
    for key in ("intersection", "lambda_"):
        vals = {getattr(b, key) for b in found}
        if len(vals) > 1:
            raise UserError(f"agent {name}: the bundles under {p} mix {key.rstrip('_')}s {sorted(map(str, vals))}; "
                            f"a set is the seeds of one recipe")
    return sorted(found, key=lambda b: b.train_seed)


def check_traffic_sides(agents: Mapping[str, list[AgentBundle]], sides: Mapping[str, str]) -> None:
    """Refuse a local agent whose bundles were not trained for the side of the road of every twin the
    matrix drives it in (``sides``: twin label -> its side).

    Why: the networked CAV refuses such a bundle and drives the planner instead, so its rows would be
    the planner's under the agent's name; the fast mode would drive a right-hand agent through a
    left-hand world. Either way the comparison would not be of the agent the row names."""
    for name, bundles in agents.items():
        for b in bundles:
            for twin, side in sides.items():
                if b.traffic_side != side:
                    trained = (f"was trained for {b.traffic_side}-hand traffic" if b.traffic_side else
                               "names no traffic side (made before bundles recorded it)")
                    raise UserError(f"agent {name}: bundle {b.path} {trained}; the twin {twin} drives on the "
                                    f"{side} (a CAV would refuse it): give --agent {name}=<bundles of that side>")


def check_agent_routes(agents: Mapping[str, list[AgentBundle]], routes: Mapping[str, tuple[str, str, str]]) -> None:
    """Refuse a local agent whose bundles were trained for another movement than a route the matrix drives
    it on (or, at its own twin, another approach): ``routes``: route label -> (twin, movement, approach).

    Why: the agents learn one movement's path; a right-turn agent put on a left turn would be measured
    on a path it never saw, and its rows would say nothing about the paper's claim. Across twins only
    the movement binds (the paper runs local #1 on route #2: ``manifest.route_problem``)."""
    from testbed.bundles.manifest import route_problem

    for name, bundles in agents.items():
        for b in bundles:
            meta = {"intersection": b.intersection, "direction": b.direction, "approach": b.approach}
            for label, (twin, movement, approach) in routes.items():
                problem = route_problem(meta, movement, approach, twin)
                if problem is not None:
                    raise UserError(f"agent {name}: bundle {b.path} {problem} (route {label}): give --agent "
                                    f"{name}=<bundles of that route> or another --route")


def check_world_seed(seed: int, agents: Mapping[str, list[AgentBundle]]) -> None:
    """Refuse a HiL world seed below ``HIL_SEED_MIN`` or one a bundle's training used."""
    if int(seed) < HIL_SEED_MIN:
        raise UserError(f"--seed {seed}: the HiL matrix uses world seeds >= {HIL_SEED_MIN} (training, its "
                        f"evaluation and seed selection use seeds < {HIL_SEED_MIN}); default {DEFAULT_HIL_SEED}")
    for name, bundles in agents.items():
        for b in bundles:
            if int(seed) in b.world_seeds:
                raise UserError(f"--seed {seed}: agent {name}'s bundle {b.path} records world seed {seed} among its "
                                f"training's world seeds {list(b.world_seeds)}; give a HiL seed it has not seen")


@dataclass(frozen=True)
class DistinctStarts:
    """The episode seeds a cell runs (N distinct starts) and the duplicates skipped on the way."""

    episode_seeds: tuple[int, ...]
    start_keys: tuple[Any, ...]
    #: (episode seed, its start key, the episode seed kept for that start)
    duplicates: tuple[tuple[int, Any, int], ...]
    #: episode seeds looked at
    searched: int

    def to_dict(self) -> dict[str, Any]:
        return {"episode_seeds": list(self.episode_seeds), "start_times_s": list(self.start_keys),
                "duplicates_removed": len(self.duplicates),
                "duplicates": [{"episode_seed": k, "start_time_s": t, "same_as": j} for k, t, j in self.duplicates],
                "searched": self.searched, "distinct": len(self.episode_seeds)}


def distinct_starts(n: int, start_keys: Callable[[list[int]], Mapping[int, Any]], max_seeds: int | None = None,
                    batch: int | None = None) -> DistinctStarts:
    """The first ``n`` episode seeds (0, 1, ...) with pairwise distinct starts.

    ``start_keys(seeds)`` gives each seed's start (e.g. the start frame's time); seeds are asked in
    batches (the env finds many starts in one fast-forward). A seed whose start was already taken
    is a duplicate: skipped and recorded. Gives up after ``max_seeds`` (default 10 n + 10) seeds
    and returns the distinct starts found (fewer than ``n``: the caller says so)."""
    if n < 1:
        raise ValueError("distinct_starts: n >= 1")
    max_seeds = 10 * n + 10 if max_seeds is None else int(max_seeds)
    batch = n if batch is None else int(batch)
    kept: list[int] = []
    keys: list[Any] = []
    owner: dict[Any, int] = {}
    dups: list[tuple[int, Any, int]] = []
    nxt = 0
    while len(kept) < n and nxt < max_seeds:
        want = min(max(batch, n - len(kept)), max_seeds - nxt)
        seeds = list(range(nxt, nxt + want))
        got = start_keys(seeds)
        for k in seeds:
            nxt = k + 1
            key = got[k]
            if key in owner:
                dups.append((k, key, owner[key]))
                continue
            owner[key] = k
            kept.append(k)
            keys.append(key)
            if len(kept) == n:
                break
    return DistinctStarts(tuple(kept), tuple(keys), tuple(dups), nxt)


VERDICT_RULE = """\
Claim: "local agents drive more safely and faster than the conventional planner at their own
intersection, and only there". For each local agent (local N belongs to intersection N), from
the summary's rows pooled over densities (alpha = 0.05, 95 % intervals):
  collision rate:     share of passes with a collision (replay: one the ego drove into; objects of the
                      non-reactive recording running into a waiting ego are counted apart, as passive)
  safer at a route:   safety-reward change CI above 0 AND collision-rate difference CI upper <= 0
  less safe:          safety-reward change CI below 0 OR collision-rate difference CI lower > 0
  faster:             log-rank p < 0.05 with the local agent completing sooner (z > 0)
  slower:             log-rank p < 0.05 with the local agent completing later (z < 0)
  agent SUPPORTS the claim:  safer and faster at its own route, and not (safer and faster) at the other
  agent REFUTES the claim:   less safe or slower at its own route, or safer and faster at the other
  else the agent's test is UNDETERMINED at this power (also when a route is missing).
The claim is SUPPORTED if every local agent supports it, REFUTED if any refutes it, else
UNDETERMINED (with the runs per cell the power analysis asks for)."""


def _f(row: Mapping[str, Any], key: str) -> float:
    v = row.get(key)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.nan
    return v


def route_judgement(row: Mapping[str, Any], alpha: float = ALPHA) -> dict[str, bool]:
    """safer / less_safe / faster / slower of one pooled summary row (``VERDICT_RULE``)."""
    s_lo, s_hi = _f(row, "safety_ci_lo"), _f(row, "safety_ci_hi")
    c_lo, c_hi = _f(row, "collision_rate_diff_ci_lo"), _f(row, "collision_rate_diff_ci_hi")
    p, z = _f(row, "logrank_p"), _f(row, "logrank_z")
    sig = p < alpha  # nan compares False
    return {"safer": bool(s_lo > 0 and c_hi <= 0), "less_safe": bool(s_hi < 0 or c_lo > 0),
            "faster": bool(sig and z > 0), "slower": bool(sig and z < 0)}


def agent_drove(row: Mapping[str, Any]) -> bool:
    """Whether a result row's named agent drove its pass. A networked local agent drives only once the CAV
    has it: where its download failed, was refused or came after the pass, the CAV's planner drove, and
    the row holds the planner's pass under the agent's name (0 local steps). The fast mode runs the
    agent itself, and a row without a pass has nothing to drive."""
    if row.get("mode") != "networked" or row.get("agent") == "conventional" or "local_steps" not in row:
        return True
    if not _flag(row.get("pass_started")):
        return True
    try:
        steps = float(row.get("local_steps"))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
    return math.isfinite(steps) and steps > 0


def _flag(v: Any) -> bool:
    """A result's yes/no (Python's, numpy's, or a missing value: no)."""
    try:
        return not math.isnan(float(v)) and bool(v)
    except (TypeError, ValueError):
        return False


def own_intersection(agent: str) -> int | None:
    """local N -> intersection N (the paper's agents are named by their RSU)."""
    tail = agent.removeprefix("local")
    return int(tail) if tail.isdigit() else None


def verdict(rows: Iterable[Mapping[str, Any]], route_intersection: Mapping[int, int],
            alpha: float = ALPHA) -> dict[str, Any]:
    """The claim's verdict from the pooled summary rows (``density == 'pooled'``), by ``VERDICT_RULE``."""
    pooled = [r for r in rows if r.get("density") == "pooled"]
    agents = sorted({str(r["agent"]) for r in pooled})
    per_agent: dict[str, Any] = {}
    for a in agents:
        own = own_intersection(a)
        mine = {route_intersection.get(int(r["route"])): r for r in pooled if r["agent"] == a}
        if own is None:
            continue
        j_own = route_judgement(mine[own], alpha) if own in mine else None
        others = [route_judgement(r, alpha) for i, r in mine.items() if i != own]
        why: list[str] = []
        if j_own is None:
            result = "undetermined"
            why.append(f"its own intersection {own} was not measured")
        elif j_own["less_safe"] or j_own["slower"] or any(o["safer"] and o["faster"] for o in others):
            result = "refuted"
            why += [w for w, c in (("less safe at its own intersection", j_own["less_safe"]),
                                   ("slower at its own intersection", j_own["slower"]),
                                   ("safer and faster at the other intersection",
                                    any(o["safer"] and o["faster"] for o in others))) if c]
        elif j_own["safer"] and j_own["faster"] and others:
            result = "supported"
            why.append("safer and faster at its own intersection, not both at the other")
        else:
            result = "undetermined"
            if not others:
                why.append("the other intersection was not measured")
            why += [w for w, c in (("safety not significantly better at its own intersection", not j_own["safer"]),
                                   ("travel time not significantly shorter at its own intersection",
                                    not j_own["faster"])) if c]
        per_agent[a] = {"result": result, "own_intersection": own, "own": j_own, "other": others, "why": why}
    results = [v["result"] for v in per_agent.values()]
    if not results:
        claim = "undetermined"
    elif "refuted" in results:
        claim = "refuted"
    elif all(r == "supported" for r in results):
        claim = "supported"
    else:
        claim = "undetermined"
    return {"claim": claim, "agents": per_agent, "alpha": alpha, "rule": VERDICT_RULE}
