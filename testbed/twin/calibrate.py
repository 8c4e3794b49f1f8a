"""Demand calibrated from a real log: movement counts of its classified tracks, fed to SUMO's routeSampler.

``ldt twin calibrate LOG (--twin DIR | --intersection N) --out demand.yaml``. Why SUMO's own tool
and not a fit of our own: routeSampler (``tools/routeSampler.py``, shipped with eclipse-sumo) is
how SUMO users turn counts into routes; it reports its match as GEH per counting location, and its
route file runs unchanged in any SUMO. What this module adds is only what SUMO cannot know: which
movement each track of the log made.

1. **Tracks to movements.** Each vehicle or cyclist track of the log is classified straight /
   left / right by its motion (``testbed.twin.direction.classify_tracks`` with the twin's
   thresholds, ``twin_classifier``: the same classifier the recorder uses). Its approach is the
   incoming edge of the junction nearest its first position, its exit the outgoing edge nearest
   its last one (network coordinates: the log's RSU frame plus the RSU's position). A track whose
   (approach, movement) the network does not have, or whose exit is not that movement's exit, is
   counted apart (``unmatched``), never forced into a movement.
2. **Counts to routes.** Per class, the matched tracks' counts per movement become one
   ``edgeRelation`` turn-count interval over the log's span, the network's movements the candidate
   routes (``S2C C2E``), and routeSampler samples vehicles that reproduce them (``--seed``). Its
   mismatch output gives the GEH of every count.
3. **Routes to the demand file.** The sampled vehicles per movement and class, per hour of the
   log's span, are written as a counts file (``testbed.twin.traffic.CountsSpec``: ``counts:
   {S2C-right: {car: 120.0, ...}}``, the keys ``testbed.rl.lanes.Route.key``), the file a twin's
   ``traffic.demand`` names, with ``pedestrians_per_h`` from the pedestrian tracks (stitched:
   ``stitched_tracks``). routeSampler's route file is kept beside it (``<out>.rou.xml``).
4. **Densities, recorded against the log's** (``check``): SUMO drives the sampled routes on the
   twin's network for the log's span, and the mean number of objects per class within the twin's
   ``rsu.area_radius_m`` of the junction centre (the twin's density count) and the flow per movement
   are put beside the log's own (``density_table``). That count is every object; the like-with-like
   check (``recorded_densities``, ``--record MINUTES``) records a copy of the twin whose profile names
   the written counts, RSU-perceived as the log is.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.config import read_yaml
from testbed.errors import UserError
from testbed.twin.direction import classify_tracks, twin_classifier
from testbed.twin.folder import TWIN_PROFILE, shipped_twin_folder
from testbed.twin.frame import FRAME_PERIOD_S
from testbed.twin.network import centre_node
from testbed.twin.schema import load_log
from testbed.twin.traffic import (
    DemandLevel,
    counts_data,
    generate_demand,
    load_twin_profile,
    read_layout,
    vehicle_types,
)

__all__ = ["TrackMovements", "assign_movements", "route_sampler_path", "sample_routes", "Calibration", "calibrate",
           "log_densities", "simulated_densities", "density_table", "CLASSES"]

#: the classes the demand file counts (the twin's vehicle categories and cyclists) and their SUMO vClass
CLASSES = {"car": "passenger", "truck": "truck", "bus": "bus", "motorcycle": "motorcycle", "bicycle": "bicycle"}


class CalibrationError(UserError):
    """The log cannot be calibrated against this twin (the message says why)."""


def route_sampler_path() -> Path:
    """routeSampler.py of the installed SUMO (the ``sumo`` package's tools, else ``$SUMO_HOME/tools``)."""
    candidates = []
    try:
        import sumo

        candidates.append(Path(sumo.__file__).parent / "tools" / "routeSampler.py")
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "tools" / "routeSampler.py")
    for c in candidates:
        if c.is_file():
            return c
    raise CalibrationError("SUMO's routeSampler.py was not found (pip install eclipse-sumo, or set SUMO_HOME)")


# --------------------------------------------------------------------------------- tracks -> movements


@dataclass
class TrackMovements:
    """One row per track of the log: its class, approach, movement, exit, and whether it matched."""

    tracks: pd.DataFrame
    #: the log's span, seconds (last frame - first frame + one frame period)
    duration_s: float
    #: pedestrian tracks seen
    pedestrians: int

    @property
    def matched(self) -> pd.DataFrame:
        return self.tracks[self.tracks["matched"]]

    def counts(self) -> dict[str, dict[str, int]]:
        """``{class: {route key: tracks}}`` of the matched tracks."""
        out: dict[str, dict[str, int]] = {}
        for (cls, key), n in self.matched.groupby(["category", "route"]).size().items():
            out.setdefault(str(cls), {})[str(key)] = int(n)
        return out


def _segments(shapes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts, ends, owner index) of every polyline segment."""
    a, b, owner = [], [], []
    for i, s in enumerate(shapes):
        a.append(s[:-1])
        b.append(s[1:])
        owner.append(np.full(len(s) - 1, i))
    return np.concatenate(a), np.concatenate(b), np.concatenate(owner)


#: a track's first (last) position must be this near an approach (exit) lane's centreline, metres: a
#: lane width and a half; farther, it started or ended off the junction's roads (a parked car, a
#: track lost before it left) and is counted apart
END_NEAR_M = 4.5
#: a lane counts for a track's end when its direction is within this of the track's motion there
_HEADING_TOLERANCE_RAD = math.radians(60.0)
#: the track's motion at an end: from the end to its first position at least this far away
_HEADING_BASE_M = 3.0


def _nearest(points: np.ndarray, headings: np.ndarray, shapes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """For each (n, 2) point moving along ``headings`` (rad; NaN: unknown): the index of the nearest
    polyline among the segments running its way (within ``_HEADING_TOLERANCE_RAD``; any segment when
    none does or the heading is unknown), and the distance to it. Why the direction: the two
    directions of a road are lanes a few metres apart, and a car swerving or keeping to the middle
    is nearer the other direction's lane at times; its motion is not."""
    a, b, owner = _segments(shapes)
    d = b - a
    seg_len2 = np.maximum((d ** 2).sum(axis=1), 1e-12)
    p = points[:, None, :]
    u = np.clip(((p - a) * d).sum(axis=2) / seg_len2, 0.0, 1.0)
    dist = np.linalg.norm(p - (a + u[..., None] * d), axis=2)
    seg_heading = np.arctan2(d[:, 1], d[:, 0])
    off = np.abs(np.angle(np.exp(1j * (seg_heading[None, :] - headings[:, None]))))
    aligned = np.where(off <= _HEADING_TOLERANCE_RAD, dist, np.inf)
    use = np.isfinite(aligned).any(axis=1) & np.isfinite(headings)
    dist = np.where(use[:, None], aligned, dist)
    best = dist.argmin(axis=1)
    return owner[best], dist[np.arange(len(points)), best]


def _end_headings(x: np.ndarray, y: np.ndarray, g: np.ndarray, at_start: bool) -> np.ndarray:
    """Per track (rows grouped by ``g``, in time order): the direction of motion at its first (or
    last) position, from it to the nearest position ``_HEADING_BASE_M`` away; NaN if none is."""
    out = np.full(g.max() + 1 if len(g) else 0, np.nan)
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    ends = np.r_[starts[1:], len(g)]
    for s, e in zip(starts, ends):
        xs, ys = x[s:e], y[s:e]
        if not at_start:
            xs, ys = xs[::-1], ys[::-1]
        far = np.flatnonzero(np.hypot(xs - xs[0], ys - ys[0]) >= _HEADING_BASE_M)
        if len(far):
            k = far[0]
            dx, dy = xs[k] - xs[0], ys[k] - ys[0]
            out[g[s]] = math.atan2(dy, dx) if at_start else math.atan2(-dy, -dx)
    return out


def _junction_edges(net_path: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Shapes (network coordinates) of the vehicle lanes of every edge into and out of the junction."""
    import sumolib

    net = sumolib.net.readNet(str(net_path), withInternal=False, withPedestrianConnections=False)
    centre = centre_node(net)

    def shapes(edges) -> dict[str, np.ndarray]:
        out = {}
        for e in edges:
            lanes = [ln for ln in e.getLanes() if ln.allows("passenger") or ln.allows("bicycle")]
            if lanes:
                out[e.getID()] = np.concatenate([np.asarray(ln.getShape(), dtype=float) for ln in lanes])
        return out

    return shapes(centre.getIncoming()), shapes(centre.getOutgoing())


#: a track starting this soon after another ended, near where it ended, continues it (``stitched_tracks``)
STITCH_GAP_S = 10.0
#: how near: this much plus ``STITCH_SPEED_MPS`` per second of the gap
STITCH_NEAR_M = 2.0
STITCH_SPEED_MPS = 1.6


def stitched_tracks(track: np.ndarray, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> int:
    """How many objects ``track``'s tracks are, once a track that starts within ``STITCH_GAP_S`` after
    another ended and near its end (``STITCH_NEAR_M`` + ``STITCH_SPEED_MPS`` per second of the gap) is
    counted as its continuation (each end continued once, nearest first).

    Why: a tracker loses a pedestrian behind every passing car and starts a new id; the shipped
    twin's RSU log holds 43 pedestrian tracks for 21 pedestrians, so counting ids would double the
    pedestrian demand. Vehicles are counted by their matched movement instead (a fragment rarely
    has both a classified movement and that movement's exit)."""
    if len(track) == 0:
        return 0
    df = pd.DataFrame({"k": track, "t": t, "x": x, "y": y}).sort_values(["k", "t"])
    g = df.groupby("k", sort=True)
    first, last = g.head(1).set_index("k"), g.tail(1).set_index("k")
    ids = first.index.to_numpy()
    gap = first["t"].to_numpy()[None, :] - last["t"].to_numpy()[:, None]  # [ender, starter]
    dist = np.hypot(first["x"].to_numpy()[None, :] - last["x"].to_numpy()[:, None],
                    first["y"].to_numpy()[None, :] - last["y"].to_numpy()[:, None])
    ok = (gap > 0) & (gap <= STITCH_GAP_S) & (dist <= STITCH_NEAR_M + STITCH_SPEED_MPS * gap)
    links = 0
    used_end, used_start = np.zeros(len(ids), bool), np.zeros(len(ids), bool)
    for i, j in zip(*np.unravel_index(np.argsort(np.where(ok, dist, np.inf), axis=None), ok.shape)):
        if not ok[i, j]:
            break
        if used_end[i] or used_start[j]:
            continue
        used_end[i] = used_start[j] = True
        links += 1
    return int(len(ids) - links)


def assign_movements(df: pd.DataFrame, intersection: int | str) -> TrackMovements:
    """Classify every vehicle and cyclist track of ``df`` (a validated log) and place it on the twin's
    approaches and movements (module docstring, step 1)."""
    from testbed.twin.world import intersection_geometry, resolve_intersection

    if df.empty:
        raise CalibrationError("the log has no rows")
    resolved = resolve_intersection(intersection)
    net_path, rsu_xy, _ = intersection_geometry(resolved)
    layout = read_layout(net_path)
    exit_of = {(m.incoming, m.movement): m.outgoing for m in layout.movements}
    keys = ["rsu_id", "track_id"] if "rsu_id" in df.columns else ["track_id"]
    d = df.sort_values([*keys, "t"]).reset_index(drop=True)
    tid = d.groupby(keys, sort=False).ngroup().to_numpy()
    cats = d["category"].astype(str).to_numpy()
    track_cat = pd.Series(cats).groupby(tid).agg(lambda s: s.mode().iat[0])
    wanted = track_cat[track_cat.isin(list(CLASSES))]
    ped_rows = np.isin(tid, track_cat.index[track_cat == "pedestrian"].to_numpy())
    pedestrians = stitched_tracks(tid[ped_rows], d["t"].to_numpy(float)[ped_rows], d["x"].to_numpy(float)[ped_rows],
                                  d["y"].to_numpy(float)[ped_rows])
    t = d["t"].to_numpy(dtype=float)
    frames = np.unique(np.round(t, 3))
    duration = float(frames[-1] - frames[0]) + FRAME_PERIOD_S if len(frames) else 0.0
    if duration <= 0:
        raise CalibrationError("the log spans no time (one frame)")
    rows = np.isin(tid, wanted.index.to_numpy())
    cols = {"track_id": tid[rows], "x": d["x"].to_numpy(float)[rows], "y": d["y"].to_numpy(float)[rows],
            "t": t[rows]}
    # every wanted track is classified by motion alone (cyclists too: the category filter keeps vehicles only)
    spec = twin_classifier(resolved)
    direction = classify_tracks(cols, **spec.kwargs()) if rows.any() else {}
    first = d[rows].groupby(tid[rows]).head(1)
    last = d[rows].groupby(tid[rows]).tail(1)
    track_ids = tid[first.index.to_numpy()]
    h0 = _end_headings(cols["x"], cols["y"], cols["track_id"], True)[track_ids] if len(track_ids) else np.zeros(0)
    h1 = _end_headings(cols["x"], cols["y"], cols["track_id"], False)[track_ids] if len(track_ids) else np.zeros(0)
    inc, out = _junction_edges(net_path)
    inc_ids, out_ids = list(inc), list(out)
    xy0 = first[["x", "y"]].to_numpy(float) + np.asarray(rsu_xy)
    xy1 = last[["x", "y"]].to_numpy(float) + np.asarray(rsu_xy)
    ai, ad = _nearest(xy0, h0, [inc[e] for e in inc_ids]) if len(xy0) else (np.zeros(0, int), np.zeros(0))
    ei, ed = _nearest(xy1, h1, [out[e] for e in out_ids]) if len(xy1) else (np.zeros(0, int), np.zeros(0))
    log_ids = first["track_id"].to_numpy()
    recs = []
    for k, track in enumerate(track_ids):
        approach, exit_edge = inc_ids[ai[k]], out_ids[ei[k]]
        movement = direction.get(int(track), "unknown")
        expected = exit_of.get((approach, movement))
        why = ("" if expected == exit_edge and max(ad[k], ed[k]) <= END_NEAR_M else
               f"movement {movement}" if movement == "unknown" else
               f"starts {ad[k]:.1f} m from the nearest approach lane" if ad[k] > END_NEAR_M else
               f"ends {ed[k]:.1f} m from the nearest exit lane" if ed[k] > END_NEAR_M else
               f"no {movement} movement from {approach}" if expected is None else
               f"exits on {exit_edge}, not {expected}")
        recs.append({"track": int(log_ids[k]), "category": str(wanted[track]), "approach": approach,
                     "movement": movement, "exit": exit_edge, "route": f"{approach}-{movement}",
                     "start_distance_m": float(ad[k]), "end_distance_m": float(ed[k]), "matched": not why,
                     "why": why})
    tracks = pd.DataFrame(recs, columns=["track", "category", "approach", "movement", "exit", "route",
                                         "start_distance_m", "end_distance_m", "matched", "why"])
    return TrackMovements(tracks, duration, pedestrians)


# --------------------------------------------------------------------------------- routeSampler


@dataclass
class SampledRoutes:
    """What routeSampler made of the counts."""

    routes_path: Path
    #: {class: {route key: sampled vehicles}}
    sampled: dict[str, dict[str, int]]
    #: {class: [GEH of each count]} from routeSampler's mismatch output
    geh: dict[str, list[float]]
    commands: list[list[str]] = field(default_factory=list)


def _turn_file(path: Path, counts: dict[str, int], edges_of: dict[str, tuple[str, str]], duration_s: float) -> None:
    root = ET.Element("data")
    iv = ET.SubElement(root, "interval", id="log", begin="0", end=f"{duration_s:.1f}")
    for key, n in sorted(counts.items()):
        a, b = edges_of[key]
        ET.SubElement(iv, "edgeRelation", attrib={"from": a, "to": b, "count": str(int(n))})
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def sample_routes(counts: dict[str, dict[str, int]], edges_of: dict[str, tuple[str, str]], duration_s: float,
                  work_dir: Path, seed: int = 0, vtypes: list[str] | None = None) -> SampledRoutes:
    """routeSampler once per class on ``counts`` (``{class: {route key: tracks}}``); the candidate routes
    are every movement of ``edges_of`` (route key -> (incoming, outgoing) edge). One route file with
    every class's vehicles, sorted by departure, at ``work_dir/sampled.rou.xml``; ``vtypes``: the
    vType (or vTypeDistribution) elements that define the classes (default: SUMO's of each vClass)."""
    tool = route_sampler_path()
    work_dir.mkdir(parents=True, exist_ok=True)
    cand = work_dir / "candidates.rou.xml"
    root = ET.Element("routes")
    for key, (a, b) in sorted(edges_of.items()):
        ET.SubElement(root, "route", id=key, edges=f"{a} {b}")
    ET.ElementTree(root).write(cand, encoding="utf-8", xml_declaration=True)
    by_edges = {v: k for k, v in edges_of.items()}
    vehicles: list[tuple[float, str]] = []
    sampled: dict[str, dict[str, int]] = {}
    geh: dict[str, list[float]] = {}
    commands = []
    for cls in sorted(counts):
        if not any(counts[cls].values()):
            continue
        turns, out, mismatch = (work_dir / f"{cls}.turns.xml", work_dir / f"{cls}.rou.xml",
                                work_dir / f"{cls}.mismatch.xml")
        _turn_file(turns, counts[cls], edges_of, duration_s)
        cmd = [sys.executable, str(tool), "-r", str(cand), "-t", str(turns), "-o", str(out),
               "--mismatch-output", str(mismatch), "--seed", str(int(seed)), "--prefix", f"{cls}.",
               "--attributes", f'type="{cls}"', "--begin", "0", "--end", f"{duration_s:.1f}"]
        commands.append(cmd)
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if res.returncode != 0 or not out.is_file():
            tail = (res.stderr or res.stdout).strip().splitlines()[-3:]
            raise CalibrationError(f"routeSampler failed for {cls} (exit {res.returncode}): {' | '.join(tail)}")
        mine: dict[str, int] = {}
        for veh in ET.parse(out).getroot().iter("vehicle"):
            edges = tuple(veh.find("route").get("edges").split())
            key = by_edges[(edges[0], edges[-1])]
            mine[key] = mine.get(key, 0) + 1
            vehicles.append((float(veh.get("depart")), ET.tostring(veh, encoding="unicode").strip()))
        sampled[cls] = mine
        geh[cls] = [float(r.get("GEH")) for r in ET.parse(mismatch).getroot().iter("edgeRelation")
                    if r.get("GEH") is not None]
    path = work_dir / "sampled.rou.xml"
    with path.open("w", encoding="utf-8") as fh:
        fh.write('<?xml version="1.0" encoding="UTF-8"?>\n<!-- ldt twin calibrate: routeSampler per class -->\n'
                 "<routes>\n")
        for xml in vtypes if vtypes is not None else [f'<vType id="{c}" vClass="{v}"/>' for c, v in CLASSES.items()]:
            fh.write(f"    {xml.strip()}\n")
        for _, xml in sorted(vehicles, key=lambda v: v[0]):
            fh.write(f"    {xml}\n")
        fh.write("</routes>\n")
    return SampledRoutes(path, sampled, geh, commands)


# --------------------------------------------------------------------------------- densities


def _in_area(x: np.ndarray, y: np.ndarray, centre: tuple[float, float], radius: float) -> np.ndarray:
    return np.hypot(x - centre[0], y - centre[1]) <= radius


def log_densities(df: pd.DataFrame, centre_rsu: tuple[float, float], radius_m: float) -> dict[str, float]:
    """Mean objects per frame within ``radius_m`` of the junction centre (RSU frame), per class."""
    frames = df["t"].round(3).nunique()
    inside = df[_in_area(df["x"].to_numpy(float), df["y"].to_numpy(float), centre_rsu, radius_m)]
    counts = inside.groupby(inside["category"].astype(str)).size()
    return {c: float(counts.get(c, 0)) / max(frames, 1) for c in (*CLASSES, "pedestrian")}


def _pedestrians(spec: Any, net_path: Path, per_h: float, end_s: float, seed: int, tmp: Path) -> list[ET.Element]:
    """The twin's own pedestrian walks (``testbed.twin.traffic.generate_demand`` with no vehicles) at the
    log's pedestrian rate: they make drivers wait at the crossings, as the log's pedestrians did."""
    import dataclasses


    only = dataclasses.replace(spec, densities={"low": DemandLevel(0.0, 0.0, per_h)}, warmup_s=0.0,
                               parked=dataclasses.replace(spec.parked, enabled=False))
    demand = generate_demand(only, read_layout(net_path), "low", seed, tmp / "ped", end_s=end_s)
    root = ET.parse(demand.path).getroot()
    return [e for e in root if e.tag == "person" or (e.tag == "vType" and e.get("id") == "pedestrian")]


def simulated_densities(net_path: Path, routes_path: Path, duration_s: float, radius_m: float,
                        seed: int = 0, lateral_resolution_m: float | None = None, traffic: Any = None,
                        pedestrians_per_h: float = 0.0) -> dict[str, float]:
    """The same figure for SUMO driving ``routes_path`` on ``net_path`` (step 0.1 s, the junction
    centre at the network's origin, as in every twin), with the twin's pedestrians (``traffic``, its
    TrafficSpec) at ``pedestrians_per_h``. Why twice: a log starts with traffic in the junction, a
    simulation empty; the sampled vehicles are driven twice in a row (the second copy ``duration_s``
    later) and only the second span is measured, so it starts warmed up."""
    import sumolib

    root = ET.parse(routes_path).getroot()
    with tempfile.TemporaryDirectory(prefix="ldt-calibrate-") as tmp:
        twice = Path(tmp) / "twice.rou.xml"
        copy = ET.Element("routes")
        copy.extend(e for e in root if e.tag != "vehicle")
        if traffic is not None and pedestrians_per_h > 0:
            copy.extend(_pedestrians(traffic, net_path, pedestrians_per_h, 2 * duration_s, seed, Path(tmp)))
        vehicles = [e for e in root if e.tag == "vehicle"]
        for k in (0, 1):
            for v in vehicles:
                c = ET.fromstring(ET.tostring(v))
                c.set("id", f"{v.get('id')}~{k}")
                c.set("depart", f"{float(v.get('depart')) + k * duration_s:.2f}")
                copy.append(c)
        copy[:] = sorted(copy, key=lambda e: float(e.get("depart", -1.0)))
        ET.ElementTree(copy).write(twice, encoding="utf-8")
        fcd = Path(tmp) / "fcd.xml"
        cmd = [sumolib.checkBinary("sumo"), "-n", str(net_path), "-r", str(twice), "--begin", "0",
               "--end", f"{2 * duration_s:.1f}", "--step-length", f"{FRAME_PERIOD_S}", "--seed", str(int(seed)),
               "--fcd-output", str(fcd), "--no-step-log", "--no-warnings",
               "--duration-log.disable", "--ignore-route-errors"]
        if lateral_resolution_m:
            cmd += ["--lateral-resolution", f"{lateral_resolution_m:g}"]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            raise CalibrationError(f"sumo failed on the sampled routes: {res.stderr.strip()[-300:]}")
        steps, inside = 0, {c: 0 for c in (*CLASSES, "pedestrian")}
        for _, ts in ET.iterparse(fcd):
            if ts.tag != "timestep":
                continue
            if float(ts.get("time")) >= duration_s - 1e-6:
                steps += 1
                for v in ts:
                    cls = "pedestrian" if v.tag == "person" else v.get("id", "").split(".")[0]
                    if cls in inside and math.hypot(float(v.get("x")), float(v.get("y"))) <= radius_m:
                        inside[cls] += 1
            ts.clear()
    return {c: n / max(steps, 1) for c, n in inside.items()}


def density_table(log: dict[str, float], recorded: dict[str, float]) -> list[dict[str, Any]]:
    """Rows ``{class, log, recorded, ratio}`` for every class either side has."""
    rows = []
    for c in (*CLASSES, "pedestrian"):
        a, b = log.get(c, 0.0), recorded.get(c)
        if a == 0 and not b:
            continue
        rows.append({"class": c, "log": a, "recorded": b,
                     "ratio": (b / a if (b is not None and a > 0) else None)})
    return rows


def twin_with_counts(twin: str, counts: Path, work_dir: Path) -> Path:
    """A copy of ``twin``'s folder (a shipped twin's, or a twin folder's) in ``work_dir`` whose profile names
    ``counts`` as its ``traffic.demand``: the twin as the calibration would make it, the original untouched.
    The network is not rebuilt (its cache key ignores the profile)."""
    import shutil

    import yaml

    ref = Path(str(twin))
    if ref.name == TWIN_PROFILE and ref.is_file():
        src = ref.parent
    elif str(twin).startswith("intersection-") and str(twin)[len("intersection-"):].isdigit():
        src = shipped_twin_folder(int(str(twin)[len("intersection-"):]))
    else:
        raise CalibrationError(f"{twin}: recording with the calibrated counts needs a twin folder or a shipped "
                               "twin (give --twin DIR)")
    dst = work_dir / "twin"
    shutil.copytree(src, dst, symlinks=False)
    data = read_yaml(dst / TWIN_PROFILE)
    data.setdefault("traffic", {})["demand"] = str(Path(counts).resolve())
    (dst / TWIN_PROFILE).write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return dst


def recorded_densities(twin: str, counts: Path, df: pd.DataFrame, minutes: float,
                       seed: int = 0) -> list[dict[str, Any]]:
    """The like-with-like check: the twin recorded (``testbed.twin.record``, RSU-perceived) for ``minutes``
    with ``counts`` as its demand, its objects in the density area per class beside ``df``'s (the log,
    perceived too). Density level ``middle``: a counts file's factor 1 unless it says otherwise."""
    from testbed.twin.record import record

    with tempfile.TemporaryDirectory(prefix="ldt-calibrate-record-") as tmp:
        folder = twin_with_counts(twin, counts, Path(tmp))
        profile = load_twin_profile(folder)
        rec = record(folder, density="middle", minutes=minutes, seed=seed, progress=False,
                     out=Path(tmp) / "recorded.parquet")
        centre = (-profile.rsu.x_m, -profile.rsu.y_m)
        return density_table(log_densities(df, centre, profile.rsu.area_radius_m),
                             log_densities(load_log(rec.path), centre, profile.rsu.area_radius_m))


# --------------------------------------------------------------------------------- the whole step


def twin_vtypes(spec: Any) -> list[str]:
    """The twin's own vehicle types (``testbed.twin.traffic``: one per class and driver style) and, per
    vehicle class, a ``vTypeDistribution`` named by the class over its styles by their shares, so the
    sampled vehicles drive as the twin's do."""
    out = [x.strip() for x in vehicle_types(spec) if 'id="pedestrian"' not in x]
    styles = list(spec.drivers)
    shares = " ".join(f"{spec.drivers[k].share:g}" for k in styles)
    for cls in CLASSES:
        if cls != "bicycle":
            out.append(f'<vTypeDistribution id="{cls}" vTypes="{" ".join(f"{cls}.{k}" for k in styles)}" '
                       f'probabilities="{shares}"/>')
    return out



@dataclass
class Calibration:
    """Everything ``ldt twin calibrate`` reports."""

    demand: dict[str, Any]
    tracks: TrackMovements
    sampled: SampledRoutes
    densities: list[dict[str, Any]]
    flows: list[dict[str, Any]]

    def summary(self) -> dict[str, Any]:
        t = self.tracks.tracks
        geh = [g for v in self.sampled.geh.values() for g in v]
        return {"tracks": int(len(t)), "matched": int(t["matched"].sum()), "unmatched": int((~t["matched"]).sum()),
                "duration_s": self.tracks.duration_s, "pedestrians": self.tracks.pedestrians,
                "geh_max": max(geh) if geh else None,
                "geh_below_5": (sum(g < 5 for g in geh) / len(geh)) if geh else None}


def calibrate(log: str | Path | pd.DataFrame, intersection: int | str, work_dir: Path, seed: int = 0,
              check: bool = True) -> Calibration:
    """Steps 1-4 of the module docstring; routeSampler's files go to ``work_dir``."""
    from testbed.twin.world import intersection_geometry, resolve_intersection

    df = log if isinstance(log, pd.DataFrame) else load_log(log)
    resolved = resolve_intersection(intersection)
    profile = load_twin_profile(resolved)
    net_path, rsu_xy, _ = intersection_geometry(resolved)
    tm = assign_movements(df, resolved)
    counts = tm.counts()
    if not counts:
        why = tm.tracks["why"].value_counts().head(3).to_dict() if len(tm.tracks) else {"no vehicle tracks": 0}
        raise CalibrationError(f"no track of the log matched a movement of {profile.name} ({len(tm.tracks)} vehicle "
                               f"and cyclist tracks; reasons: {why}); check the log fits the twin (ldt twin align)")
    layout = read_layout(net_path)
    edges_of = {f"{m.incoming}-{m.movement}": (m.incoming, m.outgoing) for m in layout.movements}
    sampled = sample_routes(counts, edges_of, tm.duration_s, work_dir, seed, twin_vtypes(profile.traffic))
    per_h = 3600.0 / tm.duration_s
    movements: dict[str, dict[str, float]] = {}
    for cls, by_route in sampled.sampled.items():
        for key, n in by_route.items():
            movements.setdefault(key, {})[cls] = round(n * per_h, 3)
    source = (log if not isinstance(log, pd.DataFrame) else "a log") + f", {tm.duration_s:.0f} s, routeSampler"
    demand = counts_data({tuple(k.rsplit("-", 1)): v for k, v in movements.items()},
                         pedestrians_per_h=round(tm.pedestrians * per_h, 3), source=f"ldt twin calibrate: {source}")
    flows = []
    for key in sorted(set(movements) | {r for c in counts.values() for r in c}):
        logged = sum(c.get(key, 0) for c in counts.values())
        flows.append({"route": key, "log_per_h": logged * per_h,
                      "sampled_per_h": sum(movements.get(key, {}).values())})
    densities: list[dict[str, Any]] = []
    if check:
        centre_rsu = (-rsu_xy[0], -rsu_xy[1])
        radius = profile.rsu.area_radius_m
        densities = density_table(log_densities(df, centre_rsu, radius),
                                  simulated_densities(net_path, sampled.routes_path, tm.duration_s, radius, seed,
                                                      profile.traffic.lateral_resolution_m, profile.traffic,
                                                      demand["pedestrians_per_h"]))
    return Calibration(demand, tm, sampled, densities, flows)


def write_demand(cal: Calibration, out: Path, source: str) -> Path:
    """The counts file (``testbed.twin.traffic.CountsSpec``: ``counts``, ``pedestrians_per_h``, ``source``)
    with a comment header saying where it came from; a twin reads it as ``traffic.demand``."""
    import yaml

    s = cal.summary()
    head = (f"# ldt twin calibrate: {source}; {s['matched']} of {s['tracks']} vehicle/cyclist tracks matched a "
            f"movement over {s['duration_s']:.0f} s, sampled by SUMO's routeSampler (GEH < 5 for "
            f"{100 * (s['geh_below_5'] or 0):.0f} % of the counts)\n# vehicles per hour per movement "
            "(approach-movement) and class\n")
    out.write_text(head + yaml.safe_dump(cal.demand, sort_keys=False), encoding="utf-8")
    return out
