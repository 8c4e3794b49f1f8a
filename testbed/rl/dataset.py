"""Offline-RL transitions from recorded object logs: one intersection, one movement (straight / left / right).

What a transition is
--------------------
- Episodes are vehicle tracks (a track's most frequent category is in ``VEHICLE_CATEGORIES``) whose
  ``direction`` is the requested one; a track is ``(rsu_id, track_id)`` when the log has ``rsu_id``.
  A track is cut where two of its rows are not one frame apart (tracker gap, or rows dropped by a
  condition filter): each piece is an episode of its own.
- For each row of an episode the ego state is the row and the objects are all other rows of the same
  frame (of the same RSU): every category, false positives included, as the RSU published them. The
  observation is :func:`testbed.rl.observation.encode_frames` with ``max_range_m``.
- ``a_t = [v_x, v_y, yaw_rate]`` (m/s, m/s, rad/s, RSU frame) are finite differences between the
  row at t and the row at t+1: ``(x' - x) / dt``, ``(y' - y) / dt``, ``wrap(yaw' - yaw) / dt`` with
  ``dt = t' - t`` the rows' actual time step.
- ``r_t`` is the reward of ``o_{t+1}`` (:mod:`testbed.rl.reward`: the state the action led to), with
  ``lateral_offset`` = Delta at t+1: by default the distance to the centreline of the track's own
  movement (:meth:`testbed.rl.lanes.LaneMap.movement_offset`: the route of the requested direction
  from the approach the track fits best), the reference the closed-loop evaluation uses too; and
  r_effi's v_max the speed limit of that route when the reward profile says ``v_max_kmh: route``.
  ``reward_terms`` = (r_safety, r_effi, r_dev) of the same state; the reward is computed from the
  float32 values that are stored, so it can be recomputed from the file exactly.
- ``terminals`` = 1 on the last transition of a track that *drove out*: its last row is within
  ``exit_margin_m`` (5 m) of the edge of the RSU's sensor range (centre distance from the RSU >=
  ``sensor_range_m - exit_margin_m``), it got there by moving out (its last distance is at least
  ``exit_margin_m`` more than its smallest), and the log goes on after it (it is not cut by the end
  of the recording). ``timeouts`` = 1 on the last transition of every other episode: cut by a gap,
  by the end of the log, by the tracker losing it inside the area, or by a condition filter. (D4RL
  conventions: a terminal is a true end, a timeout a truncation to bootstrap through.)
- Condition tags: the declared tag columns (``time_of_day``, ``weather``) and any other string column
  that is not part of the schema are carried per transition (the value at t) as ``condition_<name>``
  unicode arrays; ``conditions={"weather": "rain"}`` (or a list of values) keeps the rows that match.

File (``Dataset.save``): ``np.savez`` (never pickle; loads with ``allow_pickle=False``) holding
``observations`` float32 (N, 36), ``actions`` float32 (N, 3), ``rewards`` float32 (N,),
``next_observations`` float32 (N, 36), ``terminals`` float32 (N,), ``timeouts`` float32 (N,),
``episode`` int64 (N,) (0..E-1, in order), ``t`` float64 (N,) (time of o_t, s), ``lateral_offset``
float32 (N,) (Delta at t+1, m), ``reward_terms`` float32 (N, 3) (safety, effi, dev), ``meta_json`` (a
0-d unicode array, the JSON of :attr:`Dataset.meta`), plus one ``condition_<name>`` (N,) unicode array
per condition column when the logs had any. :func:`dataset_sha256` is a hash of the arrays' contents
(names, dtypes, shapes, bytes; ``meta_json`` left out, since it holds the build time), so the same
transitions give the same hash whenever and wherever they were saved (zip entries carry timestamps,
a file checksum would not).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import time
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed import __version__
from testbed.config import json_default
from testbed.errors import UserError
from testbed.rl.observation import (
    DEFAULT_MAX_RANGE_M,
    EMPTY_BEARING_RAD,
    MIN_OBJECT_SIZE_M,
    OBS_DIM,
    OBS_FIELDS,
    STATE_DIM,
    empty_slots,
    encode_frames,
)
from testbed.rl.reward import (
    REWARD_DIRECTIONS,
    RewardConfig,
    crossing_turn,
    load_reward_config,
    reward_from_observation,
)
from testbed.twin.fit import check_logs
from testbed.twin.folder import TWIN_PROFILE
from testbed.twin.frame import CATEGORIES, CATEGORY_CODE, DIRECTIONS, VEHICLE_CATEGORIES, wrap_angle
from testbed.twin.replay import file_sha256

FORMAT = "ldt-rl-transitions"
FORMAT_VERSION = 1
ACTION_FIELDS = ("v_x", "v_y", "yaw_rate")
ACTION_UNITS = ("m/s", "m/s", "rad/s")
ACTION_DIM = 3
REWARD_TERMS = ("safety", "effi", "dev")
#: the declared condition-tag columns of the log schema
CONDITION_COLUMNS = ("time_of_day", "weather")
CONDITION_PREFIX = "condition_"
#: a track drove out when it ended within this of the sensor range's edge (m), moving out
DEFAULT_EXIT_MARGIN_M = 5.0
#: simulated logs recorded with a world seed from here on are the HiL matrix's traffic, never training data
#: (the same limit as testbed.rl.sweep.TRAINING_WORLD_SEED_LIMIT and testbed.drive.protocol.HIL_SEED_MIN)
TRAINING_WORLD_SEED_LIMIT = 1000

#: every array of a dataset file: (dtype, shape after N)
ARRAYS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "observations": (np.dtype(np.float32), (OBS_DIM,)),
    "actions": (np.dtype(np.float32), (ACTION_DIM,)),
    "rewards": (np.dtype(np.float32), ()),
    "next_observations": (np.dtype(np.float32), (OBS_DIM,)),
    "terminals": (np.dtype(np.float32), ()),
    "timeouts": (np.dtype(np.float32), ()),
    "episode": (np.dtype(np.int64), ()),
    "t": (np.dtype(np.float64), ()),
    "lateral_offset": (np.dtype(np.float32), ()),
    "reward_terms": (np.dtype(np.float32), (len(REWARD_TERMS),)),
}

LateralOffset = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- the dataset

@dataclass
class Dataset:
    """Transitions of one intersection and movement (arrays as in the module docstring) and their metadata."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    episode: np.ndarray
    t: np.ndarray
    lateral_offset: np.ndarray
    reward_terms: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    #: condition column -> (N,) unicode array of the tag at t
    conditions: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.rewards))

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self.episode) else 0

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array the file holds but ``meta_json``, by key."""
        out = {k: getattr(self, k) for k in ARRAYS}
        out.update({CONDITION_PREFIX + k: v for k, v in sorted(self.conditions.items())})
        return out

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` (``np.savez``, no pickle) to exactly ``path``; returns it."""
        path = Path(path)
        if not path.parent.exists():
            raise UserError(f"{path}: folder {str(path.parent)!r} does not exist")
        _check_arrays(self.arrays(), str(path))
        meta_json = json.dumps(self.meta, sort_keys=True, default=json_default)
        with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
            np.savez(f, **self.arrays(), meta_json=np.array(meta_json))
        return path

    def sha256(self) -> str:
        """Content hash of the arrays (see :func:`dataset_sha256`)."""
        return _content_sha256(self.arrays())

    def summary(self) -> dict[str, Any]:
        """Counts and statistics, plain Python types."""
        n = len(self)
        ep = self.episode
        lengths = np.bincount(ep) if n else np.zeros(0, dtype=np.int64)

        def stats(a: np.ndarray) -> dict[str, float]:
            a = np.asarray(a, dtype=np.float64)
            if not len(a):
                return {"mean": float("nan"), "sd": float("nan"), "min": float("nan"), "max": float("nan")}
            return {"mean": float(a.mean()), "sd": float(a.std()), "min": float(a.min()), "max": float(a.max())}

        empty = empty_slots(self.next_observations) if n else np.zeros((0, 3), dtype=bool)
        return {
            "intersection": self.meta.get("intersection"),
            "direction": self.meta.get("direction"),
            "route": self.meta.get("route") or "every approach",
            "episodes": int(self.n_episodes),
            "transitions": n,
            "terminals": int(self.terminals.sum()),
            "timeouts": int(self.timeouts.sum()),
            "episode_transitions": ({"min": int(lengths.min()), "mean": float(lengths.mean()),
                                     "max": int(lengths.max())} if n else {"min": 0, "mean": 0.0, "max": 0}),
            "conditions": {k: {str(val): int(c) for val, c in zip(*np.unique(v, return_counts=True))}
                           for k, v in sorted(self.conditions.items())},
            "reward": stats(self.rewards),
            "terms": {name: float(self.reward_terms[:, i].mean()) if n else float("nan")
                      for i, name in enumerate(REWARD_TERMS)},
            "actions": {name: stats(self.actions[:, i]) for i, name in enumerate(ACTION_FIELDS)},
            "lateral_offset_m": stats(self.lateral_offset),
            "empty_share": {a: float(empty[:, i].mean()) if n else float("nan")
                            for i, a in enumerate(("LF", "MF", "RF"))},
            "sha256": self.sha256(),
        }


def _content_sha256(arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def dataset_sha256(path: str | Path) -> str:
    """Content hash of a dataset file: sha256 over its arrays (sorted keys; name, dtype, shape, bytes),
    ``meta_json`` excluded. Validates the file like :func:`load_dataset`."""
    return load_dataset(path).sha256()


# ----------------------------------------------------------------------------- loading

def _check_arrays(arrays: Mapping[str, np.ndarray], source: str) -> None:
    """The shape/dtype/value rules of the file format; UserError naming the key."""
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise UserError(f"{source}: not a transition dataset: missing key(s) {', '.join(missing)}; "
                        f"a dataset holds {', '.join(ARRAYS)}, meta_json")
    n = None
    for key, (dtype, tail) in ARRAYS.items():
        a = arrays[key]
        if a.dtype != dtype:
            raise UserError(f"{source}: key {key!r} has dtype {a.dtype}, expected {dtype}")
        if a.ndim != 1 + len(tail) or a.shape[1:] != tail:
            want = "(N" + "".join(f", {d}" for d in tail) + ")" if tail else "(N,)"
            raise UserError(f"{source}: key {key!r} has shape {a.shape}, expected {want}")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise UserError(f"{source}: key {key!r} has {a.shape[0]} rows, 'observations' has {n}")
        if a.dtype.kind == "f":
            bad = ~np.isfinite(a)
            if bad.any():
                raise UserError(f"{source}: key {key!r} holds {int(bad.sum())} NaN or infinite value(s)")
    for key in ("terminals", "timeouts"):
        if not np.isin(arrays[key], (0.0, 1.0)).all():
            raise UserError(f"{source}: key {key!r} must hold only 0 and 1")
    ep = arrays["episode"]
    if len(ep) and (ep[0] != 0 or np.any(np.diff(ep) < 0) or np.any(np.diff(ep) > 1)):
        raise UserError(f"{source}: key 'episode' must run 0..E-1 in order (non-decreasing, steps of 0 or 1)")
    for key, a in arrays.items():
        if key.startswith(CONDITION_PREFIX) and (a.dtype.kind != "U" or a.shape != (n,)):
            raise UserError(f"{source}: key {key!r} must be an (N,) unicode array, got {a.dtype} {a.shape}")
    unknown = [k for k in arrays if k not in ARRAYS and not k.startswith(CONDITION_PREFIX)]
    if unknown:
        raise UserError(f"{source}: unknown key(s) {', '.join(unknown)}; a dataset holds {', '.join(ARRAYS)}, "
                        f"meta_json and {CONDITION_PREFIX}<name> arrays")


def load_dataset(path: str | Path) -> Dataset:
    """Read and check a dataset file (see the module docstring); UserError for anything off."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such dataset file")
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not a dataset file")
    if not zipfile.is_zipfile(path):
        raise UserError(f"{path}: not a transition dataset (expected an .npz written by Dataset.save)")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as z:
            for key in z.files:
                arrays[key] = z[key]
    except ValueError as e:  # object arrays need pickle: refused
        raise UserError(f"{path}: not a transition dataset: {str(e).splitlines()[0]}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as e:
        raise UserError(f"{path}: cannot read as .npz: {e}") from None
    if "meta_json" not in arrays:
        raise UserError(f"{path}: not a transition dataset: missing key meta_json")
    raw = arrays.pop("meta_json")
    if raw.dtype.kind != "U" or raw.shape != ():
        raise UserError(f"{path}: key 'meta_json' must be a 0-d unicode array (a JSON string)")
    try:
        meta = json.loads(str(raw))
    except ValueError as e:
        raise UserError(f"{path}: key 'meta_json' is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: key 'meta_json' must hold a JSON object, got {type(meta).__name__}")
    _check_arrays(arrays, str(path))
    conditions = {k[len(CONDITION_PREFIX):]: v for k, v in arrays.items() if k.startswith(CONDITION_PREFIX)}
    return Dataset(**{k: arrays[k] for k in ARRAYS}, meta=meta, conditions=conditions)


# ----------------------------------------------------------------------------- building

@dataclass
class _Log:
    df: pd.DataFrame
    source: dict[str, Any]


#: ``advance(amount, step)``: ``build_dataset`` reports each part of its work done (``dataset_steps``)
Advance = Callable[[float, str], None]


def _no_advance(_amount: float, _step: str) -> None:
    return None


def dataset_steps(n_logs: int) -> int:
    """The parts of ``build_dataset``'s work over ``n_logs`` logs, as it reports them to ``advance``:
    reading each log, the fit checks of all of them, then each log's transitions. Reading and
    transitions both scale with a log's rows, so the parts are of one order of size."""
    return 2 * n_logs + 1


def _read_logs(logs: Sequence[pd.DataFrame | str | Path] | pd.DataFrame | str | Path,
               advance: Advance = _no_advance) -> list[_Log]:
    from testbed.twin.schema import load_log_with_metadata, validate_log

    if isinstance(logs, (pd.DataFrame, str, Path)):
        logs = [logs]
    out = []
    for i, log in enumerate(logs):
        if isinstance(log, pd.DataFrame):
            df = validate_log(log, f"log {i} (DataFrame)")
            digest = hashlib.sha256(pd.util.hash_pandas_object(df, index=False).to_numpy().tobytes()).hexdigest()
            meta = dict(log.attrs.get("metadata", {})) if isinstance(log.attrs.get("metadata"), dict) else {}
            out.append(_Log(df, {"path": None, "kind": "dataframe", "content_sha256": digest, "rows": len(df),
                                 "metadata": meta}))
        elif isinstance(log, (str, Path)):
            df, meta = load_log_with_metadata(log)
            out.append(_Log(df, {"path": str(Path(log).resolve()), "kind": "file", "sha256": file_sha256(log),
                                 "rows": len(df), "metadata": meta}))
        else:
            raise UserError(f"log {i}: expected a DataFrame or a log file path, got {type(log).__name__}")
        advance(1, f"reading log {i + 2} of {len(logs)}" if i + 1 < len(logs) else "fit checks")
    if not out:
        raise UserError("no logs given")
    return out


def _condition_columns(df: pd.DataFrame) -> list[str]:
    from testbed.twin.schema import COLUMN

    cols = [c for c in CONDITION_COLUMNS if c in df.columns]
    for c in df.columns:
        if c in COLUMN or c in cols:
            continue
        s = df[c]
        if pd.api.types.is_string_dtype(s.dtype) or s.dtype == object:
            cols.append(str(c))
    return cols


def _codes(values: pd.Series, vocabulary: Sequence[str]) -> np.ndarray:
    codes = pd.Categorical(values.astype(str), categories=list(vocabulary)).codes.astype(np.int64)
    return np.where(codes < 0, len(vocabulary), codes)


def _mode(group: np.ndarray, value: np.ndarray, n_groups: int, n_values: int) -> np.ndarray:
    """Most frequent value code per group (ties: the smaller code)."""
    counts = np.bincount(group * n_values + value, minlength=n_groups * n_values).reshape(n_groups, n_values)
    return counts.argmax(axis=1)


def _intersection_facts(intersection: int | str) -> tuple[str, str, float]:
    """(resolved profile name or path, the intersection's name, sensor range in m)."""
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import resolve_intersection

    resolved = resolve_intersection(intersection)
    profile = load_twin_profile(resolved)
    return resolved, profile.name, float(profile.rsu.sensor_range_m)


def _twin_folder_of(resolved: str) -> str | None:
    """The absolute folder of a twin folder's profile (``DIR/twin.yaml``), None for a shipped twin's name:
    what a dataset records so that training and evaluation find an imported twin without ``--twin``."""
    p = Path(resolved)
    if p.name != TWIN_PROFILE or not p.is_file():
        return None
    return str(p.parent.resolve())


def _lane_width_of(resolved: str) -> float:
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import intersection_geometry, intersection_info

    net_path, _, _ = intersection_geometry(resolved)
    return float(intersection_info(load_twin_profile(resolved), net_path).lane_width_m)


def _traffic_side_of(resolved: str) -> str:
    """The twin profile's traffic side (``traffic_side``; profiles before the key drove on the right)."""
    from testbed.twin.traffic import load_twin_profile

    return str(getattr(load_twin_profile(resolved), "traffic_side", "right"))


def twin_traffic_side(intersection: int | str) -> str:
    """The side of the road the twin of ``intersection`` (a number, name or profile path) drives on.

    What an agent's bundle must name (``traffic_side``) to drive there: the CAV's downloader and
    ``ldt agents eval`` refuse the other side's (``testbed.bundles.manifest.traffic_side_problem``)."""
    from testbed.twin.world import resolve_intersection

    return _traffic_side_of(resolve_intersection(intersection))


class _MovementOffset:
    """Delta and v_max of transitions from their tracks' own routes (``LaneMap.movement_offset``)."""

    def __init__(self, lane_map: Any, direction: str, cfg: RewardConfig) -> None:
        self.lane_map, self.direction, self.cfg = lane_map, direction, cfg
        self.used: dict[str, int] = {}
        self.kmh: dict[str, float] = {}
        self.seen: dict[str, int] = {}  # tracks with a transition, per approach of their best-fit route

    def __call__(self, x: np.ndarray, y: np.ndarray, track: np.ndarray,
                 approach: str | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """(|Delta| per point, v_max in m/s per point or None for the profile's number, keep per point).

        ``keep``: the point's track fits best a route from ``approach`` (all True when None). The fit
        that picks a track's route for Delta is the one that picks its approach, so a per-approach
        dataset holds exactly the tracks whose Delta was measured against that approach's route."""
        off, idx, routes = self.lane_map.movement_offset(x, y, self.direction, track)
        route_ok = np.array([approach is None or r.approach == approach for r in routes], dtype=bool)
        keep = route_ok[idx] if len(idx) else np.zeros(0, dtype=bool)
        for k, r in enumerate(routes):
            n = int(len(np.unique(np.asarray(track)[idx == k])))
            if n:
                self.seen[r.approach] = self.seen.get(r.approach, 0) + n
            if n and route_ok[k]:
                self.used[r.name] = self.used.get(r.name, 0) + n
                self.kmh[r.name] = self.cfg.for_route(r).v_max_kmh
        if not self.cfg.v_max_from_route:
            return off, None, keep
        per_route = np.array([self.cfg.for_route(r).v_max_mps for r in routes])
        return off, per_route[idx], keep

    def v_max_summary(self) -> dict[str, Any]:
        return {"from": "route speed limit (network)" if self.cfg.v_max_from_route else "reward profile",
                "kmh_per_route": dict(sorted(self.kmh.items())), "tracks_per_route": dict(sorted(self.used.items()))}


def _condition_filter(conditions: Mapping[str, Any] | None) -> dict[str, tuple[str, ...]]:
    if not conditions:
        return {}
    if not isinstance(conditions, Mapping):
        raise UserError(f"conditions must be a mapping such as {{'weather': 'rain'}}, got {type(conditions).__name__}")
    out = {}
    for k, v in conditions.items():
        vals = (v,) if isinstance(v, str) else tuple(v) if isinstance(v, Iterable) else (v,)
        if not vals or not all(isinstance(x, str) for x in vals):
            raise UserError(f"condition {k!r}: expected a string or a list of strings, got {v!r}")
        out[str(k)] = tuple(vals)
    return out


def build_dataset(
    logs: Sequence[pd.DataFrame | str | Path] | pd.DataFrame | str | Path,
    intersection: int | str,
    direction: str,
    reward_cfg: RewardConfig | str | Path | None = None,
    conditions: Mapping[str, str | Sequence[str]] | None = None,
    lateral_offset: LateralOffset | None = None,
    *,
    lane_width_m: float | None = None,
    max_range_m: float = DEFAULT_MAX_RANGE_M,
    sensor_range_m: float | None = None,
    exit_margin_m: float = DEFAULT_EXIT_MARGIN_M,
    approach: str | None = None,
    advance: Advance = _no_advance,
) -> Dataset:
    """Transitions of the ``direction`` tracks of ``logs`` recorded at ``intersection`` (module docstring).

    ``logs``: DataFrames in the log schema or log file paths (Parquet / CSV); ``reward_cfg``: a
    :class:`RewardConfig`, a reward profile name or path, or None for ``default``; ``conditions``:
    ``{column: value or [values]}`` to keep; ``lateral_offset``: ``f(x, y, yaw) -> Delta`` (m, arrays),
    default ``LaneMap.for_intersection(intersection).lateral_offset``; ``lane_width_m``: w for r_dev
    (default: the LaneMap's, or the intersection's median approach lane width); ``max_range_m``: the
    observation range; ``sensor_range_m``: the RSU's range for the terminal rule (default: the twin
    profile's); ``exit_margin_m``: the terminal rule's margin; ``approach``: keep only the
    transitions of tracks whose best-fit route of ``direction`` comes from this approach edge
    (``S2C``: a dataset for one route, ``S2C-right``), while every track of the log stays in the
    observations as surrounding traffic (so the log is not filtered beforehand); ``advance(amount, step)``: each part of
    the work done, ``dataset_steps(len(logs))`` in all (a progress display: ``ldt agents dataset``).
    """
    started = time.perf_counter()
    if direction not in REWARD_DIRECTIONS:
        raise UserError(f"direction {direction!r} is not allowed; allowed: {', '.join(REWARD_DIRECTIONS)}")
    if not (isinstance(exit_margin_m, (int, float)) and exit_margin_m >= 0):
        raise UserError(f"exit_margin_m {exit_margin_m!r}: allowed: >= 0 (m)")
    if not (isinstance(max_range_m, (int, float)) and max_range_m > 0 and math.isfinite(max_range_m)):
        raise UserError(f"max_range_m {max_range_m!r}: allowed: > 0 (m)")
    cfg = reward_cfg if isinstance(reward_cfg, RewardConfig) else load_reward_config(reward_cfg or "default")
    resolved, name, profile_range = _intersection_facts(intersection)
    sensor_range = float(sensor_range_m) if sensor_range_m is not None else profile_range
    wanted = _condition_filter(conditions)
    logs_in = _read_logs(logs, advance)
    world_seeds: list[int] = []
    for i, log in enumerate(logs_in):
        where = log.source["path"] or f"log {i} (DataFrame)"
        at = log.source["metadata"].get("intersection")
        if at is not None and at != name:
            raise UserError(f"{where}: recorded at {at}, not {name}; build one dataset per intersection")
        seed = log.source["metadata"].get("seed")
        if isinstance(seed, int) and not isinstance(seed, bool):
            if not 0 <= seed < TRAINING_WORLD_SEED_LIMIT:
                raise UserError(f"{where}: recorded with world seed {seed}; training data uses world seeds "
                                f"0..{TRAINING_WORLD_SEED_LIMIT - 1} (seeds from {TRAINING_WORLD_SEED_LIMIT} on are "
                                "the HiL matrix's traffic)")
            world_seeds.append(seed)
    # the data must fit the twin (rate, units, axes, lanes) before anything is learned from it
    check_logs([(log.df, log.source["path"] or f"log {i} (DataFrame)") for i, log in enumerate(logs_in)], resolved)
    advance(1, f"transitions of log 1 of {len(logs_in)}")

    traffic_side = _traffic_side_of(resolved)
    cfg.check_traffic_side(traffic_side, f"reward profile (for {name}, {traffic_side}-hand traffic)")
    if approach is not None and lateral_offset is not None:
        raise UserError(f"approach {approach!r} needs the network's routes to place each track on its approach: "
                        "leave lateral_offset at its default (the movement's centreline)")
    if lateral_offset is None:
        from testbed.rl.lanes import LaneMap

        lane_map = LaneMap.for_intersection(intersection)
        if approach is not None and approach not in {r.approach for r in lane_map.routes(direction)}:
            allowed = ", ".join(f"{r.approach} ({r.key})" for r in lane_map.routes(direction)) or "none"
            raise UserError(f"approach {approach!r}: {name} has no {direction} route from it; allowed: {allowed}")
        offset_fn: LateralOffset | _MovementOffset = _MovementOffset(lane_map, direction, cfg)
        offset_name = "testbed.rl.lanes.LaneMap.movement_offset"
        width = float(lane_width_m) if lane_width_m is not None else float(lane_map.lane_width_m)
    else:
        if cfg.v_max_from_route:
            raise UserError("reward profile: v_max_kmh is 'route', which needs the network's routes: leave "
                            "lateral_offset at its default (the movement's centreline) or give v_max_kmh in km/h")
        offset_fn = lateral_offset
        offset_name = getattr(lateral_offset, "__qualname__", type(lateral_offset).__name__)
        width = float(lane_width_m) if lane_width_m is not None else _lane_width_of(resolved)
    if not (width > 0 and math.isfinite(width)):
        raise UserError(f"lane width {width!r} m: allowed: > 0")

    cond_cols = sorted({c for log in logs_in for c in _condition_columns(log.df)})
    unknown = [k for k in wanted if k not in cond_cols]
    if unknown:
        raise UserError(f"condition(s) {', '.join(map(repr, unknown))} not in the logs; their condition columns: "
                        f"{', '.join(cond_cols) or 'none'}")

    parts: list[dict[str, np.ndarray]] = []
    direction_tracks = {d: 0 for d in DIRECTIONS}
    matched_tracks = 0
    episodes_so_far = 0
    for i, log in enumerate(logs_in):
        part, per_dir, n_tracks = _transitions_of(
            log.df, direction, cfg, max_range_m, offset_fn, width, sensor_range, exit_margin_m, cond_cols,
            wanted, episodes_so_far, f"log {i}", approach)
        for d, c in per_dir.items():
            direction_tracks[d] += c
        matched_tracks += n_tracks
        log.source["tracks_used"] = n_tracks
        advance(1, f"transitions of log {i + 2} of {len(logs_in)}" if i + 1 < len(logs_in) else "")
        if part is not None:
            parts.append(part)
            episodes_so_far = int(part["episode"][-1]) + 1
    if not parts and approach is not None and isinstance(offset_fn, _MovementOffset) and direction_tracks[direction]:
        seen = ", ".join(f"{a} {c}" for a, c in sorted(offset_fn.seen.items())) or "none"
        raise UserError(f"no {direction} vehicle track from approach {approach} ({approach}-{direction}) with two "
                        f"consecutive frames" + (f" matching the conditions {wanted}" if wanted else "")
                        + f"; {direction} tracks per approach: {seen}")
    if matched_tracks == 0:
        counts = ", ".join(f"{d} {c}" for d, c in direction_tracks.items())
        raise UserError(f"no {direction} vehicle tracks in the logs ({len(logs_in)} log(s)); vehicle tracks per "
                        f"direction: {counts}")
    if not parts:
        raise UserError(f"{matched_tracks} {direction} vehicle track(s), but none has two consecutive frames"
                        + (f" matching the conditions {wanted}" if wanted else ""))
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    conds = {c: arrays.pop(CONDITION_PREFIX + c) for c in cond_cols}
    ds = Dataset(**{k: arrays[k] for k in ARRAYS}, conditions=conds)
    build_s = time.perf_counter() - started
    ds.meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "intersection": name,
        "direction": direction,
        # the one route the transitions are of (None: every approach of the movement); an agent trained on it
        # records it in its manifest (testbed.bundles.manifest.route_problem binds it at this twin)
        "approach": approach,
        "route": f"{approach}-{direction}" if approach is not None else None,
        # a twin folder (ldt twin import) by path, so training needs no --twin; None: a shipped twin by name
        "twin": _twin_folder_of(resolved),
        "conditions": {k: list(v) for k, v in wanted.items()},
        "condition_columns": cond_cols,
        "sources": [log.source for log in logs_in],
        "world_seeds": sorted(set(world_seeds)),
        "reward": cfg.to_dict(),
        "reward_on": "o_{t+1}: the reward of a transition is that of the state the action led to",
        "reward_terms": list(REWARD_TERMS),
        "observation": {"fields": list(OBS_FIELDS), "dim": OBS_DIM, "state_dim": STATE_DIM,
                        "max_range_m": float(max_range_m), "frame": "RSU (x east, y north, m; yaw rad CCW from east)",
                        "empty_slot": {"c": -1, "l": 0, "w": 0, "position": "ego + max_range_m along the area's "
                                       "bearing", "bearing_rad": list(EMPTY_BEARING_RAD), "velocity": "the ego's"},
                        "min_object_size_m": MIN_OBJECT_SIZE_M, "categories": list(CATEGORIES)},
        "action": {"fields": list(ACTION_FIELDS), "units": list(ACTION_UNITS), "frame": "RSU",
                   "method": "finite differences of x, y and wrap(yaw) between consecutive frames over the rows' dt"},
        "lane_width_m": width,
        "lateral_offset": offset_name,
        "lane_reference": ("the centreline of each track's own movement (approach lane, junction-internal "
                           "lane(s), exit lane), as the closed-loop evaluation measures it"
                           if isinstance(offset_fn, _MovementOffset) else offset_name),
        "traffic_side": traffic_side,
        "crossing_turn": crossing_turn(traffic_side),
        "v_max": (offset_fn.v_max_summary() if isinstance(offset_fn, _MovementOffset)
                  else {"kmh": float(cfg.v_max_kmh), "from": "reward profile"}),
        "terminal_rule": {"sensor_range_m": sensor_range, "exit_margin_m": float(exit_margin_m),
                          "rule": "last row within exit_margin_m of the sensor range's edge, moved out by at least "
                                  "exit_margin_m, and not at the end of the log; other episode ends are timeouts"},
        "counts": {"transitions": len(ds), "episodes": ds.n_episodes, "tracks": matched_tracks,
                   "terminals": int(ds.terminals.sum()), "timeouts": int(ds.timeouts.sum()),
                   "vehicle_tracks_per_direction": direction_tracks,
                   **({"tracks_per_approach": dict(sorted(offset_fn.seen.items()))}
                      if isinstance(offset_fn, _MovementOffset) else {})},
        "built_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "build_s": round(build_s, 3),
        "testbed_version": __version__,
    }
    return ds


def _transitions_of(df: pd.DataFrame, direction: str, cfg: RewardConfig, max_range_m: float,
                    offset_fn: Any, lane_width_m: float, sensor_range_m: float, exit_margin_m: float,
                    cond_cols: list[str], wanted: dict[str, tuple[str, ...]], episode0: int,
                    where: str, approach: str | None = None
                    ) -> tuple[dict[str, np.ndarray] | None, dict[str, int], int]:
    """One log's transitions (or None), vehicle tracks per direction, and how many tracks matched
    (with ``approach``: how many of the direction's tracks with a transition fit that approach's route)."""
    n_rows = len(df)
    per_dir = {d: 0 for d in DIRECTIONS}
    if n_rows == 0:
        return None, per_dir, 0
    rsu = (pd.factorize(df["rsu_id"].astype(str), sort=True)[0].astype(np.int64) if "rsu_id" in df.columns
           else np.zeros(n_rows, dtype=np.int64))
    frame = df["frame"].to_numpy(dtype=np.int64)
    tid = df["track_id"].to_numpy(dtype=np.int64)
    t = df["t"].to_numpy(dtype=np.float64)
    f0 = int(frame.min())
    group = rsu * (int(frame.max()) - f0 + 1) + (frame - f0)  # one value per (rsu, frame)
    t0 = int(tid.min())
    _, track = np.unique(rsu * (int(tid.max()) - t0 + 1) + (tid - t0), return_inverse=True)
    track = track.reshape(-1).astype(np.int64)
    n_tracks = int(track.max()) + 1
    cat = _codes(df["category"], CATEGORIES)
    dirc = _codes(df["direction"], DIRECTIONS)
    track_cat = _mode(track, np.minimum(cat, len(CATEGORIES) - 1), n_tracks, len(CATEGORIES))
    track_dir = _mode(track, np.minimum(dirc, len(DIRECTIONS) - 1), n_tracks, len(DIRECTIONS))
    vehicle = np.isin(track_cat, [CATEGORY_CODE[c] for c in VEHICLE_CATEGORIES])
    for k, d in enumerate(DIRECTIONS):
        per_dir[d] = int(np.sum(vehicle & (track_dir == k)))
    chosen = vehicle & (track_dir == DIRECTIONS.index(direction))
    n_chosen = int(chosen.sum())
    if n_chosen == 0:
        return None, per_dir, 0

    states = np.column_stack([cat.astype(np.float64)] + [df[c].to_numpy(dtype=np.float64) for c in
                                                          ("length", "width", "x", "y", "yaw", "v", "v_lon", "v_lat")])
    # per-track ends (over all the track's rows, whatever the filter): last frame, last distance, nearest
    r_rsu = np.hypot(states[:, 3], states[:, 4])
    order_all = np.lexsort((frame, track))
    tr_sorted = track[order_all]
    last_pos = np.flatnonzero(np.r_[tr_sorted[1:] != tr_sorted[:-1], True])
    last_row = order_all[last_pos]  # per track (tracks are 0..n-1 and all present)
    r_min = np.full(n_tracks, np.inf)
    np.minimum.at(r_min, track, r_rsu)
    rsu_last_frame = np.zeros(int(rsu.max()) + 1, dtype=np.int64)
    np.maximum.at(rsu_last_frame, rsu, frame)
    r_last = r_rsu[last_row]
    drove_out = ((r_last >= sensor_range_m - exit_margin_m) & (r_last - r_min >= exit_margin_m)
                 & (frame[last_row] < rsu_last_frame[rsu[last_row]]))

    ego_mask = chosen[track]
    tags = {c: (df[c].astype(str).to_numpy() if c in df.columns else np.full(n_rows, "")) for c in cond_cols}
    for c, vals in wanted.items():
        ego_mask &= np.isin(tags[c], vals)
    egos = np.flatnonzero(ego_mask)
    egos = egos[np.lexsort((frame[egos], track[egos]))]
    if len(egos) < 2:
        return None, per_dir, n_chosen
    a, b = egos[:-1], egos[1:]
    step = (track[a] == track[b]) & (frame[b] - frame[a] == 1)
    if not step.any():
        return None, per_dir, n_chosen
    k = np.flatnonzero(step)  # transition k: ego row egos[k] -> egos[k + 1]
    i0, i1 = egos[k], egos[k + 1]
    v_max = None
    if isinstance(offset_fn, _MovementOffset):
        delta, v_max, keep = offset_fn(states[i1, 3], states[i1, 4], track[i1], approach)
        if approach is not None:  # whole tracks go (one route per track): the others stay as context only
            n_chosen = int(len(np.unique(track[i1][keep])))
            if not keep.any():
                return None, per_dir, n_chosen
            k, i0, i1, delta = k[keep], i0[keep], i1[keep], np.asarray(delta)[keep]
            v_max = v_max[keep] if v_max is not None else None
    else:
        delta = offset_fn(states[i1, 3], states[i1, 4], states[i1, 5])
    delta = np.asarray(delta, dtype=np.float64).reshape(-1)
    if delta.shape != (len(k),) or not np.isfinite(delta).all():
        bad = int(np.sum(~np.isfinite(delta))) if delta.shape == (len(k),) else -1
        raise UserError(f"{where}: the lateral offset function gave "
                        + (f"{bad} non-finite value(s)" if bad >= 0 else f"shape {delta.shape} for {len(k)} points"))
    new_ep = np.r_[True, k[1:] != k[:-1] + 1]
    episode = np.cumsum(new_ep).astype(np.int64) - 1 + episode0
    last = np.r_[new_ep[1:], True]  # last transition of its episode

    obs_all = encode_frames(states, group, egos, max_range_m)  # one observation per ego row
    obs = obs_all[k]
    nxt = obs_all[k + 1]
    dt = t[i1] - t[i0]
    actions = np.column_stack([(states[i1, 3] - states[i0, 3]) / dt, (states[i1, 4] - states[i0, 4]) / dt,
                               np.asarray(wrap_angle(states[i1, 5] - states[i0, 5])) / dt]).astype(np.float32)
    delta32 = np.abs(delta).astype(np.float32)
    terms = reward_from_observation(nxt, direction, delta32.astype(np.float64), lane_width_m, cfg, v_max_mps=v_max)
    end_of_track = i1 == last_row[track[i1]]
    terminal = last & end_of_track & drove_out[track[i1]]
    timeout = last & ~terminal
    part = {
        "observations": obs,
        "actions": actions,
        "rewards": np.asarray(terms.total, dtype=np.float32),
        "next_observations": nxt,
        "terminals": terminal.astype(np.float32),
        "timeouts": timeout.astype(np.float32),
        "episode": episode,
        "t": t[i0].astype(np.float64),
        "lateral_offset": delta32,
        "reward_terms": terms.terms().astype(np.float32),
    }
    for c in cond_cols:
        part[CONDITION_PREFIX + c] = tags[c][i0].astype(str)
    return part, per_dir, n_chosen
