"""HiL traffic replayed from a recorded RSU object log: the paper's "real traffic data perceived by
RSUs and a simulated vehicle".

``ReplayWorld(intersection, log)`` presents the objects of an object log (``ldt twin record``, or
a real RSU's export; schema in ``testbed.twin.schema``) frame by frame as the traffic around an
ego, with the part of ``SumoWorld``'s interface the fast-mode environment uses: ground-truth
frames in the RSU frame (``step``, ``advance``, ``frame_at``), the ego (``add_ego``,
``move_ego``, ``ego_pose``, ``remove_ego``), the density count (``objects_in_area``) and the
intersection's geometry (``profile``, ``intersection``, ``net_path``).

What the replay is, and is not:

- **Non-reactive.** The objects are the log's rows, whatever the ego does: nobody yields to it,
  brakes for it or follows it. The ego is moved from outside (the kinematic bicycle, as in the
  fast mode) and is not part of the frames.
- **The log is the ground truth of this mode.** Collisions, TTC and near misses are measured
  against the replayed objects (what the RSU perceived: its tracks with their noise, misses and
  false positives), since nothing else is known about a recorded scene. No simulator checks
  collisions, so ``ego_collisions()`` is always empty; the environment's box overlap is the
  collision measure. A replayed object that drives into the ego from behind (it cannot see it)
  counts as a collision too: the price of a non-reactive replay, as in the paper's HiL.
- **Time.** Frame ``i`` of the replay is the log's frame ``frame_first + i``, at frame time
  ``i * 0.1 s`` (the log's own ``t`` is kept in ``log_t``: seconds since a simulated log's start,
  or Unix epoch seconds of a real one). Frames the log lacks (dropped frames, or nothing seen)
  replay as empty frames. The log must be 10 Hz (checked: 2 % tolerance on the mean period).
- **Ids.** An object's id in the frames (``GroundTruthFrame.sumo_id``) is its ``track_id`` as a
  string; ``true_direction`` is the log's ``direction`` column; ``parked`` is all False (a log
  does not say why an object stands).

Refused on load (``ReplayError``, one line naming the file and the column or key): what
``load_log`` refuses (schema, units, time), an empty log, several RSUs in one log, a log of
another intersection (metadata ``intersection``, or an ``rsu_id`` of the form ``rsu-N``, naming
another one), objects far outside this intersection's sensor range (another RSU's frame), and a
log that is not 10 Hz.

Which log: a path, or ``ensure_replay_log(intersection, seed)``, a 30-minute mixed recording of
the twin (``ldt twin record --intersection N --density mixed --minutes 30 --seed S``) cached under
``$LDT_CACHE_DIR/replay/`` and keyed by the seed, the twin profile, the network and the source
of every module the recording runs through, so a code change records a fresh log. The HiL uses
world seeds >= 1000 (``HIL_SEED_MIN``; training and seed selection use seeds below). The log's
sha256 (``ReplayWorld.sha256``) goes into every output made with it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from testbed.twin.frame import CATEGORY_CODE, DIRECTION_CODE, FRAME_PERIOD_S, GroundTruthFrame, PerceivedFrame
from testbed.twin.world import (
    IntersectionInfo,
    WorldError,
    intersection_info,
    load_twin_profile,
    profile_network,
    resolve_intersection,
)

__all__ = ["ReplayWorld", "ReplayError", "ReplayPerception", "TRAFFIC_MODES", "ensure_replay_log", "replay_log_path",
           "file_sha256", "HIL_SEED_MIN", "REPLAY_MINUTES", "REPLAY_DENSITY"]

#: the traffic around the ego: reactive (SUMO's drivers) or replay (a recorded object log, non-reactive)
TRAFFIC_MODES = ("reactive", "replay")
#: the HiL's world seeds start here; training and seed selection use the seeds below
HIL_SEED_MIN = 1000
#: the cached replay log: this many minutes of this demand
REPLAY_MINUTES = 30.0
REPLAY_DENSITY = "mixed"
#: slack beyond the sensor range (object half-sizes, position noise) before a row is "outside"
RANGE_SLACK_M = 10.0
#: share of rows allowed beyond the sensor range + slack (a few far false positives)
OUTSIDE_SHARE = 0.001
#: tolerance on the log's mean frame period
PERIOD_TOLERANCE = 0.02
#: modules a recording runs through: their source is part of the cached log's key
_RECORDING_MODULES = ("record", "perception", "tracking", "traffic", "world", "stream", "kernels", "direction",
                      "frame", "schema", "network")


class ReplayError(WorldError):
    """A log that cannot be replayed here (the message names the file and the column or key)."""


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes (the identity of a replayed log in every output)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- the cached log

def _recording_key(profile_name: str) -> str:
    """Hash of what a recording depends on: the twin profile (its resolved values), the built network
    and the code."""
    profile = load_twin_profile(profile_name)
    digest = hashlib.sha256()
    # every resolved value (a variant's base included), but not where the file lies: a second
    # checkout of the same profile would record anew, and a long recording does not repeat
    # (docs/twin.md, Determinism); a twin folder's own path is still in its ``network``
    digest.update(repr(dataclasses.replace(profile, source="")).encode())
    digest.update(b"\0net\0" + file_sha256(profile_network(profile)).encode())
    here = Path(__file__).resolve().parent
    for name in _RECORDING_MODULES:
        path = here / f"{name}.py"
        if path.is_file():
            digest.update(b"\0" + name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def replay_log_path(intersection: int | str, seed: int, minutes: float = REPLAY_MINUTES,
                    density: str = REPLAY_DENSITY) -> Path:
    """Where the cached replay log of ``intersection`` and world seed ``seed`` lies (it may not exist yet)."""
    from testbed.twin.network import cache_root

    name = resolve_intersection(intersection)
    key = _recording_key(name)
    stem = Path(name).stem if ("/" in name or name.endswith(".yaml")) else name
    return cache_root().parent / "replay" / f"{stem}-{density}-{minutes:g}min-seed{int(seed)}-{key}.parquet"


def ensure_replay_log(intersection: int | str, seed: int, minutes: float = REPLAY_MINUTES,
                      density: str = REPLAY_DENSITY, progress: bool = False) -> Path:
    """The cached replay log, recorded first when missing (``ldt twin record``'s recording, with
    the same seed, density and length). Safe with several processes: one records under a lock,
    the others wait and reuse the file; a recording lands under its final name only when complete."""
    import fcntl

    from testbed.twin.record import record

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ReplayError(f"replay seed {seed!r}: allowed: an integer >= 0")
    target = replay_log_path(intersection, int(seed), minutes, density)
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if target.is_file():
                return target
            tmp = target.with_name(f".{target.stem}.{os.getpid()}.parquet")
            try:
                number = _intersection_number(intersection)
                record(number if number is not None else resolve_intersection(intersection), density,
                       minutes=minutes, seed=int(seed), out=tmp, progress=progress)
                os.replace(tmp, target)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return target


def _intersection_number(intersection: int | str) -> int | None:
    name = resolve_intersection(intersection)
    m = re.fullmatch(r"intersection-(\d+)", name)
    return int(m.group(1)) if m else None


# ----------------------------------------------------------------------------- the replay world

class ReplayWorld:
    """The objects of one RSU's object log around an ego, frame by frame (see the module docstring)."""

    traffic = "replay"

    def __init__(self, intersection: int | str, log: str | Path, step_s: float = FRAME_PERIOD_S) -> None:
        from testbed.twin.schema import load_log_with_metadata

        self._closed = True
        if abs(float(step_s) - FRAME_PERIOD_S) > 1e-9:
            raise ReplayError(f"step_s {step_s!r}: a replay steps at the log's 10 Hz ({FRAME_PERIOD_S} s)")
        self.step_s = FRAME_PERIOD_S
        self.profile = load_twin_profile(resolve_intersection(intersection))
        self.net_path = profile_network(self.profile)
        self.intersection: IntersectionInfo = intersection_info(self.profile, self.net_path)
        self.log_path = Path(log)
        df, meta = load_log_with_metadata(self.log_path)  # refuses a malformed log, naming file and column
        self.metadata: dict[str, Any] = dict(meta)
        self._check(df)
        self.sha256 = file_sha256(self.log_path)
        self.seed = meta.get("seed")
        self.density = str(meta.get("density", "unknown"))
        self._load(df)
        self._frame = 0
        self._ego_id: str | None = None
        self._ego_size = (0.0, 0.0)
        self._ego_pose: tuple[float, float, float] | None = None
        self._ego_prev: tuple[float, float] | None = None
        self._ego_speed = 0.0
        self._excluded: set[str] = set()
        self._stopped: list[tuple[str, float, float, float, float, float]] = []
        self._closed = False

    # -- loading --------------------------------------------------------------------------------

    def _check(self, df) -> None:
        path, name, info = self.log_path, self.profile.name, self.intersection
        if not len(df):
            raise ReplayError(f"{path}: the log has no rows; nothing to replay")
        meta_name = self.metadata.get("intersection")
        if meta_name is not None and str(meta_name) != name:
            raise ReplayError(f"{path}: metadata key 'intersection' is {meta_name!r}: a log of another intersection "
                              f"cannot be replayed at {name!r}")
        if "rsu_id" in df.columns:
            rsus = sorted(set(df["rsu_id"].astype(str)))
            if len(rsus) > 1:
                raise ReplayError(f"{path}: column 'rsu_id' holds {len(rsus)} RSUs ({', '.join(rsus[:5])}); a replay "
                                  "is one RSU's log: select one RSU's rows first")
            m = re.fullmatch(r"rsu-(?:intersection-)?(\d+)", rsus[0])
            if m and info.number is not None and int(m.group(1)) != info.number:
                raise ReplayError(f"{path}: column 'rsu_id' is {rsus[0]!r}: the RSU of intersection {m.group(1)}, "
                                  f"not of {name!r}")
        x, y = df["x"].to_numpy(dtype=float), df["y"].to_numpy(dtype=float)
        d = np.hypot(x, y)
        limit = info.sensor_range_m + RANGE_SLACK_M
        outside = d > limit
        if outside.sum() > max(OUTSIDE_SHARE * len(d), 0):
            i = int(np.argmax(d))
            raise ReplayError(f"{path}: columns 'x', 'y': {int(outside.sum())} of {len(d)} rows lie farther than "
                              f"{limit:g} m from the RSU ({name}'s sensor range {info.sensor_range_m:g} m + "
                              f"{RANGE_SLACK_M:g} m), farthest {d[i]:.1f} m: not a log of {name}'s RSU frame")
        frame = df["frame"].to_numpy()
        t = df["t"].to_numpy(dtype=float)
        span = int(frame.max() - frame.min())
        if span > 0:
            period = (float(t.max()) - float(t.min())) / span
            if abs(period - FRAME_PERIOD_S) > PERIOD_TOLERANCE * FRAME_PERIOD_S:
                raise ReplayError(f"{path}: columns 't', 'frame': {period:.4g} s per frame on average; a replay "
                                  f"needs the RSU's 10 Hz ({FRAME_PERIOD_S:g} s per frame)")

    def _load(self, df) -> None:
        frame = df["frame"].to_numpy(dtype=np.int64)  # rows come sorted by (frame, track_id)
        self.frame_first = int(frame[0])
        self.log_t0 = float(df["t"].iloc[0])
        rel = frame - self.frame_first
        self.n_frames = int(rel[-1]) + 1
        self._bounds = np.searchsorted(rel, np.arange(self.n_frames + 1))
        self._track_id = df["track_id"].to_numpy(dtype=np.int64)
        self._ids = np.array([str(v) for v in self._track_id.tolist()], dtype=object)
        self._category = np.array([CATEGORY_CODE[c] for c in df["category"].astype(str)], dtype=np.int8)
        self._direction = np.array([DIRECTION_CODE[c] for c in df["direction"].astype(str)], dtype=np.int8)
        self._cols = {c: df[c].to_numpy(dtype=float).copy() for c in
                      ("length", "width", "x", "y", "yaw", "v", "v_lon", "v_lat")}
        cx, cy = self.intersection.centre_rsu
        r = self.intersection.area_radius_m
        inside = (self._cols["x"] - cx) ** 2 + (self._cols["y"] - cy) ** 2 <= r * r
        #: objects in the intersection area per replay frame (the density count of the start rule)
        self.area_counts = np.bincount(rel[inside], minlength=self.n_frames).astype(np.int64)

    # -- what the environment asks --------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def time_s(self) -> float:
        """The next frame's time (as ``SumoWorld.time_s``: the frame counter times the period)."""
        return self._frame * self.step_s

    @property
    def frame_index(self) -> int:
        """The replay frame the next ``step()`` returns."""
        return self._frame

    @property
    def duration_s(self) -> float:
        return self.n_frames * self.step_s

    def info(self) -> dict[str, Any]:
        """What an output says about the traffic that made it."""
        return {"traffic": "replay", "log": str(self.log_path), "log_sha256": self.sha256,
                "log_seed": self.seed, "log_density": self.density,
                "log_intersection": self.metadata.get("intersection"), "log_source": self.metadata.get("source"),
                "log_frames": self.n_frames, "log_duration_s": round(self.duration_s, 9)}

    def log_time(self, index: int) -> float:
        """The log's own ``t`` of replay frame ``index`` (its first frame's t plus index periods)."""
        return round(self.log_t0 + int(index) * self.step_s, 6)

    def frame_at(self, index: int, exclude: set[str] | None = None) -> GroundTruthFrame:
        """Replay frame ``index`` (0 .. n_frames - 1) without moving the replay, less ``exclude``'s ids."""
        if not 0 <= index < self.n_frames:
            raise ReplayError(f"{self.log_path}: frame {index} is outside the log (0 .. {self.n_frames - 1}, "
                              f"{self.duration_s:g} s)")
        lo, hi = int(self._bounds[index]), int(self._bounds[index + 1])
        sl = slice(lo, hi)
        ids = self._ids[sl]
        keep = None
        if exclude:
            keep = np.array([i not in exclude for i in ids], dtype=bool)
            if keep.all():
                keep = None
        c = self._cols

        def take(a: np.ndarray) -> np.ndarray:
            part = a[sl]
            return part[keep] if keep is not None else part.copy()

        id_list = ids.tolist() if keep is None else ids[keep].tolist()
        n = len(id_list)
        return GroundTruthFrame(
            t=round(index * self.step_s, 9), frame=int(index), sumo_id=id_list, category=take(self._category),
            length=take(c["length"]), width=take(c["width"]), x=take(c["x"]), y=take(c["y"]), yaw=take(c["yaw"]),
            v=take(c["v"]), v_lon=take(c["v_lon"]), v_lat=take(c["v_lat"]),
            true_direction=take(self._direction), parked=np.zeros(n, dtype=bool))

    def rows(self) -> tuple[np.ndarray, GroundTruthFrame]:
        """(replay frame of each row, every row of the log as one frame): for checks over the whole log."""
        c = self._cols
        n = len(self._ids)
        rel = np.repeat(np.arange(self.n_frames), np.diff(self._bounds))
        return rel, GroundTruthFrame(
            t=0.0, frame=-1, sumo_id=self._ids.tolist(), category=self._category, length=c["length"],
            width=c["width"], x=c["x"], y=c["y"], yaw=c["yaw"], v=c["v"], v_lon=c["v_lon"], v_lat=c["v_lat"],
            true_direction=self._direction, parked=np.zeros(n, dtype=bool))

    def step(self) -> GroundTruthFrame:
        """The next frame of the log (the ego's pose takes effect at it); raises at the log's end."""
        if self._closed:
            raise ReplayError("the replay world is closed")
        if self._frame >= self.n_frames:
            raise ReplayError(f"{self.log_path}: the log ends at {self.duration_s:g} s; nothing left to replay")
        gt = self.frame_at(self._frame, self._excluded)
        if self._stopped:
            gt = _with_objects(gt, self._stopped)
        self._frame += 1
        if self._ego_pose is not None:
            x, y, _ = self._ego_pose
            if self._ego_prev is not None:
                self._ego_speed = math.hypot(x - self._ego_prev[0], y - self._ego_prev[1]) / self.step_s
            self._ego_prev = (x, y)
        return gt

    def advance(self, seconds: float) -> None:
        """Skip ``seconds`` (whole frames) without building frames."""
        if self._closed:
            raise ReplayError("the replay world is closed")
        self._frame += max(0, int(round(seconds / self.step_s)))

    def seek(self, index: int) -> None:
        """Go to replay frame ``index`` (the next ``step()`` returns it); the ego and the tracks
        excluded for it are gone."""
        if self._closed:
            raise ReplayError("the replay world is closed")
        if not 0 <= int(index) <= self.n_frames:
            raise ReplayError(f"{self.log_path}: frame {index} is outside the log (0 .. {self.n_frames})")
        self.remove_ego()
        self._stopped = []
        self._frame = int(index)

    def objects_in_area(self, frame: GroundTruthFrame) -> int:
        """The density count: objects whose centre is within ``area_radius_m`` of the junction centre."""
        cx, cy = self.intersection.centre_rsu
        r = self.intersection.area_radius_m
        return int(np.count_nonzero((frame.x - cx) ** 2 + (frame.y - cy) ** 2 <= r * r))

    # -- the ego --------------------------------------------------------------------------------

    @property
    def ego_id(self) -> str | None:
        return self._ego_id

    def add_ego(self, route_edges: list[str] | None = None, depart_pos_m: float = 0.0, length_m: float = 4.5,
                width_m: float = 1.8, ego_id: str = "ego", depart_lane: int | str = "best",
                vehicle_class: str = "passenger") -> None:
        """The ego (``SumoWorld.add_ego``'s signature; route and lane are not needed here: the replay
        has no lanes to put it on, ``move_ego`` places it)."""
        if self._closed:
            raise ReplayError("the replay world is closed")
        if self._ego_id is not None:
            raise ReplayError(f"the world already has an ego ({self._ego_id!r}); remove it first")
        if not (length_m > 0 and width_m > 0):
            raise ReplayError(f"ego size {length_m!r} x {width_m!r}: allowed: > 0")
        self._ego_id = str(ego_id)
        self._ego_size = (float(length_m), float(width_m))
        self._ego_pose = None
        self._ego_prev = None
        self._ego_speed = 0.0

    def move_ego(self, x: float, y: float, yaw: float) -> None:
        """Place the ego's centre at ``(x, y)`` (RSU frame) heading ``yaw`` for the next ``step()``."""
        if self._ego_id is None:
            raise ReplayError("the world has no ego; add_ego first")
        self._ego_pose = (float(x), float(y), float(yaw))

    def ego_pose(self) -> tuple[float, float, float, float] | None:
        """The ego's centre (RSU frame), yaw and speed (from its motion over the last step); None
        without an ego or before its first step."""
        if self._ego_id is None or self._ego_pose is None or self._ego_prev is None:
            return None
        x, y, yaw = self._ego_pose
        return x, y, yaw, self._ego_speed

    def exclude_tracks(self, ids) -> None:
        """Leave these track ids out of the frames until the next ``seek`` (the recording's vehicle on
        the ego's start spot, see ``testbed.rl.env``)."""
        self._excluded.update(str(i) for i in ids)

    @property
    def excluded_tracks(self) -> tuple[str, ...]:
        return tuple(sorted(self._excluded))

    def add_stopped_vehicle(self, vehicle_id: str, route_edges: list[str] | None, x: float, y: float, yaw: float,
                            length_m: float = 4.5, width_m: float = 1.8) -> None:
        """A car standing at ``(x, y, yaw)`` (RSU frame, centre) in every frame ``step()`` returns from
        now on (``SumoWorld.add_stopped_vehicle``: a scenario's obstacle; the log's objects pass
        through it, as they pass through the ego). Not part of ``frame_at`` / ``rows`` (the log)."""
        if self._closed:
            raise ReplayError("the replay world is closed")
        self._stopped.append((str(vehicle_id), float(x), float(y), float(yaw), float(length_m), float(width_m)))

    def ego_collisions(self) -> list[str]:
        """Always empty: no simulator checks collisions in a replay (the environment's box overlap does)."""
        return []

    def remove_ego(self) -> None:
        self._ego_id = None
        self._ego_pose = None
        self._ego_prev = None
        self._ego_speed = 0.0
        self._excluded = set()

    # -- closing --------------------------------------------------------------------------------

    def close(self) -> None:
        """Nothing runs behind a replay; closing makes further steps an error."""
        self._closed = True

    def __enter__(self) -> ReplayWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _with_objects(gt: GroundTruthFrame, extra: list[tuple[str, float, float, float, float, float]]) -> GroundTruthFrame:
    """``gt`` with standing cars ``(id, x, y, yaw, length, width)`` appended."""
    n = len(extra)
    col = np.array([e[1:] for e in extra], dtype=float).reshape(n, 5)
    zeros = np.zeros(n)
    return GroundTruthFrame(
        t=gt.t, frame=gt.frame, sumo_id=list(gt.sumo_id) + [e[0] for e in extra],
        category=np.r_[gt.category, np.full(n, CATEGORY_CODE["car"], dtype=np.int8)].astype(np.int8),
        length=np.r_[gt.length, col[:, 3]], width=np.r_[gt.width, col[:, 4]], x=np.r_[gt.x, col[:, 0]],
        y=np.r_[gt.y, col[:, 1]], yaw=np.r_[gt.yaw, col[:, 2]], v=np.r_[gt.v, zeros], v_lon=np.r_[gt.v_lon, zeros],
        v_lat=np.r_[gt.v_lat, zeros],
        true_direction=np.r_[gt.true_direction, np.full(n, DIRECTION_CODE["unknown"], dtype=np.int8)].astype(np.int8),
        parked=np.r_[gt.parked, np.ones(n, dtype=bool)])


class ReplayPerception:
    """The RSU's perception of replayed traffic: the log already is what an RSU perceived, so its
    objects pass through as they are (``RsuPerception``'s interface: ``perceive(gt)`` ->
    ``PerceivedFrame``), without a second sensor model on top. Track ids are the log's; an object
    that is not a log track (a scenario's stopped car) gets an id above every log id, kept for the run."""

    def __init__(self, rsu_id: str, sensor_range_m: float) -> None:
        self.rsu_id = rsu_id
        self.sensor_range_m = float(sensor_range_m)
        self._extra: dict[str, int] = {}

    def _track_id(self, sid: str) -> int:
        if sid.isdigit():
            return int(sid)
        if sid not in self._extra:
            self._extra[sid] = 2**62 + len(self._extra)
        return self._extra[sid]

    def perceive(self, gt: GroundTruthFrame, known=None) -> PerceivedFrame:  # noqa: ARG002 - RsuPerception's signature
        keep = gt.x * gt.x + gt.y * gt.y <= self.sensor_range_m ** 2
        ids = [sid for sid, k in zip(gt.sumo_id, keep.tolist()) if k]
        return PerceivedFrame(
            t=gt.t, frame=gt.frame, rsu_id=self.rsu_id,
            track_id=np.array([self._track_id(sid) for sid in ids], dtype=np.int64),
            category=gt.category[keep], length=gt.length[keep], width=gt.width[keep], x=gt.x[keep], y=gt.y[keep],
            yaw=gt.yaw[keep], v=gt.v[keep], v_lon=gt.v_lon[keep], v_lat=gt.v_lat[keep], sumo_id=ids)
