"""Record human driving the way an RSU does: SUMO world -> RSU perception -> object log.

The world steps at 10 Hz, the RSU perceives and tracks what is in its sensor
range, and every perceived object of every frame becomes one row. Directions
(straight / left / right) are classified per track from its motion once the
recording ends, as an RSU would do offline, and written to every row of the
track. An interrupted recording (Ctrl-C) still writes what it has.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.errors import UserError
from testbed.progress import JobProgress
from testbed.twin.folder import is_twin_folder, shipped_twin_folders
from testbed.twin.frame import CATEGORIES, DIRECTIONS, FRAME_PERIOD_S, VEHICLE_CATEGORIES
from testbed.twin.traffic import DENSITIES
from testbed.twin.world import DENSITY_CLASSES


@dataclass
class Recording:
    """What one recording produced, with the figures its summary prints."""

    path: Path | None
    rows: int
    frames: int
    sim_s: float
    wall_s: float
    area_counts: np.ndarray  # objects inside the intersection area, per frame
    summary: dict[str, Any] = field(default_factory=dict)
    accuracy: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")

    def density_histogram(self) -> dict[str, float]:
        """Share of frames in each of the paper's density classes."""
        n = max(len(self.area_counts), 1)
        return {name: float(np.sum((self.area_counts >= lo) & (self.area_counts <= hi))) / n
                for name, lo, hi in DENSITY_CLASSES}


class _Columns:
    """Per-frame arrays, concatenated once at the end (no per-row Python objects)."""

    NAMES = ("t", "frame", "track_id", "category", "length", "width", "x", "y", "yaw", "v", "v_lon", "v_lat")

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {n: [] for n in self.NAMES}
        self.sumo_ids: list[list[str]] = []

    def add(self, pf) -> None:
        n = len(pf)
        if n == 0:
            return
        p = self.parts
        p["t"].append(np.full(n, pf.t))
        p["frame"].append(np.full(n, pf.frame, dtype=np.int64))
        p["track_id"].append(np.asarray(pf.track_id, dtype=np.int64))
        p["category"].append(np.asarray(pf.category, dtype=np.int8))
        for name in ("length", "width", "x", "y", "yaw", "v", "v_lon", "v_lat"):
            p[name].append(np.asarray(getattr(pf, name), dtype=np.float64))
        self.sumo_ids.append(list(pf.sumo_id) if len(pf.sumo_id) == n else [""] * n)

    def frame(self, rsu_id: str) -> pd.DataFrame:
        if not self.parts["t"]:
            data = {n: np.zeros(0) for n in self.NAMES}
            df = pd.DataFrame(data)
            df["category"] = pd.Series(dtype=str)
        else:
            df = pd.DataFrame({n: np.concatenate(v) for n, v in self.parts.items()})
            df["category"] = np.asarray(CATEGORIES, dtype=object)[df["category"].to_numpy()]
        df["frame"] = df["frame"].astype(np.int64)
        df["track_id"] = df["track_id"].astype(np.int64)
        df["rsu_id"] = rsu_id
        df["sumo_id"] = [s for ids in self.sumo_ids for s in ids]
        return df


def _attach_directions(df: pd.DataFrame, intersection: int | str | None = None) -> dict[int, str]:
    """Each track's movement, by the recorded twin's own classifier thresholds (its profile's
    ``classifier:``, else derived from its sensor range)."""
    from testbed.twin.direction import classify_tracks, twin_classifier

    vehicles = df[df["category"].isin(VEHICLE_CATEGORIES + ("bicycle",))]
    classes = classify_tracks(vehicles, **twin_classifier(intersection).kwargs()) if len(vehicles) else {}
    df["direction"] = df["track_id"].map(classes).fillna("unknown").astype(str)
    return classes


def _in_process(frames: int, **world_args: Any):
    """The world in this process: (the world, an iterator of what WorldStream yields)."""
    from testbed.twin.world import SumoWorld

    world = SumoWorld(**world_args)

    def frames_of():
        for _ in range(frames):
            gt = world.step()
            yield gt, world.objects_in_area(gt), None

    return world, frames_of()


class _McapLog:
    """``record``'s MCAP file: truth and perceived objects of each frame as ROS 2 messages."""

    def __init__(self, path: Path, rsu_id: str, origin_xy: tuple[float, float], intersection: str) -> None:
        from testbed.messages import ego
        from testbed.messages.recording import McapRecorder
        from testbed.twin.perception import CATEGORY_HEIGHT_M

        self.ego = ego
        self.rec = McapRecorder(path, metadata={"source": "ldt twin record (SUMO)", "rsu_id": rsu_id,
                                                "intersection": str(intersection),
                                                "clock": "log_time and header stamps: the twin's time"})
        self.ox, self.oy = float(origin_xy[0]), float(origin_xy[1])
        self.truth_topic, self.objects_topic = ego.topic("truth", rsu_id), ego.topic("objects", rsu_id)
        self.labels = np.array([ego.label_of(c) for c in CATEGORIES])
        self.heights = np.array([CATEGORY_HEIGHT_M[c] for c in CATEGORIES])

    def _objects(self, t: float, ids: list, f: Any) -> bytes:
        cat = np.asarray(f.category, dtype=np.intp)
        return self.ego.encode_objects(
            t, ids, self.labels[cat].tolist(), (np.asarray(f.x, dtype=float) + self.ox).tolist(),
            (np.asarray(f.y, dtype=float) + self.oy).tolist(), np.asarray(f.yaw, dtype=float).tolist(),
            np.asarray(f.length, dtype=float).tolist(), np.asarray(f.width, dtype=float).tolist(),
            self.heights[cat].tolist(), np.asarray(f.v_lon, dtype=float).tolist(),
            np.asarray(f.v_lat, dtype=float).tolist())

    def add(self, gt: Any, pf: Any) -> None:
        t = float(gt.t)
        self.rec.write(self.truth_topic, self.ego.TRUTH, t, self._objects(t, [str(s) for s in gt.sumo_id], gt))
        self.rec.write(self.objects_topic, self.ego.TRUTH, t, self._objects(t, [int(i) for i in pf.track_id], pf))

    def close(self) -> None:
        self.rec.close()


def record(
    intersection: int | str,
    density: str = "mixed",
    minutes: float = 10.0,
    seed: int = 0,
    out: str | Path | None = None,
    fmt: str | None = None,
    progress: bool = True,
    backend: str = "libsumo",
    parallel: bool | None = None,
    mcap: str | Path | None = None,
) -> Recording:
    """Record ``minutes`` of traffic at an intersection; write the log to ``out`` if given.

    ``parallel`` (default: when the machine has two cores or more) runs SUMO in a
    child process next to perception (``testbed.twin.stream``); the frames are the same.
    ``mcap``: also an MCAP file (``ldt twin record --mcap``) with, per frame, the ground truth on
    ``/ldt/<rsu>/truth`` and what the RSU perceived on ``/ldt/<rsu>/objects``, both Autoware
    ``TrackedObjects`` in the map frame stamped with the twin's time (:class:`_McapLog`).
    """
    from testbed.twin.perception import RsuPerception
    from testbed.twin.stream import WorldStream

    if density not in DENSITIES:
        raise UserError(f"density {density!r} is not allowed; allowed: {', '.join(DENSITIES)}")
    if not minutes > 0:
        raise UserError(f"minutes {minutes!r}: allowed: > 0")
    if out is not None and not Path(out).parent.exists():
        raise UserError(f"output {str(out)!r}: folder {str(Path(out).parent)!r} does not exist")
    if mcap is not None:
        from testbed.messages.recording import check_output

        mcap = check_output(mcap)
    if parallel is None:
        parallel = (os.cpu_count() or 1) >= 2
    frames = int(round(minutes * 60.0 / FRAME_PERIOD_S))
    world_args = dict(intersection=intersection, density=density, seed=seed, backend=backend,
                      end_s=minutes * 60.0 + 1.0)
    columns = _Columns()
    counts = np.zeros(frames, dtype=np.int32)
    truth: dict[str, str] = {}
    interrupted = False
    done = 0
    unknown = DIRECTIONS.index("unknown")
    started = time.perf_counter()
    if parallel:
        source = WorldStream(frames, **world_args)  # SUMO in a child process, perception here
        stream = iter(source)
    else:
        source, stream = _in_process(frames, **world_args)
    with source:
        profile, info = source.profile, source.intersection
        # rsu-1 / rsu-2 for the shipped twins, rsu-<profile name> for one's own (never a path)
        rsu_id = f"rsu-{info.number if info.number is not None else info.name}"
        perception = RsuPerception(profile.perception, rsu_id, np.random.default_rng([seed, 1]))
        bar = JobProgress(f"twin record: intersection {info.name} ({density})", total=frames * FRAME_PERIOD_S,
                          unit="simulated s", enabled=progress)
        bar.start()
        mlog = _McapLog(mcap, rsu_id, (profile.rsu.x_m, profile.rsu.y_m), info.name) if mcap is not None else None
        try:
            for gt, in_area, known in stream:
                counts[done] = in_area
                for sid, d, parked in zip(gt.sumo_id, gt.true_direction.tolist(), gt.parked.tolist()):
                    if d != unknown and not parked:
                        truth[sid] = DIRECTIONS[d]
                pf = perception.perceive(gt, known)
                columns.add(pf)
                if mlog is not None:
                    mlog.add(gt, pf)
                done += 1
                if done % 200 == 0:
                    bar.update(done * FRAME_PERIOD_S)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.update(done * FRAME_PERIOD_S)
            bar.close(finished=not interrupted and done == frames)
            if mlog is not None:
                mlog.close()
    meta = {"intersection": info.name, "density": density, "seed": seed,
            "minutes": done * FRAME_PERIOD_S / 60.0, "rsu_id": rsu_id, "source": "ldt twin record (SUMO)"}
    if profile.variant:  # a labelled scenario (intersection-1.parked-long): its network and lanes are the base's
        meta |= {"variant": profile.variant, "profile": Path(str(intersection)).stem if str(intersection).endswith(
            ".yaml") else str(intersection)}
    twin_dir = Path(profile.source).parent
    if is_twin_folder(twin_dir) and twin_dir.resolve() not in [p.resolve() for p in shipped_twin_folders()]:
        meta["twin"] = str(twin_dir.resolve())  # one's own twin: where ldt twin load/show find it again
    df = columns.frame(rsu_id)
    _attach_directions(df, intersection)
    wall = time.perf_counter() - started
    result = Recording(path=Path(out) if out else None, rows=len(df), frames=done, sim_s=done * FRAME_PERIOD_S,
                       wall_s=wall, area_counts=counts[:done], interrupted=interrupted)
    result.accuracy = direction_report(df, truth, profile.perception.sensor_range_m, tuple(info.centre_rsu))
    from testbed.twin.schema import summary, write_log

    if out is not None:
        write_log(df, out, fmt=fmt, metadata=meta)
    result.summary = summary(df)
    if interrupted:
        raise KeyboardInterrupt(result)
    return result


def direction_report(df: pd.DataFrame, truth: dict[str, str], sensor_range_m: float,
                     centre: tuple[float, float]) -> dict[str, Any]:
    """Direction accuracy over complete vehicle tracks against SUMO's true routes.

    Complete (``direction.is_complete``): the track starts and ends beyond 0.6 of the
    sensor range from the junction centre and passes within 0.3 of it, i.e. the RSU
    saw the whole movement. An ``unknown`` on a complete track counts as wrong.
    """
    from testbed.twin.direction import complete_tracks, direction_accuracy, track_truth

    vehicles = df[df["category"].isin(VEHICLE_CATEGORIES)]
    if not len(vehicles):
        return {"accuracy": float("nan"), "tracks": 0}
    complete = complete_tracks(vehicles, sensor_range_m, centre=centre)
    first_direction = vehicles.groupby("track_id")["direction"].first()
    predicted = {int(k): v for k, v in first_direction.items() if complete.get(int(k))}
    actual = {k: v for k, v in track_truth(vehicles, truth).items() if k in predicted}
    accuracy, n, confusion = direction_accuracy(predicted, actual)
    return {"accuracy": accuracy, "tracks": n, "confusion": confusion,
            "complete_tracks": int(sum(complete.values())), "vehicle_tracks": len(complete)}
