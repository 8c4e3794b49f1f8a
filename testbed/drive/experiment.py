"""The paper's HiL experiment matrix: routes x densities x agents x runs of closed-loop passes.

One test is one pass of the ego through the local driving range of a route's
intersection (``testbed.rl.env.LocalDrivingEnv``: the conventional planner
drives the approach, the agent under test drives inside the 15 m range; the
conventional agent keeps the planner throughout). A (route, density) cell is
one SUMO world; within it, run *k* of every agent starts from the same saved
traffic state (episode seed *k*), so the agents are compared on the same
traffic, pair by pair.

Two modes; every output says which made it:

- **networked** (the default of ``ldt experiment hil``, and ``ldt experiment poc``): each test
  is a real-time ``ldt run`` of one pass, a child process of its own
  (``testbed.drive.networked.run_test``, read back from its run folder): SUMO at 10 Hz, the CAV
  process drives the ego over zenoh with CP over the emulated Wi-Fi and the agent downloaded
  over mmWave, the world measures the pass on ground truth. A test takes its real-time
  duration (about 30 s, more when a pass times out). Tests run one at a time by default
  (``--workers``); see docs/driving.md for what two side by side do to the KPIs.
- **fast**: no network, as fast as SUMO and the policies run (tens of times real time), the
  agent loaded from ``agents/``; no CP or download KPIs. Cells run in worker processes
  (``--workers``, default 2: both cores); a pass is deterministic given its cell and episode
  seed, so two workers give the same KPIs as one (tests/drive/test_experiment.py checks it).

Run *k* starts from episode seed *k*'s start in both modes (``testbed.rl.env.find_start``).

Resumable: each test's row is appended (and flushed) to
``OUT/cells/<cell>.jsonl`` as soon as it is done; a rerun with the same matrix
skips what is there. ``OUT/results.csv`` and ``.parquet`` hold every row,
``OUT/summary.csv`` the change of each local agent against the conventional
planner with 95 % bootstrap intervals, ``OUT/fig-route-<n>.png`` the box plots
(the paper's Figs. 8 and 9). A networked test's run folder stays in ``OUT/runs/<test>``; a test
whose run failed is logged in ``OUT/cells/<cell>.failed.jsonl`` and run again by the next call.

Where the tests run (``testbed.executors``): here (the default: ``--workers`` processes or threads), or
on Ray (``--executor ray [--address ADDR]``): one Ray task per fast cell (1 CPU) or per networked test
(``cpus_per_test``, default ``NETWORKED_TEST_CPUS``: the cores of its processes). A Ray task may run on
another host, so it works in a scratch folder of its own and returns its rows (a cell's stream back
test by test; a networked test's comes with its run folder, unless ``--storage`` names a folder every
host shares); this process writes them
into the same ``cells/*.jsonl``, keyed by (agent, training seed, run), so a matrix started with one
executor is finished with the other and a task run twice (a retried one) counts once.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.bundles.store import normalize_intersection
from testbed.config import REPO_ROOT, find_data, json_default
from testbed.drive import networked as N
from testbed.drive import protocol as P
from testbed.drive import stats as ST
from testbed.drive.figures import paper_table
from testbed.drive.protocol import AGENTS, DENSITIES, MODES, ROUTES
from testbed.errors import UserError
from testbed.executors import EXECUTORS, Task, make_executor, pack_folder, require_ray, unpack_folder
from testbed.interrupts import StopSignals
from testbed.progress import JobProgress

__all__ = ["MatrixSpec", "run_matrix", "summarize", "plot_matrix", "AGENTS", "ROUTES", "PAPER", "MODES", "POC",
           "power_table", "format_power", "matrix_verdict", "format_verdict", "CONVENTIONAL_SEED"]

#: the paper's changes against the conventional planner: (experiment, agent, route) -> (safety %, travel time %),
#: as printed for its Figs. 8 and 9 (``paper_figures.yaml``, each value with its figure and sentence)
PAPER = paper_table()
TRAFFIC = {"reactive": "reactive (SUMO's drivers react to the ego)",
           "replay": "replay (a recorded RSU object log around the ego, non-reactive: the paper's HiL)"}
#: the paper's PoC field trial: 9 tests on route #1, 3 agents x 3 densities, one run each
POC = {"routes": (1,), "densities": DENSITIES, "agents": ("local1", "local2", "conventional"), "runs": 1}
KPI_COLUMNS = ("normalized_reward", "mean_safety", "mean_effi", "mean_dev", "travel_time_s", "min_ttc_s",
               "collisions", "near_misses", "completed", "timed_out", "inference_ms_mean", "inference_ms_max")
log = logging.getLogger(__name__)

#: the conventional planner's ``train_seed`` (it has none; one entry, paired with every seed of a local agent)
CONVENTIONAL_SEED = -1
#: the CPUs a networked test reserves on Ray: one per process of the test (the Ray worker waiting on it, its
#: ``ldt run`` and that run's five nodes: world, links, cloud, RSU, CAV), so tests side by side never share a
#: core one of them needs for real time; a node with fewer runs one test at a time, all of it (the local
#: executor's default, ``--workers 1``)
NETWORKED_TEST_CPUS = 7


def twin_variant_profile(route: int, variant: str) -> Path | None:
    """The variant profile of a route's intersection (``profiles/twin/intersection-N.<variant>.yaml``), if there
    is one; it is loaded, so a malformed one is refused here, naming its file and key."""
    from testbed.config import list_profile_files
    from testbed.twin.traffic import load_twin_profile

    name = f"intersection-{ROUTES[route][0]}.{variant}"
    path = next((p for p in list_profile_files("twin") if p.stem == name), None)
    if path is None:
        return None
    load_twin_profile(path)
    return path


@dataclass(frozen=True)
class MatrixSpec:
    routes: tuple[int, ...] = (1, 2)
    densities: tuple[str, ...] = DENSITIES
    agents: tuple[str, ...] = ("local1", "local2", "conventional")
    runs: int = 10
    seed: int = P.DEFAULT_HIL_SEED
    """World seed of every cell (traffic), >= ``protocol.HIL_SEED_MIN``: never a training seed. Run k of a
    cell uses the k-th episode seed with a start of its own (``protocol.distinct_starts``)."""
    mode: str = "networked"
    """"networked" (real time, over the links) or "fast" (no network)."""
    experiment: str = "hil"
    """"hil" or "poc": names the paper's figures the summary is put beside."""
    base: str | None = None
    """Networked: the base scenario (name or path; None: ``experiment-pass``)."""
    max_pass_s: float | None = None
    """Networked: override the base scenario's ``drive.max_pass_s`` (None: keep it)."""
    agent_paths: tuple[tuple[str, str], ...] = ()
    """Fast: (local agent name, bundle or folder of bundles) replacing ``AGENTS``' shipped bundle; a folder's
    every bundle (one per training seed) runs the matrix (``protocol.resolve_agent``)."""
    traffic: str = "reactive"
    """The traffic around the ego: "reactive" (SUMO's drivers) or "replay" (the paper's HiL: the cached
    recorded RSU object log of the world seed, non-reactive; ``testbed.rl.env``, networked: ``rsus[].traffic``)."""

    twin_variant: str | None = None
    """Fast: a labelled variant of every route's twin profile (``profiles/twin/intersection-N.<variant>.yaml``,
    e.g. ``parked-long``: the parent's car at #1 standing 60-300 s, docs/twin.md) instead of the standard one."""
    route_keys: tuple[tuple[int, str], ...] = ()
    """(route number, route key ``APPROACH-MOVEMENT``) replacing that route's default (the paper's right turn:
    #1 S2C-right, #2 E2C-right), ``--route 1=W2C-left``; a local agent of another movement (or of another
    approach at its own twin) is refused before any test (``protocol.check_agent_routes``)."""
    twins: tuple[tuple[int, str], ...] = ()
    """(route number, twin folder) replacing that route's shipped twin by a twin of one's own (``ldt twin
    import``), ``--twin 1=DIR``: the passes run in its network with its traffic; its route is ``--route``'s
    key, else its first approach with the route's movement. Networked: the RSU's ``twin: DIR``."""
    range_reference: str = "centre"
    """The local driving range's centre (``testbed.rl.env.range_centre``): ``centre`` the junction centre (the
    paper's 15 m range covers the intersection), ``rsu`` the RSU (the setting before 2026-12-21). Fast: the
    env's ``EnvConfig.range_reference``; networked: the scenario's ``drive.range_reference``. Always in
    matrix.json, so a folder of the other range is not resumed into."""

    def __post_init__(self) -> None:
        # a user's path is relative to where the command runs (the workers run there too): kept absolute
        object.__setattr__(self, "agent_paths", tuple((str(a), str(Path(p).resolve())) for a, p in self.agent_paths))
        bad = [r for r in self.routes if r not in ROUTES]
        if bad or not self.routes:
            raise UserError(f"--routes {list(self.routes)}: allowed: {', '.join(map(str, ROUTES))}")
        bad = [d for d in self.densities if d not in DENSITIES]
        if bad or not self.densities:
            raise UserError(f"--densities {list(self.densities)}: allowed: {', '.join(DENSITIES)}")
        paths = dict(self.agent_paths)
        bad = [a for a in paths if P.own_intersection(a) not in {i for i, _ in ROUTES.values()}]
        if bad:
            raise UserError(f"--agent {bad[0]}=...: a local agent is named local<N>, N its intersection "
                            f"({', '.join(f'local{i}' for i, _ in ROUTES.values())})")
        bad = [a for a in self.agents if a not in AGENTS and a not in paths]
        if bad or not self.agents:
            raise UserError(f"--agents {list(self.agents)}: allowed: {', '.join(AGENTS)} (or one given by --agent)")
        if not 1 <= self.runs <= 1000:
            raise UserError(f"--runs {self.runs}: allowed 1-1000")
        if self.mode not in MODES:
            raise UserError(f"--mode {self.mode!r}: allowed: {', '.join(MODES)}")
        if self.experiment not in ("hil", "poc"):
            raise UserError(f"experiment {self.experiment!r}: allowed: hil, poc")
        if self.traffic not in ("reactive", "replay"):
            raise UserError(f"--traffic {self.traffic!r}: allowed: reactive, replay")
        if self.range_reference not in ("centre", "rsu"):
            raise UserError(f"--range-reference {self.range_reference!r}: allowed: centre, rsu")
        if int(self.seed) < P.HIL_SEED_MIN:
            P.check_world_seed(self.seed, {})
        if self.mode == "fast" and (self.base is not None or self.max_pass_s is not None):
            raise UserError("--base and --max-pass-s apply to the networked mode only")
        if self.max_pass_s is not None and not 1.0 <= self.max_pass_s <= 3600.0:
            raise UserError(f"--max-pass-s {self.max_pass_s}: allowed 1-3600")
        object.__setattr__(self, "route_keys", tuple((int(r), str(k)) for r, k in self.route_keys))
        keys = dict(self.route_keys)
        if len(keys) != len(self.route_keys) or any(r not in self.routes for r in keys):
            raise UserError(f"--route {', '.join(f'{r}={k}' for r, k in self.route_keys)}: one key per route of "
                            f"the matrix (--routes {','.join(map(str, self.routes))})")
        object.__setattr__(self, "twins", tuple((int(r), _twin_folder(r, d)) for r, d in self.twins))
        folders = dict(self.twins)
        if len(folders) != len(self.twins) or any(r not in self.routes for r in folders):
            raise UserError(f"--twin {', '.join(f'{r}={d}' for r, d in self.twins)}: one twin folder per route of "
                            f"the matrix (--routes {','.join(map(str, self.routes))})")
        if folders and self.twin_variant is not None:
            raise UserError(f"--twin-variant {self.twin_variant}: a variant of the shipped twins; with --twin, "
                            "make the variant a twin folder of its own")
        for r in keys:
            self.route_of(r)  # a bad key is refused here, naming the twin's routes
        if self.twin_variant is not None:
            if self.mode != "fast":
                raise UserError(f"--twin-variant {self.twin_variant}: applies to the fast mode only (a networked "
                                "RSU's twin is its intersection's standard profile)")
            missing = [r for r in self.routes if twin_variant_profile(r, self.twin_variant) is None]
            if missing:
                raise UserError(f"--twin-variant {self.twin_variant}: no profile "
                                f"profiles/twin/intersection-{ROUTES[missing[0]][0]}.{self.twin_variant}.yaml for "
                                f"route #{missing[0]} (give --routes of the intersections that have it)")

    def twin_label(self, route: int) -> str:
        """The twin's name in outputs: ``intersection-N``, ``intersection-N.<variant>``, or the name of the twin
        folder's profile (``--twin``)."""
        if route in dict(self.twins):
            return self.twin_name(route)
        return f"intersection-{ROUTES[route][0]}" + ("" if self.twin_variant is None else f".{self.twin_variant}")

    def twin_name(self, route: int) -> str:
        """What an agent trained at the route's twin names as its ``intersection``: ``intersection-N``, or the
        twin folder's profile's name."""
        folder = dict(self.twins).get(route)
        if folder is None:
            return f"intersection-{ROUTES[route][0]}"
        from testbed.twin.traffic import load_twin_profile

        return load_twin_profile(folder).name

    def twin(self, route: int) -> int | str:
        """The twin a route's passes run in: its intersection number, the variant profile's name, or the twin
        folder's profile (``DIR/twin.yaml``)."""
        folder = dict(self.twins).get(route)
        if folder is not None:
            from testbed.twin.folder import TWIN_PROFILE

            return str(Path(folder) / TWIN_PROFILE)
        intersection = ROUTES[route][0]
        return intersection if self.twin_variant is None else f"intersection-{intersection}.{self.twin_variant}"

    def env_config(self):
        """The fast mode's ``EnvConfig`` (its range centre; the rest the env's defaults)."""
        from testbed.rl.env import EnvConfig

        return EnvConfig(range_reference=self.range_reference)

    def route_of(self, route: int):
        """The ``testbed.rl.lanes.Route`` route ``route`` drives: its ``--route`` key, else the twin's default."""
        from testbed.rl.lanes import LaneMap

        lanes = LaneMap.for_intersection(self.twin(route))
        key = dict(self.route_keys).get(route)
        if key is None:
            return lanes.route(ROUTES[route][1])
        try:
            return lanes.route_named(key)
        except UserError as e:
            raise UserError(f"--route {route}={key}: {e}") from None

    def routes_driven(self) -> dict[str, tuple[str, str, str]]:
        """Each route's twin label -> (twin name, movement, approach): what a local agent must be for."""
        out = {}
        for r in self.routes:
            rt = self.route_of(r)
            out[f"#{r} {self.twin_label(r)} {rt.key}"] = (self.twin_name(r), rt.direction, rt.approach)
        return out

    def traffic_sides(self) -> dict[str, str]:
        """The side of the road of each twin the matrix drives in (twin label -> left / right)."""
        from testbed.twin.traffic import load_twin_profile
        from testbed.twin.world import resolve_intersection

        return {self.twin_label(r): str(load_twin_profile(resolve_intersection(self.twin(r))).traffic_side)
                for r in self.routes}

    @property
    def cells(self) -> list[tuple[int, str]]:
        return [(r, d) for r in self.routes for d in self.densities]

    @property
    def n_tests(self) -> int:
        return len(self.cells) * len(self.agents) * self.runs

    def to_dict(self) -> dict:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        d["agent_paths"] = [list(x) for x in self.agent_paths]
        if not d["agent_paths"]:
            del d["agent_paths"]  # a matrix of the shipped agents reads as before
        if d["traffic"] == "reactive":
            del d["traffic"]
        if d["twin_variant"] is None:
            del d["twin_variant"]  # a matrix of the standard twins reads as before
        if d["route_keys"]:
            d["route_keys"] = [list(x) for x in self.route_keys]
        else:
            del d["route_keys"]  # a matrix of the paper's routes reads as before
        if d["twins"]:
            d["twins"] = [list(x) for x in self.twins]
        else:
            del d["twins"]  # a matrix of the shipped twins reads as before
        return d

    @classmethod
    def from_dict(cls, d: dict) -> MatrixSpec:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        kw["agent_paths"] = tuple(tuple(x) for x in d.get("agent_paths", ()))
        kw["route_keys"] = tuple(tuple(x) for x in d.get("route_keys", ()))
        kw["twins"] = tuple(tuple(x) for x in d.get("twins", ()))
        return cls(**kw)

    def bundles(self) -> dict[str, list[P.AgentBundle]]:
        """Each local agent's bundles: one per training seed (the shipped agents: one)."""
        return {a: self.bundles_of(a) for a in self.agents if a in dict(self.agent_paths) or AGENTS.get(a)}

    def bundles_of(self, agent: str) -> list[P.AgentBundle]:
        """``agent``'s bundles: its ``--agent`` path's, else the shipped one, found as every other
        shipped file is: ./, then $LDT_HOME, then the package's data (a non-editable install has no
        repository root); missing: where it looked."""
        path = dict(self.agent_paths).get(agent)
        if path is not None:
            return P.resolve_agent(agent, path)
        return P.resolve_agent(agent, find_data(AGENTS[agent], f"agent {agent}: agents folder", folder=True))


def _twin_folder(route: int, folder: str) -> str:
    """A ``--twin N=DIR`` folder, absolute (the workers run elsewhere), or a one-line error naming the option."""
    from testbed.twin.folder import check_twin_folder
    from testbed.twin.traffic import load_twin_profile

    try:
        path = check_twin_folder(folder).resolve()
        load_twin_profile(path)
    except UserError as e:
        raise UserError(f"--twin {route}={folder}: {e}") from None
    return str(path)


def on_own_twin(data: dict, spec: MatrixSpec, route: int) -> dict:
    """A networked test's scenario data (``networked.pass_scenario``) with its RSU watching the route's twin
    folder (``--twin N=DIR``: the scenario's ``rsus[].twin``) and its CAV on the matrix's route there
    (``route_of``); unchanged for a shipped twin."""
    folder = dict(spec.twins).get(route)
    if folder is None:
        return data
    data = {**data, "rsus": [dict(r) for r in data["rsus"]], "cavs": [dict(c) for c in data["cavs"]]}
    data["rsus"][0].pop("intersection", None)
    data["rsus"][0]["twin"] = folder
    rt = spec.route_of(route)
    data["cavs"][0] |= {"direction": rt.direction, "approach": rt.approach}
    return data


def with_agent_bundle(data: dict, spec: MatrixSpec, agent: str, train_seed: int | None = None) -> dict:
    """A networked test's scenario data with its RSU serving ``--agent``'s bundle of ``train_seed`` (a
    bundle of one's own, e.g. one trained at a ``--twin``; a folder of seed bundles: that seed's): the
    bundle's folder's parent as ``rsus[].agents``, its name as the CAV's ``agent``; unchanged for a
    shipped agent (the RSU's own folder serves it by name)."""
    path = dict(spec.agent_paths).get(agent)
    if path is None:
        return data
    folder = Path(_seed_bundle(spec.bundles_of(agent), agent, train_seed).path)
    data = {**data, "rsus": [dict(r) for r in data["rsus"]], "cavs": [dict(c) for c in data["cavs"]]}
    data["rsus"][0]["agents"] = str(folder.parent)
    data["cavs"][0]["agent"] = folder.name
    return data


def on_other_route(data: dict, spec: MatrixSpec, route: int, agent: str) -> dict:
    """A networked test's scenario data with its CAV told which intersection the agent is for when
    the test drives local N on another route than N's (the paper's cross-check): the CAV takes only
    an agent signed for its own intersection, so without this it refused the agent and drove the
    planner, and the row measured the planner under the agent's name. Unchanged on its own route."""
    own = P.own_intersection(agent)
    if own is None or own == ROUTES[route][0]:
        return data
    bundle = spec.bundles_of(agent)[0]
    data = {**data, "cavs": [dict(c) for c in data["cavs"]]}
    data["cavs"][0]["agent_intersection"] = normalize_intersection(bundle.intersection or own)
    return data


def _seed_bundle(bundles: list[P.AgentBundle], agent: str, train_seed: int | None) -> P.AgentBundle:
    """The bundle of ``train_seed`` among an agent's (None, or a one-bundle agent: its only one)."""
    if len(bundles) == 1 and train_seed in (None, bundles[0].train_seed, 0):
        return bundles[0]
    for b in bundles:
        if b.train_seed == train_seed:
            return b
    raise UserError(f"--agent {agent}=...: no bundle of training seed {train_seed} "
                    f"(it has {sorted(str(b.train_seed) for b in bundles)})")


def _seed_of(bundle: P.AgentBundle | None) -> int:
    """A row's ``train_seed``: the bundle's (0 where it names none), the planner's ``CONVENTIONAL_SEED``."""
    if bundle is None:
        return CONVENTIONAL_SEED
    return bundle.train_seed if bundle.train_seed is not None else 0


def _cell_name(route: int, density: str) -> str:
    return f"route-{route}-{density}"


def _test_name(route: int, density: str, agent: str, run: int, seed: int | None = None) -> str:
    """A networked test's run folder: ``seed`` named where the agent runs more than one training seed."""
    return f"{_cell_name(route, density)}-{agent}-{'' if seed is None else f'seed{seed}-'}{run}"


def _row_key(row: dict) -> tuple[str, int, int]:
    """What makes a row one test: (agent, training seed, run)."""
    return row["agent"], int(row.get("train_seed", CONVENTIONAL_SEED)), int(row["run"])


def _done(path: Path) -> set[tuple[str, int, int]]:
    """(agent, training seed, run) of every finished row of a cell's file."""
    out = set()
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                row = json.loads(line)
            except ValueError:
                continue  # a line cut by an interrupt
            out.add(_row_key(row))
    return out


def _append_rows(path: Path, rows: Sequence[dict]) -> int:
    """Append to a cell's file the rows whose test is not in it yet (a test run twice, by a retried Ray task
    or two executors, counts once); each flushed to disk. Returns how many were new."""
    with _APPEND:
        done = _done(path)
        new = []
        for row in rows:
            if _row_key(row) not in done:
                done.add(_row_key(row))
                new.append(row)
        if not new:
            return 0
        cut = path.is_file() and path.stat().st_size and not path.read_bytes().endswith(b"\n")
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(("\n" if cut else "") + "".join(json.dumps(r, default=json_default) + "\n" for r in new))
            fh.flush()
            os.fsync(fh.fileno())
    return len(new)


def _saved_starts(path: Path) -> tuple[P.DistinctStarts, int]:
    """A cell's saved starts and the runs they were searched for (a file older than the key: its starts)."""
    return _parse_starts(path.read_text(encoding="utf-8"))


def _parse_starts(text: str) -> tuple[P.DistinctStarts, int]:
    d = json.loads(text)
    starts = P.DistinctStarts(tuple(d["episode_seeds"]), tuple(d["start_times_s"]),
                              tuple((x["episode_seed"], x["start_time_s"], x["same_as"]) for x in d["duplicates"]),
                              int(d["searched"]))
    return starts, int(d.get("runs", len(starts.episode_seeds)))


def starts_cover(path: Path, runs: int) -> bool:
    """Whether the cell's saved starts (``path``) were searched for at least ``runs`` runs."""
    return path.is_file() and _saved_starts(path)[1] >= runs


def cell_starts(env, runs: int, path: Path | None = None) -> P.DistinctStarts:
    """The cell's ``runs`` distinct starts (``protocol.distinct_starts`` over ``env.start_info``'s start
    frame), saved to / read back from ``path`` (the cell's ``.starts.json``) so a resumed cell keeps them.

    A matrix grown to more runs searches again, and its first starts must be the saved ones: the
    runs already measured keep their starts, else the traffic is not the one they drove in
    (a ``UserError``). ``env`` may be None only where the saved starts cover ``runs``."""
    saved = None
    if path is not None and path.is_file():
        saved, saved_runs = _saved_starts(path)
        if saved_runs >= runs:
            return saved
    if env is None:
        raise ValueError(f"cell_starts: {path} holds starts for fewer than {runs} runs; give the cell's env")

    def keys(seeds: list[int]) -> dict[int, float]:
        env.prepare(seeds)
        return {k: round(float(env.start_info(k)["start_time_s"]), 6) for k in seeds}

    starts = P.distinct_starts(runs, keys)
    if saved is not None:
        n = len(saved.episode_seeds)
        if (starts.episode_seeds[:n], starts.start_keys[:n]) != (saved.episode_seeds, saved.start_keys):
            raise UserError(f"{path}: growing the cell to {runs} runs found other first starts "
                            f"({list(zip(starts.episode_seeds[:n], starts.start_keys[:n]))} against the saved "
                            f"{list(zip(saved.episode_seeds, saved.start_keys))}): the traffic is not the one the "
                            "measured runs drove in; give a new --out")
    if path is not None:
        tmp = path.with_suffix(".tmp")
        info = env.traffic_info() if hasattr(env, "traffic_info") else {"traffic": "reactive"}
        tmp.write_text(json.dumps(starts.to_dict() | {"runs": int(runs), "traffic_info": info}, indent=1,
                                  default=json_default), encoding="utf-8")
        tmp.replace(path)
    return starts


_CANCEL = None  # the fast mode's workers: set by the parent on Ctrl-C (``_init_fast_worker``)


def _init_fast_worker(cancel) -> None:
    global _CANCEL
    _CANCEL = cancel
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides: it sets the event


def _cancelled() -> bool:
    return _CANCEL is not None and _CANCEL.is_set()


def run_cell(route: int, density: str, spec_dict: dict, out_dir: str, init: bool = True) -> int:
    """One (route, density) cell in this process (``iter_cell``); returns the tests it ran."""
    return sum(1 for _ in iter_cell(route, density, spec_dict, out_dir, init))


def iter_cell(route: int, density: str, spec_dict: dict, out_dir: str, init: bool = True) -> Iterator[dict]:
    """One (route, density) cell in this process: every agent x run not yet in the cell's file, each row
    yielded once it is on disk.

    Stops between tests once the parent's cancel event is set (Ctrl-C): SUMO is closed and its
    temporary folder removed on the way out, the finished rows are on disk. ``init``: set this
    process up as a local pool's worker (``sweep.worker_init``: its signals too); a Ray worker
    keeps Ray's own signal handling (``sweep.worker_threads`` only)."""
    from testbed.rl.baseline import ConventionalPlanner
    from testbed.rl.bundle import load_bundle
    from testbed.rl.env import LocalDrivingEnv
    from testbed.rl.sweep import worker_init, worker_threads

    if init:
        worker_init()
    else:
        worker_threads()
    spec = MatrixSpec.from_dict(spec_dict)
    path = Path(out_dir) / "cells" / f"{_cell_name(route, density)}.jsonl"
    done = _done(path)
    bundles = spec.bundles()
    units = [(a, _seed_of(b), b) for a in spec.agents for b in (bundles.get(a) or [None])]
    todo = [(a, s, b, k) for k in range(spec.runs) for a, s, b in units
            if (a, s if b is not None else CONVENTIONAL_SEED, k) not in done]
    starts_path = Path(out_dir) / "cells" / f"{_cell_name(route, density)}.starts.json"
    if not todo and starts_path.is_file():
        return
    intersection, _direction = ROUTES[route]
    if path.is_file() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
        with open(path, "a", encoding="utf-8") as fh:  # a row cut by an interrupt: start on a new line
            fh.write("\n")
    traffic = {} if spec.traffic == "reactive" else {"traffic": spec.traffic}
    with LocalDrivingEnv(spec.twin(route), route=spec.route_of(route), density=density, seed=spec.seed,
                         config=spec.env_config(), **traffic) as env, \
            open(path, "a", encoding="utf-8") as fh:
        starts = cell_starts(env, spec.runs, starts_path)
        env.prepare(list(starts.episode_seeds))
        policies = {}
        for a, s, b in units:
            if b is None:
                policies[(a, CONVENTIONAL_SEED)] = ConventionalPlanner(env.route, l_base_m=env.config.l_base_m,
                                                                       ego_length_m=env.config.ego_length_m,
                                                                       ego_width_m=env.config.ego_width_m)
            else:
                policies[(a, s)] = load_bundle(b.path).act
        for agent, s, b, k in todo:
            if _cancelled():
                break
            seed_key = s if b is not None else CONVENTIONAL_SEED
            episode = starts.episode_seeds[k] if k < len(starts.episode_seeds) else None
            if episode is None:  # fewer distinct starts than runs (matrix.json says so): no such run
                continue
            res = env.run_episode(policies[(agent, seed_key)], episode)
            row = {"mode": "fast", "experiment": spec.experiment, "route": route, "route_key": env.route.key,
                   "intersection": intersection, "density": density, "agent": agent, "train_seed": seed_key,
                   "bundle": str(Path(b.path).relative_to(REPO_ROOT)) if b is not None and
                   Path(b.path).is_relative_to(REPO_ROOT) else (b.path if b is not None else ""),
                   "run": k, "episode_seed": int(episode), "world_seed": int(spec.seed),
                   "start_frame_s": float(starts.start_keys[k]),
                   "traffic": str(getattr(res, "traffic", "reactive")), "twin": spec.twin_label(route),
                   "passive_collisions": int(getattr(res, "passive_collisions", 0)),
                   **{c: getattr(res, c) for c in KPI_COLUMNS},
                   "start_density_class": res.start_density_class, "start_objects": res.start_objects_in_area,
                   "steps": res.steps, "wall_s": res.wall_s}
            fh.write(json.dumps(row, default=float) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            yield row


def remote_cell(route: int, density: str, spec_dict: dict, seed: dict[str, str | None]) -> Iterator[dict[str, Any]]:
    """A fast cell as a Ray task, on any host: ``iter_cell`` in a scratch folder of its own, seeded with the
    driver's rows and starts of the cell (``_cell_seed``: only the missing tests run, from the same starts);
    yields each new row with the cell's starts as it is measured (a Ray generator task streams them back),
    and the starts once more at the end. Ray's cancel (a KeyboardInterrupt here) ends it after SUMO
    closed; the scratch folder goes either way. The folder's name holds this worker's process id."""
    name = _cell_name(route, density)
    with tempfile.TemporaryDirectory(prefix=f"ldt-task-{os.getpid()}-") as tmp:
        cells = Path(tmp) / "cells"
        cells.mkdir()
        if seed.get("rows"):
            (cells / f"{name}.jsonl").write_text(seed["rows"], encoding="utf-8")
        if seed.get("starts"):
            (cells / f"{name}.starts.json").write_text(seed["starts"], encoding="utf-8")
        starts = cells / f"{name}.starts.json"
        for row in iter_cell(route, density, spec_dict, tmp, init=False):
            yield {"rows": [row], "starts": starts.read_text(encoding="utf-8") if starts.is_file() else None}
        yield {"rows": [], "starts": starts.read_text(encoding="utf-8") if starts.is_file() else None}


def _cell_seed(out: Path, route: int, density: str) -> dict[str, str | None]:
    """What a remote cell needs of the driver's files: the cell's rows so far and its saved starts."""
    name = _cell_name(route, density)
    rows, starts = out / "cells" / f"{name}.jsonl", out / "cells" / f"{name}.starts.json"
    return {"rows": rows.read_text(encoding="utf-8") if rows.is_file() else None,
            "starts": starts.read_text(encoding="utf-8") if starts.is_file() else None}


def _land_cell(out: Path, route: int, density: str, value: dict[str, Any]) -> None:
    """A remote cell's result into the driver's files: its starts (once) and its new rows."""
    name = _cell_name(route, density)
    starts = out / "cells" / f"{name}.starts.json"
    if value.get("starts") and (not starts.is_file() or  # the first, or a grown cell's
                                _parse_starts(value["starts"])[1] > _saved_starts(starts)[1]):
        tmp = starts.with_suffix(".tmp")
        tmp.write_text(value["starts"], encoding="utf-8")
        tmp.replace(starts)
    _append_rows(out / "cells" / f"{name}.jsonl", value["rows"])


def _cell_files(cells_dir: Path) -> list[Path]:
    """The cells' result files (not their ``.failed.jsonl`` logs)."""
    return sorted(p for p in cells_dir.glob("*.jsonl") if not p.name.endswith(".failed.jsonl"))


def _count_rows(cells_dir: Path) -> int:
    return sum(len(_done(p)) for p in _cell_files(cells_dir))


def run_matrix(spec: MatrixSpec, out_dir: str | Path, workers: int | None = None,
               progress: bool = True, executor: str = "local", address: str | None = None,
               storage: str | Path | None = None, cpus_per_test: float | None = None) -> pd.DataFrame:
    """Run every test of ``spec`` not in ``out_dir`` yet; write results, summary and figures.

    ``executor``: "local" (``workers`` side by side here) or "ray" (``address``: a Ray cluster; None: a
    local Ray instance); Ray only: ``storage``, a folder every host shares where networked run folders stay
    (None: they come back into ``OUT/runs``), and ``cpus_per_test``, what a networked test reserves."""
    if executor not in EXECUTORS:
        raise UserError(f"--executor {executor!r}: allowed: {', '.join(EXECUTORS)}")
    if executor == "ray":
        require_ray()  # not installed: one line naming the extra, before anything is written
        if workers is not None:
            raise UserError("--workers applies to the local executor; on Ray the CPUs a test declares decide "
                            "what runs side by side (networked: --cpus-per-test)")
        if storage is not None and spec.mode != "networked":
            raise UserError("--storage applies to the networked mode (the fast mode keeps no run folders)")
        if cpus_per_test is not None and (spec.mode != "networked" or not 0 < cpus_per_test <= 256):
            raise UserError(f"--cpus-per-test {cpus_per_test}: a networked test's CPUs, 0-256")
    elif address is not None or storage is not None or cpus_per_test is not None:
        raise UserError("--address, --storage and --cpus-per-test apply to --executor ray only")
    if workers is None:
        workers = 2 if spec.mode == "fast" else 1
    if not 1 <= workers <= 8:
        raise UserError(f"--workers {workers}: allowed 1-8")
    if storage is not None:
        storage = Path(storage).resolve()
        storage.mkdir(parents=True, exist_ok=True)
    if spec.mode == "networked":
        N.load_base(spec.base)  # a bad base scenario fails here, before anything is written
    bundles = spec.bundles()
    P.check_world_seed(spec.seed, bundles)  # never the traffic an agent was trained or selected on
    P.check_traffic_sides(bundles, spec.traffic_sides())
    P.check_agent_routes(bundles, spec.routes_driven())  # a right-turn agent is not run on a left turn
    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    meta_path = out / "matrix.json"
    meta = {"spec": spec.to_dict(), "mode": MODES[spec.mode],
            "world_seed": {"hil": int(spec.seed), "rule": f"training, its evaluation and seed selection use world "
                           f"seeds < {P.HIL_SEED_MIN}; the HiL matrix seeds >= {P.HIL_SEED_MIN}"},
            "bundles": {a: [{"path": b.path, "train_seed": b.train_seed, "recorded_world_seeds": list(b.world_seeds),
                             "intersection": b.intersection, "lambda": b.lambda_,
                             # the range it was trained in: a bundle of the other centre is named as such
                             "trained_range_reference": b.range_reference or "not recorded (before 2026-12-21: rsu)"}
                            for b in bs]
                        for a, bs in bundles.items()}}
    if meta_path.is_file():
        old = json.loads(meta_path.read_text(encoding="utf-8"))
        if old.get("spec") != meta["spec"]:
            if not _grows(old.get("spec"), meta["spec"]):
                raise UserError(f"{out} holds another matrix ({old.get('spec')}); give a new --out, the same "
                                "options, or the same with more --runs (the matrix grows)")
            meta["grown_from_runs"] = [*old.get("grown_from_runs", []), int(old["spec"]["runs"])]
        elif "grown_from_runs" in old:
            meta["grown_from_runs"] = old["grown_from_runs"]
    meta_path.write_text(json.dumps(meta, indent=1), encoding="utf-8")
    total = spec.n_tests * _units(bundles, spec) // len(spec.agents)
    bar = MatrixProgress(f"{spec.experiment.upper()} matrix ({spec.mode} mode)", total,
                         before=_count_rows(out / "cells"), enabled=progress)
    meta["executor"] = {"kind": executor, "address": address, "storage": None if storage is None else str(storage)}
    meta_path.write_text(json.dumps(meta, indent=1), encoding="utf-8")
    where = {"kind": executor, "address": address}
    with bar, StopSignals(signal.SIGINT):  # Ctrl-C stops the matrix, even started with SIGINT ignored
        if spec.mode == "networked":
            failed = _run_networked(spec, out, workers, bar.report if progress else None, **where,
                                    storage=storage, cpus_per_test=cpus_per_test)
        else:
            failed = _run_fast(spec, out, workers, bar.report if progress else None, **where)
    df = load_results(out)
    df.to_csv(out / "results.csv", index=False)
    df.to_parquet(out / "results.parquet", index=False)
    starts = {}
    for r, d in spec.cells:
        sp = out / "cells" / f"{_cell_name(r, d)}.starts.json"
        if sp.is_file():
            starts[_cell_name(r, d)] = json.loads(sp.read_text(encoding="utf-8"))
    meta["starts"] = starts
    meta["duplicates_removed"] = int(sum(v["duplicates_removed"] for v in starts.values()))
    short = {c: v["distinct"] for c, v in starts.items() if v["distinct"] < spec.runs}
    if short:
        meta["fewer_distinct_starts"] = short
    meta_path.write_text(json.dumps(meta, indent=1), encoding="utf-8")
    summary = summarize(df, starts=starts)
    summary.to_csv(out / "summary.csv", index=False)
    power = power_table(summary)
    power.to_csv(out / "power.csv", index=False)
    v = matrix_verdict(summary, power)
    (out / "verdict.json").write_text(json.dumps(v, indent=1, default=json_default) + "\n", encoding="utf-8")
    (out / "verdict.txt").write_text(format_verdict(v) + "\n", encoding="utf-8")
    plot_matrix(df, out)
    if failed:
        raise UserError(f"{len(failed)} test(s) failed (their run folders are kept; the same command runs them "
                        f"again): " + "; ".join(failed[:5]))
    return df


class MatrixProgress(JobProgress):
    """The matrix's progress, ``testbed.progress``'s display: a bar on a terminal, else a stderr line every
    ``every_s`` (a pipe or a log shows the matrix moving; a networked test takes ~30 s, a fast one ~1 s),
    with tests done, time elapsed and the time left.

    A resumed matrix counts only the tests of this start (the linear estimate is the rate of this
    call's tests, not flattered by the rows already on disk); the description names those rows.
    """

    def __init__(self, label: str, total: int, before: int = 0, **kw: Any) -> None:
        self.before = before
        if before:
            label += f", resumed after {before} of {total} tests"
        super().__init__(label, total=max(0, total - before), unit="tests", **kw)

    def report(self, completed: int | None = None, status: str | None = None) -> None:
        """What the matrix's loops call: ``completed`` rows on disk in all, ``status`` the test running now."""
        self.update(None if completed is None else completed - self.before, status)


def _grows(old: dict | None, new: dict) -> bool:
    """Whether ``new`` is ``old`` with more runs per cell: a matrix that grows keeps its measured runs (the
    power analysis asked for more), and their starts (``cell_starts``)."""
    if not isinstance(old, dict) or set(old) != set(new):
        return False
    rest = [k for k in new if k != "runs"]
    return all(old[k] == new[k] for k in rest) and int(new["runs"]) > int(old["runs"])


def _units(bundles: dict, spec: MatrixSpec) -> int:
    """(agent, training seed) units: each local agent's bundles, the planner once."""
    return sum(len(bundles.get(a) or [None]) for a in spec.agents)


def _run_fast(spec: MatrixSpec, out: Path, workers: int, update, kind: str = "local",
              address: str | None = None) -> list[str]:
    """One task per cell. Local: ``workers`` processes writing the cells' files themselves; on a stop, each
    ends after its current test (the cancel event). Ray: ``remote_cell`` tasks, their rows written here. A
    cell's error is raised once the others are stopped; the rows on disk stay."""
    import multiprocessing as mp

    cancel = mp.get_context("spawn").Event()
    tick = None if update is None else (lambda: update(completed=_count_rows(out / "cells")))
    with make_executor(kind, workers, address, pool="process", initializer=_init_fast_worker, initargs=(cancel,),
                       abort=cancel.set) as ex:
        if ex.remote:
            tasks = [Task(_cell_name(r, d), remote_cell, (r, d, spec.to_dict(), _cell_seed(out, r, d)), stream=True)
                     for r, d in spec.cells]
            ex.run(tasks, lambda t, v: _land_cell(out, t.args[0], t.args[1], v), tick)
        else:
            ex.run([Task(_cell_name(r, d), run_cell, (r, d, spec.to_dict(), str(out))) for r, d in spec.cells],
                   lambda t, v: None, tick)
    return []


_APPEND = threading.Lock()  # two tests of one cell append to its file from two threads


def _set_aside(run_dir: Path) -> None:
    """A run folder left by a failed or interrupted call: kept aside (named by its status), to be run again."""
    import time

    if not run_dir.exists():
        return
    try:
        status = json.loads((run_dir / "run.json").read_text(encoding="utf-8")).get("status", "incomplete")
    except (OSError, ValueError):
        status = "incomplete"
    status = status if status in ("failed", "interrupted") else "incomplete"
    run_dir.rename(run_dir.with_name(f"{run_dir.name}.{status}-{time.strftime('%Y%m%d-%H%M%S')}"))


def networked_result(route: int, density: str, agent: str, run: int, spec_dict: dict, runs_dir: str | Path,
                     cancel: threading.Event | None = None, episode: int | None = None,
                     train_seed: int = CONVENTIONAL_SEED) -> tuple[dict | None, dict | None]:
    """One networked test, its run folder ``runs_dir/<test>``: (its row, None), or (None, the failure's record)
    when its run failed. Writes no cell file: ``networked_test`` (here) or the driver of a Ray task does.

    ``cancel`` set (Ctrl-C in the matrix): a test not started yet is not started; a running one's
    ``ldt run`` process gets one SIGTERM (``networked.run_test``), stops its nodes and records
    ``interrupted``, and KeyboardInterrupt is raised here once it has ended."""
    if cancel is not None and cancel.is_set():
        raise KeyboardInterrupt
    spec = MatrixSpec.from_dict(spec_dict)
    episode = run if episode is None else int(episode)
    name = _test_name(route, density, agent, run, _named_seed(spec, agent, train_seed))
    run_dir = Path(runs_dir) / name
    _set_aside(run_dir)
    base, base_path = N.load_base(spec.base)
    data = N.pass_scenario(base, route, density, agent, episode, spec.seed, spec.max_pass_s, spec.traffic,
                         dict(spec.route_keys).get(route), spec.range_reference)
    data["name"] = name
    data = on_other_route(with_agent_bundle(on_own_twin(data, spec, route), spec, agent, train_seed), spec,
                          route, agent)
    try:
        row = N.run_test(data, run_dir, cancel)
    except UserError as exc:
        return None, {"agent": agent, "run": run, "error": str(exc), "run_dir": str(run_dir)}
    intersection, _ = ROUTES[route]
    row = {"mode": "networked", "experiment": spec.experiment, "route": route,
           "route_key": spec.route_of(route).key, "intersection": intersection, "twin": spec.twin_label(route),
           "density": density, "agent": agent, "train_seed": int(train_seed), "run": run, "episode_seed": episode,
           "world_seed": int(spec.seed), "traffic": spec.traffic, **row, "run_dir": str(run_dir), "base": base_path}
    return row, None


def _named_seed(spec: MatrixSpec, agent: str, train_seed: int) -> int | None:
    """The training seed a test's name carries: only an agent of several bundles' (``_test_name``)."""
    if agent not in dict(spec.agent_paths):
        return None
    return train_seed if len(spec.bundles_of(agent)) > 1 else None


def _log_failure(out: Path, route: int, density: str, failure: dict) -> None:
    with _APPEND, open(out / "cells" / f"{_cell_name(route, density)}.failed.jsonl", "a", encoding="utf-8") as fh:
        fh.write(json.dumps(failure) + "\n")


def networked_test(route: int, density: str, agent: str, run: int, spec_dict: dict, out_dir: str,
                   cancel: threading.Event | None = None, episode: int | None = None,
                   train_seed: int = CONVENTIONAL_SEED) -> str | None:
    """One networked test here (``networked_result`` into ``OUT/runs``): its row appended to the cell's file,
    or its failure logged in the cell's ``.failed.jsonl``; returns the error or None."""
    out = Path(out_dir)
    row, failure = networked_result(route, density, agent, run, spec_dict, out / "runs", cancel, episode,
                                    train_seed)
    if failure is not None:
        _log_failure(out, route, density, failure)
        return f"{Path(failure['run_dir']).name}: {failure['error']}"  # the test's name
    _append_rows(out / "cells" / f"{_cell_name(route, density)}.jsonl", [row])
    return None


def remote_networked_test(route: int, density: str, agent: str, run: int, spec_dict: dict, storage: str | None,
                          episode: int, train_seed: int) -> dict[str, Any]:
    """A networked test as a Ray task, on any host: ``networked_result`` with its run folder in
    ``storage/runs`` (a folder every host shares: it stays there) or in a scratch folder of this worker,
    packed into the result (``executors.pack_folder``) and removed. Ray's cancel (a KeyboardInterrupt here)
    stops its ``ldt run`` as Ctrl-C does."""
    if storage is not None:
        row, failure = networked_result(route, density, agent, run, spec_dict, Path(storage) / "runs",
                                        None, episode, train_seed)
        return {"row": row, "failure": failure, "folder": None}
    tmp = Path(tempfile.mkdtemp(prefix=f"ldt-task-{os.getpid()}-"))
    try:
        row, failure = networked_result(route, density, agent, run, spec_dict, tmp, None, episode, train_seed)
        folder = Path((row or failure)["run_dir"])  # tmp / the test's name
        return {"row": row, "failure": failure, "folder": pack_folder(folder) if folder.is_dir() else None}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _land_networked(out: Path, task: Task, value: dict[str, Any], failed: list[str]) -> None:
    """A remote networked test's result into the driver's files: its run folder into ``OUT/runs`` (unless it
    stays on the shared storage), then its row (naming where its run folder is) or its failure."""
    route, density = task.args[0], task.args[1]
    result = value["row"] if value["row"] is not None else value["failure"]
    if value["folder"] is not None:
        run_dir = out / "runs" / task.key
        _set_aside(run_dir)
        unpack_folder(value["folder"], run_dir)
        result = result | {"run_dir": str(run_dir)}
    if value["row"] is None:
        _log_failure(out, route, density, result)
        failed.append(f"{task.key}: {result['error']}")
    else:
        _append_rows(out / "cells" / f"{_cell_name(route, density)}.jsonl", [result])


def _run_networked(spec: MatrixSpec, out: Path, workers: int, update, kind: str = "local",
                   address: str | None = None, storage: Path | None = None,
                   cpus_per_test: float | None = None) -> list[str]:
    """Every test not done yet, run k of every cell and agent before run k + 1 (partial results stay paired).

    Each test is its own ``ldt run`` child process in a session of its own
    (``networked.run_test``); tests side by side are waited on from threads of this process.
    A Ctrl-C or SIGTERM reaches this process only, and each running test gets it as one SIGTERM:
    with one worker, the wait in this thread passes it on; with more, it sets ``cancel``, and each
    test's waiting thread passes one SIGTERM to its ``ldt run``, which stops its nodes and records
    ``interrupted``. No queued test starts after it. On Ray each test is a ``remote_networked_test``
    task reserving ``cpus_per_test`` (default ``NETWORKED_TEST_CPUS``, at most a node's CPUs); Ray's
    cancel stops a running one the same way. A test lost on the cluster more than Ray retries it is
    logged as failed, as a failed run is, and run again by the next call."""
    (out / "runs").mkdir(exist_ok=True)
    done = {cell: _done(out / "cells" / f"{_cell_name(*cell)}.jsonl") for cell in spec.cells}
    bundles = spec.bundles()
    # (agent, training seed, the seed its test names carry): every seed of a local agent, the planner once
    units = [(a, _seed_of(b), _named_seed(spec, a, _seed_of(b)))
             for a in spec.agents for b in (bundles.get(a) or [None])]
    episodes = _networked_starts(spec, out)
    todo = [(r, d, a, s, named, k) for k in range(spec.runs) for (r, d) in spec.cells for a, s, named in units
            if k < len(episodes[(r, d)]) and (a, s, k) not in done[(r, d)]]
    failed: list[str] = []
    cancel = threading.Event()

    def tick() -> None:
        if update is not None:
            update(completed=_count_rows(out / "cells"))

    def on_error(task: Task, exc: BaseException) -> None:
        if not isinstance(exc, UserError):
            raise exc
        r, d, a, k = task.args[:4]  # a test lost on the cluster: logged as a failed run is
        _log_failure(out, r, d, {"agent": a, "run": k, "error": str(exc), "run_dir": str(out / "runs" / task.key)})
        failed.append(f"{task.key}: {exc}")

    # one worker: in this thread, so Ctrl-C reaches run_test's wait, which passes one SIGTERM on; more:
    # threads, told by ``cancel``
    with make_executor(kind, workers, address, pool="inline" if workers == 1 else "thread",
                       abort=cancel.set) as ex:
        if ex.remote:
            most = ex.largest_node_cpus()  # 0: no worker node up yet (an autoscaling cluster adds them)
            cpus = cpus_per_test if cpus_per_test is not None else \
                (min(NETWORKED_TEST_CPUS, most) if most > 0 else NETWORKED_TEST_CPUS)
            tasks = [Task(_test_name(r, d, a, k, named), remote_networked_test,
                          (r, d, a, k, spec.to_dict(), None if storage is None else str(storage), episodes[(r, d)][k],
                           s), num_cpus=cpus) for r, d, a, s, named, k in todo]
            ex.run(tasks, lambda t, v: _land_networked(out, t, v, failed), tick, on_error)
        else:
            tasks = [Task(_test_name(r, d, a, k, named), networked_test,
                          (r, d, a, k, spec.to_dict(), str(out), cancel if workers > 1 else None, episodes[(r, d)][k],
                           s)) for r, d, a, s, named, k in todo]
            ex.run(tasks, lambda t, err: failed.append(err) if err else None, tick, on_error,
                   on_start=None if update is None else (lambda t: update(status=t.key)))
    return failed


def _networked_starts(spec: MatrixSpec, out: Path) -> dict[tuple[int, str], tuple[int, ...]]:
    """Each cell's distinct starts for the networked tests, found by the fast mode's search (the same start
    rule: the networked ego starts at that moment or a little later, when its own spot is free)."""
    from testbed.rl.env import LocalDrivingEnv

    got = {}
    for r, d in spec.cells:
        path = out / "cells" / f"{_cell_name(r, d)}.starts.json"
        if starts_cover(path, spec.runs):
            got[(r, d)] = cell_starts(None, spec.runs, path).episode_seeds
            continue
        traffic = {} if spec.traffic == "reactive" else {"traffic": spec.traffic}
        with LocalDrivingEnv(ROUTES[r][0], route=spec.route_of(r), density=d, seed=spec.seed,
                             config=spec.env_config(), **traffic) as env:
            got[(r, d)] = cell_starts(env, spec.runs, path).episode_seeds
    return got


def load_results(out_dir: str | Path) -> pd.DataFrame:
    """Every cell's rows (the last of a test's, if it ran twice). A networked row made before 2026-12-22
    lacks ``passive_collisions``: it is read from the test's run folder, where it is kept (its ``run_dir``,
    else ``OUT/runs/`` of that name: a relative ``run_dir`` is relative to where the matrix ran)."""
    rows, unknown = [], 0
    for p in _cell_files(Path(out_dir) / "cells"):
        for line in p.read_text(encoding="utf-8").splitlines():
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if row.get("mode") == "networked" and "passive_collisions" not in row:
                where = Path(row.get("run_dir") or "")
                found = N.passive_collisions(where if where.is_dir() else Path(out_dir) / "runs" / where.name)
                if found is not None:
                    row["passive_collisions"] = found
                else:
                    unknown += row.get("traffic") == "replay" and bool(row.get("collisions"))
            rows.append(row)
    if unknown:
        log.warning("%s: %d networked replay row(s) with a collision have no passive_collisions and no run folder "
                    "to read it from: every collision of theirs counts as the ego's", out_dir, unknown)
    df = pd.DataFrame(rows)
    if len(df):
        if "train_seed" not in df:
            df["train_seed"] = CONVENTIONAL_SEED
        df["train_seed"] = df["train_seed"].fillna(CONVENTIONAL_SEED).astype(int)
        key = ["route", "density", "agent", "train_seed", "run"]
        df = df.drop_duplicates(key, keep="last")
        df = df.sort_values(key).reset_index(drop=True)
    return df


def _prepared(df: pd.DataFrame, cap_s: float | None) -> tuple[pd.DataFrame, float]:
    """The rows with the columns the summary needs, old result folders included; the censoring cap."""
    d = df.copy()
    if "train_seed" not in d:
        d["train_seed"] = CONVENTIONAL_SEED
    d["train_seed"] = d["train_seed"].fillna(CONVENTIONAL_SEED).astype(int)
    d["has_pass"] = d["pass_started"].fillna(False).astype(bool) if "pass_started" in d else True
    d["agent_drove"] = d.apply(P.agent_drove, axis=1).astype(bool) if len(d) else True
    for col, default in (("near_misses", 0), ("min_ttc_s", math.inf), ("timed_out", False), ("collisions", 0)):
        if col not in d:
            d[col] = default
    d["completed"] = d["completed"].fillna(False).astype(bool)
    d["timed_out"] = d["timed_out"].fillna(False).astype(bool)
    coll = d["collisions"].fillna(0).astype(float)
    passive = d["passive_collisions"].fillna(0).astype(float) if "passive_collisions" in d else 0.0 * coll
    d["passive_collisions"] = passive
    replay = d["traffic"].eq("replay") if "traffic" in d else False
    # the collision rate counts the passes with a collision; in replay only those the ego drove into: the
    # recording cannot brake for the ego, so its objects running into a waiting ego are the replay's doing
    d["collided"] = np.where(replay, coll - passive > 0, coll > 0)
    tt = pd.to_numeric(d["travel_time_s"], errors="coerce")
    if cap_s is None:
        timed = tt[d["timed_out"] & d["has_pass"]]
        cap_s = float(timed.max()) if len(timed.dropna()) else 60.0
    # every pass counts: completed = an event at its travel time; otherwise censored at the pass cap
    d["tt_obs"] = np.where(d["completed"], tt, np.maximum(tt.fillna(cap_s), cap_s))
    return d, float(cap_s)


def _compare(loc: pd.DataFrame, conv: pd.DataFrame, rng: np.random.Generator, n_boot: int) -> dict:
    """One local agent's rows against the planner's on the same starts: every measure of the summary.

    A pass the agent did not drive (``protocol.agent_drove``) is left out of every measure and counted apart
    (``not_driven_local``), with the passes its download reached only inside the range
    (``late_download_local``: the agent drove the rest of them)."""
    not_driven = int((~loc["agent_drove"]).sum())
    late = int((loc["agent_drove"] & loc["has_pass"] & loc["download_before_range"].eq(False)).sum()) \
        if "download_before_range" in loc else 0
    loc = loc[loc["agent_drove"]]
    key = ["density", "run"]
    c = conv.set_index(key)
    c = c[~c.index.duplicated(keep="last")]
    by_seed = []  # per training seed: (local rows, planner rows) of the starts where both had a pass
    for _, ls in loc.groupby("train_seed", sort=True):
        ls = ls.set_index(key)
        both = ls.index.intersection(c.index)
        ok = ls.loc[both, "has_pass"].to_numpy(bool) & c.loc[both, "has_pass"].to_numpy(bool)
        both = both[ok]
        if len(both):
            by_seed.append((ls.loc[both], c.loc[both]))
    row: dict = {"seeds": int(loc["train_seed"].nunique()), "pairs": int(sum(len(a) for a, _ in by_seed)),
                 "not_driven_local": not_driven, "late_download_local": late}

    def boot(col: str, stat: str, where=None):
        lv, cv = [], []
        for a, b in by_seed:
            x, y = a[col].astype(float).to_numpy(), b[col].astype(float).to_numpy()
            if where is not None:
                m = where(a, b)
                x, y = np.where(m, x, np.nan), np.where(m, y, np.nan)
            lv.append(x)
            cv.append(y)
        return ST.hierarchical_bootstrap(lv, cv, rng, n_boot, stat)

    for col, name in (("mean_safety", "safety"), ("normalized_reward", "combined_reward")):
        est, lo, hi, n, _ = boot(col, "pct")
        row |= {f"{name}_change_pct": est, f"{name}_ci_lo": lo, f"{name}_ci_hi": hi, f"{name}_pairs": n}
    # the old comparison, over pairs where both completed (kept beside the censored one below)
    est, lo, hi, n, _ = boot("travel_time_s", "pct",
                             lambda a, b: a["completed"].to_numpy(bool) & b["completed"].to_numpy(bool))
    row |= {"travel_time_change_pct": est, "travel_time_ci_lo": lo, "travel_time_ci_hi": hi, "travel_time_pairs": n}
    for col, name in (("collided", "collision_rate"), ("near_misses", "near_misses")):
        est, lo, hi, _, _ = boot(col, "diff")
        row |= {f"{name}_diff": est, f"{name}_diff_ci_lo": lo, f"{name}_diff_ci_hi": hi}
    lp, cp = loc[loc["has_pass"]], conv[conv["has_pass"]]
    row |= {"passes_local": int(len(lp)), "passes_conventional": int(len(cp)),
            "no_pass_local": int((~loc["has_pass"]).sum()), "no_pass_conventional": int((~conv["has_pass"]).sum()),
            "completed_n_local": int(lp["completed"].sum()), "completed_n_conventional": int(cp["completed"].sum()),
            "timed_out_local": int(lp["timed_out"].sum()), "timed_out_conventional": int(cp["timed_out"].sum()),
            "completed_local": float(lp["completed"].mean()) if len(lp) else math.nan,
            "completed_conventional": float(cp["completed"].mean()) if len(cp) else math.nan,
            "collisions_local": int(lp["collisions"].fillna(0).sum()),
            "collisions_conventional": int(cp["collisions"].fillna(0).sum()),
            "passive_collisions_local": int(lp["passive_collisions"].sum()),
            "passive_collisions_conventional": int(cp["passive_collisions"].sum()),
            "collision_rate_local": float(lp["collided"].mean()) if len(lp) else math.nan,
            "collision_rate_conventional": float(cp["collided"].mean()) if len(cp) else math.nan,
            "near_misses_per_pass_local": float(lp["near_misses"].astype(float).mean()) if len(lp) else math.nan,
            "near_misses_per_pass_conventional": float(cp["near_misses"].astype(float).mean()) if len(cp) else math.nan,
            "min_ttc_median_local": float(np.median(lp["min_ttc_s"].astype(float))) if len(lp) else math.nan,
            "min_ttc_median_conventional": float(np.median(cp["min_ttc_s"].astype(float))) if len(cp) else math.nan}
    for who, rows_ in (("local", lp), ("conventional", cp)):
        if len(rows_):
            km = ST.kaplan_meier(rows_["tt_obs"].to_numpy(float), rows_["completed"].to_numpy(bool))
            row |= {f"km_median_{who}": km.median, f"km_median_{who}_lo": km.median_lo,
                    f"km_median_{who}_hi": km.median_hi}
        else:
            row |= {f"km_median_{who}": math.nan, f"km_median_{who}_lo": math.nan, f"km_median_{who}_hi": math.nan}
    lr = ST.logrank(lp["tt_obs"], lp["completed"], cp["tt_obs"], cp["completed"], lp["density"], cp["density"]) \
        if len(lp) and len(cp) else ST.LogRank(math.nan, math.nan, math.nan, 0.0, 0.0, 0.0)
    row |= {"logrank_z": lr.z, "logrank_chi2": lr.chi2, "logrank_p": lr.pvalue}
    # power: runs per cell that detect a 5 % change of the mean safety reward (two-sided 0.05, 80 %)
    diffs = [a["mean_safety"].astype(float).to_numpy() - b["mean_safety"].astype(float).to_numpy() for a, b in by_seed]
    conv_mean = float(np.nanmean(np.concatenate([b["mean_safety"].astype(float).to_numpy() for _, b in by_seed]))) \
        if by_seed else math.nan
    pw = ST.runs_for_power(diffs, POWER_CHANGE * abs(conv_mean)) if by_seed and math.isfinite(conv_mean) else None
    cells = int(loc["density"].nunique()) or 1
    row |= {"power_sd_within": pw.sd_within if pw else math.nan, "power_sd_between": pw.sd_between if pw else math.nan,
            "power_delta": pw.delta if pw else math.nan,
            "power_runs_per_seed": pw.runs if pw else math.nan,
            "power_runs_per_cell": (math.ceil(pw.runs / cells) if pw and math.isfinite(pw.runs) else
                                    (pw.runs if pw else math.nan)),
            "runs_per_cell": int(loc["run"].nunique())}
    return row


#: the change of the mean safety reward the power analysis sizes the matrix for (5 %)
POWER_CHANGE = 0.05


def summarize(df: pd.DataFrame, seed: int = 0, starts: dict | None = None, n_boot: int = 10_000,
              cap_s: float | None = None) -> pd.DataFrame:
    """Each local agent against the conventional planner, per route, per density and pooled over densities.

    Safety reward, combined reward: change of the mean in % of the planner's, 95 % hierarchical
    bootstrap (training seeds, then runs, each paired with the planner's run at the same start;
    over the starts where both had a pass). Collision rate (share of passes with a collision; in
    replay a collision the ego drove into, the passive ones counted apart) and
    near misses per pass: differences, same bootstrap. Completion: over the tests that had a pass
    (those without are counted apart). Travel time: every pass, a pass that did not complete
    censored at the pass cap (``cap_s``; default the longest timed-out pass, else 60 s):
    Kaplan-Meier medians with 95 % intervals and the log-rank test (stratified by density when
    pooled). Power: runs per cell for a 5 % change of the mean safety reward
    (``stats.runs_for_power``). The old travel-time change over pairs where both completed stays."""
    rows = []
    if not len(df) or "conventional" not in set(df["agent"]):
        return pd.DataFrame(rows)
    d, cap = _prepared(df, cap_s)
    rng = np.random.default_rng(seed)
    starts = starts or {}
    for route in sorted(d["route"].unique()):
        conv_r = d[(d["route"] == route) & (d["agent"] == "conventional")]
        for agent in sorted(a for a in d["agent"].unique() if a != "conventional"):
            loc_r = d[(d["route"] == route) & (d["agent"] == agent)]
            if not len(loc_r):
                continue
            dens = [x for x in DENSITIES if x in set(loc_r["density"])]
            dens += sorted(set(loc_r["density"]) - set(dens))
            for density in [*dens, "pooled"]:
                loc = loc_r if density == "pooled" else loc_r[loc_r["density"] == density]
                conv = conv_r if density == "pooled" else conv_r[conv_r["density"] == density]
                if not len(conv):
                    continue
                mode = str(loc["mode"].iloc[0]) if "mode" in loc else "fast"
                experiment = str(loc["experiment"].iloc[0]) if "experiment" in loc else "hil"
                traffic = str(loc["traffic"].iloc[0]) if "traffic" in loc else "reactive"
                row = {"route": int(route), "agent": agent, "density": density, "mode": mode, "traffic": traffic,
                       "experiment": experiment, **_compare(loc, conv, rng, n_boot), "censor_cap_s": cap}
                cells = [_cell_name(int(route), x) for x in (dens if density == "pooled" else [density])]
                row["duplicates_removed"] = int(sum(starts.get(c, {}).get("duplicates_removed", 0) for c in cells))
                paper = PAPER.get((experiment, agent, int(route)))
                row |= {"paper_safety_pct": paper[0] if paper else None,
                        "paper_travel_time_pct": paper[1] if paper else None}
                rows.append(row)
    return pd.DataFrame(rows)


def power_table(summary: pd.DataFrame) -> pd.DataFrame:
    """The power analysis's columns of the summary: runs per cell for a 5 % change of the mean safety reward."""
    cols = ["route", "agent", "density", "seeds", "pairs", "runs_per_cell", "power_delta", "power_sd_within",
            "power_sd_between", "power_runs_per_seed", "power_runs_per_cell"]
    if not len(summary):
        return pd.DataFrame(columns=cols)
    return summary[cols].copy()


def format_power(summary: pd.DataFrame) -> str:
    if not len(summary):
        return ""
    lines = [f"power: runs per cell to detect a {100 * POWER_CHANGE:g} % change of the mean safety reward (two-sided "
             f"alpha 0.05, power 80 %), from the measured paired differences:", f"  {ST.POWER_FORMULA}",
             "  (pooled rows: the runs per seed over the densities pooled, divided by the number of cells)",
             f"  {'route':>5} {'agent':<8} {'density':<8} {'runs':>5} {'delta':>7} {'sd_w':>7} {'sd_b':>7} "
             f"{'runs/cell needed':>16}"]
    for _, r in summary.iterrows():
        need = float(r["power_runs_per_cell"])
        need_s = "-" if math.isnan(need) else ("more seeds" if math.isinf(need) else str(int(need)))
        lines.append(f"  {int(r['route']):>5} {r['agent']:<8} {r['density']:<8} {int(r['runs_per_cell']):>5} "
                     f"{r['power_delta']:>7.4f} {r['power_sd_within']:>7.4f} {r['power_sd_between']:>7.4f} "
                     f"{need_s:>16}")
    return "\n".join(lines)


def matrix_verdict(summary: pd.DataFrame, power: pd.DataFrame | None = None) -> dict:
    """The claim's verdict (``protocol.verdict``) with the power it was reached at."""
    rows = summary.to_dict(orient="records") if len(summary) else []
    v = P.verdict(rows, {r: i for r, (i, _) in ROUTES.items()})
    for a, info in v["agents"].items():
        own = [r for r in rows if r["agent"] == a and r["density"] == "pooled"
               and ROUTES.get(int(r["route"]), (None,))[0] == info["own_intersection"]]
        if own:
            info["runs_per_cell"] = int(own[0]["runs_per_cell"])
            info["seeds"] = int(own[0]["seeds"])
            info["power_runs_per_cell_needed"] = own[0]["power_runs_per_cell"]
    return v


def format_verdict(v: dict) -> str:
    lines = [f"verdict on the claim: {v['claim'].upper()}"]
    for a, info in v["agents"].items():
        need = info.get("power_runs_per_cell_needed")
        at = (f" ({info.get('seeds', '?')} seed(s), {info.get('runs_per_cell', '?')} runs per cell; a 5 % safety "
              f"change needs {need if need is None or not np.isfinite(need) else int(need)} runs per cell)")
        lines.append(f"  {a} (own intersection {info['own_intersection']}): {info['result']}: "
                     f"{'; '.join(info['why'])}{at}")
    lines.append("rule:")
    lines += ["  " + ln for ln in v["rule"].splitlines()]
    return "\n".join(lines)


def plot_matrix(df: pd.DataFrame, out_dir: str | Path) -> list[Path]:
    """``OUT/fig-route-<n>.png``, the paper's Figs. 8 and 9 with its printed values (``testbed.drive.figures``)."""
    from testbed.drive.figures import plot_matrix as plot

    return plot(df, out_dir)


def _num(x, fmt: str = "+.1f") -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "-"
    if math.isnan(x):
        return "-"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return format(x, fmt)


def _ci(est, lo, hi, scale: float = 1.0) -> str:
    return f"{_num(scale * est)} [{_num(scale * lo)}, {_num(scale * hi)}]"


def _coll(r, who: str) -> str:
    """Collisions, with the passive ones (objects that drove into the ego) in brackets."""
    p = r.get(f"passive_collisions_{who}", 0)
    p = 0 if p is None or (isinstance(p, float) and math.isnan(p)) else int(p)
    return f"{int(r[f'collisions_{who}'])} ({p})"


def _lc(a, b, fmt: str, suffix: str = "") -> str:
    def one(x) -> str:
        t = _num(x, fmt)
        return t if t == "-" else t + suffix

    return f"{one(a)}/{one(b)}"


def _count(r, key: str) -> int | None:
    v = r.get(key)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(v) else int(round(v))


def why_no_value(r, who: str) -> str | None:
    """Why a cell of ``who`` ("local" or "conventional") has no travel time: "0 of 4 completed: timed out", "no
    pass (0 of 2 tests)"; None when a pass completed (or the row predates the counts)."""
    passes, no_pass = _count(r, f"passes_{who}"), _count(r, f"no_pass_{who}")
    done, timed = _count(r, f"completed_n_{who}"), _count(r, f"timed_out_{who}")
    if passes is None:
        return None
    if passes == 0:
        return f"no pass (0 of {passes + (no_pass or 0)} tests)"
    if done is None or done > 0:
        return None
    if timed is None:
        return f"0 of {passes} completed"
    if timed == passes:
        return f"0 of {passes} completed: timed out"
    return f"0 of {passes} completed: {timed} timed out, {passes - timed} ended otherwise"


def _why_no_pair(r) -> str | None:
    """Why a paired comparison (safety, reward) has no value: no start where both had a pass."""
    if _count(r, "pairs") != 0:
        return None
    who = [w for w in ("local", "conventional") if _count(r, f"passes_{w}") == 0]
    return "no pair: " + (f"{who[0]} had no pass" if len(who) == 1 else "no pass" if who else "no common start")


def _fallback_lines(summary: pd.DataFrame) -> list[str]:
    """The pooled rows whose local agent did not drive some passes, or reached the CAV only inside the range."""
    out = []
    for _, r in summary.iterrows():
        nd, late = _count(r, "not_driven_local") or 0, _count(r, "late_download_local") or 0
        if r["density"] == "pooled" and (nd or late):
            out.append(f"  route {int(r['route'])} {r['agent']}: " + "; ".join(
                ([f"{nd} pass(es) driven by the planner, left out above"] if nd else [])
                + ([f"{late} driven from a download that came inside the range"] if late else [])))
    return ["", "local agent not driving (networked: its download failed, was refused or came after the pass):",
            *out] if out else []


def format_summary(summary: pd.DataFrame, verdict: dict | None = None) -> str:
    """The summary as two text tables (safety; completion and travel time), then the power and the verdict."""
    if not len(summary):
        return "no local agent / conventional pairs to compare"
    mode = str(summary["mode"].iloc[0])
    traffic = str(summary["traffic"].iloc[0]) if "traffic" in summary else "reactive"
    lines = [f"mode: {MODES.get(mode, mode)}; traffic: {TRAFFIC.get(traffic, traffic)}",
             "safety (local vs conventional; 95 % hierarchical bootstrap: training seeds, then paired runs)",
             f"{'route':>5} {'agent':<8} {'density':<8} {'seeds':>5} {'pairs':>5} {'safety %':>8} {'95 % CI':>26} "
             f"{'paper':>6} {'coll/pass l/c':>13} {'diff pp [95 % CI]':>22} {'near/pass l/c':>13} "
             f"{'minTTC med l/c':>14} {'coll (passive) l/c':>18} {'dup':>4}"]
    for _, r in summary.iterrows():
        safety_ci = _why_no_pair(r) or f"[{_num(r['safety_ci_lo'])}, {_num(r['safety_ci_hi'])}]"
        lines.append(
            f"{int(r['route']):>5} {r['agent']:<8} {r['density']:<8} {int(r['seeds']):>5} {int(r['pairs']):>5} "
            f"{_num(r['safety_change_pct']):>8} {safety_ci:>26} "
            f"{_num(r['paper_safety_pct']):>6} "
            f"{_lc(r['collision_rate_local'], r['collision_rate_conventional'], '.2f'):>13} "
            f"{_ci(r['collision_rate_diff'], r['collision_rate_diff_ci_lo'], r['collision_rate_diff_ci_hi'], 100):>22} "
            f"{_lc(r['near_misses_per_pass_local'], r['near_misses_per_pass_conventional'], '.2f'):>13} "
            f"{_lc(r['min_ttc_median_local'], r['min_ttc_median_conventional'], '.1f'):>14} "
            f"{_coll(r, 'local') + '/' + _coll(r, 'conventional'):>18} "
            f"{int(r['duplicates_removed']):>4}")
    lines += ["", f"completion (over tests with a pass; no pass: counted apart) and travel time in the range "
              f"(every pass; not completed = censored at {_num(summary['censor_cap_s'].iloc[0], '.0f')} s: "
              f"Kaplan-Meier median [95 % CI], log-rank)",
              f"{'route':>5} {'agent':<8} {'density':<8} {'done loc/conv':>13} {'no pass l/c':>11} "
              f"{'KM median local':>30} {'KM median conv':>30} {'log-rank z':>10} {'p':>7} {'paper tt':>8} "
              f"{'tt % both done (n)':>22} {'reward % [95 % CI]':>26}"]
    for _, r in summary.iterrows():
        def km(who, r=r):
            return why_no_value(r, who) or (f"{_num(r[f'km_median_{who}'], '.1f')} "
                                            f"[{_num(r[f'km_median_{who}_lo'], '.1f')}, "
                                            f"{_num(r[f'km_median_{who}_hi'], '.1f')}]")

        both = _num(r['travel_time_change_pct']) + ' (' + str(int(r['travel_time_pairs'])) + ')'
        if int(r["travel_time_pairs"]) == 0:
            both = "no pair both completed"
        reward = _why_no_pair(r) or _ci(r['combined_reward_change_pct'], r['combined_reward_ci_lo'],
                                        r['combined_reward_ci_hi'])
        lines.append(
            f"{int(r['route']):>5} {r['agent']:<8} {r['density']:<8} "
            f"{_lc(100 * r['completed_local'], 100 * r['completed_conventional'], '.0f', '%'):>13} "
            f"{_lc(r['no_pass_local'], r['no_pass_conventional'], '.0f'):>11} "
            f"{km('local'):>30} {km('conventional'):>30} {_num(r['logrank_z'], '+.2f'):>10} "
            f"{_num(r['logrank_p'], '.3f'):>7} {_num(r['paper_travel_time_pct']):>8} "
            f"{both:>22} {reward:>26}")
    lines += _fallback_lines(summary)
    lines += ["", format_power(summary)]
    if verdict is not None:
        lines += ["", format_verdict(verdict)]
    return "\n".join(lines)
