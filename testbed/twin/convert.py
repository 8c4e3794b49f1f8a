"""``ldt twin convert``: a trajectory dataset in another format as a log of the twin's schema.

Steps, in this order (each an option; a preset sets the format's own values):

1. read a CSV (``delimiter``) or Parquet file; a column map names, for each of the
   converter's inputs (``INPUTS``), the file's column (``track_id=trackId,x=xCenter,...``);
2. units: positions, lengths and widths (``m``, ``cm``, ``mm``), speeds and velocities (``mps``,
   ``kmh``, ``cmps``, ``mmps``),
   time (``s``, ``ms``), heading (``rad``, ``deg``); time comes from the time column, or
   from the frame column over ``rate_hz`` (the file's frame rate);
3. axes: ``image`` flips y (an image's y points down): y, vy and the heading change sign;
4. into the RSU frame: rotate by ``rotate_deg`` (counter-clockwise) about the origin, then
   translate by ``translate``; or give ``centre`` (the junction centre in the file's frame,
   after units and axes) and a twin, which puts that point on the twin's junction centre;
5. classes mapped to the twin's categories (``CLASS_MAP`` plus ``classes``; anything else
   ``unknown``);
6. resampled to the twin's 10 Hz: per track, linear interpolation (headings unwrapped) at
   the multiples of 0.1 s inside the track's first and last sample, never past them, and not
   across a gap longer than ``MAX_GAP_PERIODS`` input periods; speeds from the velocity columns
   when there are any (else central finite differences), v_lon / v_lat from the velocity in the
   heading's frame; a heading from the velocity where the file has none;
7. movement classes from the tracks (``testbed.twin.direction``, with the twin's thresholds
   when one is named) and written with :func:`testbed.twin.schema.write_log`; with a twin the
   result must pass :func:`testbed.twin.fit.check_fit` first, or nothing is written.

Presets, written from the formats' published documentation:

- ``levelx`` (inD, rounD, exiD: the levelXData format; ika / fka, documented with their
  reader in github.com/ika-rwth-aachen/drone-dataset-tools, ``src/tracks_import.py``):
  ``<id>_tracks.csv`` has ``recordingId, trackId, frame, trackLifetime, xCenter, yCenter,
  heading, width, length, xVelocity, yVelocity, xAcceleration, yAcceleration, ...``; positions in
  metres in a y-up local frame (the reader negates y and heading only to draw on the image),
  heading in degrees, frames at the recording's ``frameRate`` (25 Hz). Classes are not in the
  tracks file but in ``<id>_tracksMeta.csv`` (``recordingId, trackId, ..., class``), found
  beside it (or ``meta``). Classes: car, van, truck, bus, truck_bus, trailer, motorcycle,
  bicycle, pedestrian.
- ``interaction`` (the INTERACTION dataset, interaction-dataset.com "details and format", and
  its python utilities in github.com/interaction-dataset/interaction-dataset):
  ``case_id, track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length,
  width``; metres, m/s, radians, 10 Hz (100 ms); ``agent_type`` car or pedestrian/bicycle.
  ``case_id`` (or ``recordingId``) groups: each group's tracks get their own ids and the groups
  follow one another in time, 10 s apart.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.errors import UserError
from testbed.twin.frame import CATEGORIES, FRAME_PERIOD_S, wrap_angle

#: what the converter reads from a file (names of the log schema, plus velocity and grouping)
INPUTS = ("group", "track_id", "t", "frame", "x", "y", "yaw", "v", "vx", "vy", "length", "width", "category")
POSITION_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
SPEED_UNITS = {"mps": 1.0, "kmh": 1 / 3.6, "cmps": 0.01, "mmps": 0.001}
TIME_UNITS = {"s": 1.0, "ms": 0.001}
HEADING_UNITS = ("rad", "deg")
AXES = ("xy", "image")
#: a gap in a track longer than this many input periods is not bridged by the resampling
MAX_GAP_PERIODS = 3.5
#: groups (cases, recordings) follow one another in time this far apart
GROUP_GAP_S = 10.0

#: other datasets' class names -> the twin's categories (matched lower-case)
CLASS_MAP = {"car": "car", "van": "car", "truck": "truck", "trailer": "truck", "truck_bus": "truck", "bus": "bus",
             "motorcycle": "motorcycle", "motorbike": "motorcycle", "bicycle": "bicycle", "cyclist": "bicycle",
             "bike": "bicycle", "pedestrian": "pedestrian", "person": "pedestrian",
             "pedestrian/bicycle": "pedestrian"}


@dataclass(frozen=True)
class ConvertSpec:
    """How to read one file (see the module notes)."""

    columns: dict[str, str] = field(default_factory=dict)  # converter input -> file column
    units: str = "m"
    speed_units: str = "mps"
    time_units: str = "s"
    heading_units: str = "rad"
    rate_hz: float | None = None
    axes: str = "xy"
    rotate_deg: float = 0.0
    translate: tuple[float, float] = (0.0, 0.0)
    centre: tuple[float, float] | None = None
    classes: dict[str, str] = field(default_factory=dict)
    delimiter: str = ","
    meta: str | None = None  # levelx: the tracksMeta file
    preset: str | None = None

    def check(self) -> ConvertSpec:
        """Refuse bad values before any file is read."""
        for name, value, allowed in (("units", self.units, tuple(POSITION_UNITS)),
                                     ("speed_units", self.speed_units, tuple(SPEED_UNITS)),
                                     ("time_units", self.time_units, tuple(TIME_UNITS)),
                                     ("heading_units", self.heading_units, HEADING_UNITS), ("axes", self.axes, AXES)):
            if value not in allowed:
                raise UserError(f"{name} {value!r} is not allowed; allowed: {', '.join(allowed)}")
        bad = [k for k in self.columns if k not in INPUTS]
        if bad:
            raise UserError(f"column map: unknown input(s) {', '.join(map(repr, bad))}; allowed: {', '.join(INPUTS)}")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 1000):
            raise UserError(f"rate {self.rate_hz!r} Hz: allowed: > 0 and <= 1000")
        for cls, cat in self.classes.items():
            if cat not in CATEGORIES:
                raise UserError(f"class map {cls}={cat}: {cat!r} is not a category; allowed: {', '.join(CATEGORIES)}")
        if not (isinstance(self.delimiter, str) and len(self.delimiter) == 1):
            raise UserError(f"delimiter {self.delimiter!r}: one character")
        for name, value in (("rotate_deg", self.rotate_deg), *(("translate", v) for v in self.translate),
                            *(("centre", v) for v in (self.centre or ()))):
            if not math.isfinite(value):
                raise UserError(f"{name} {value!r}: must be finite")
        return self


PRESETS: dict[str, ConvertSpec] = {
    "levelx": ConvertSpec(
        columns={"group": "recordingId", "track_id": "trackId", "frame": "frame", "x": "xCenter", "y": "yCenter",
                 "yaw": "heading", "vx": "xVelocity", "vy": "yVelocity", "length": "length", "width": "width",
                 "category": "class"},
        heading_units="deg", rate_hz=25.0, preset="levelx"),
    "interaction": ConvertSpec(
        columns={"group": "case_id", "track_id": "track_id", "frame": "frame_id", "t": "timestamp_ms",
                 "category": "agent_type", "x": "x", "y": "y", "vx": "vx", "vy": "vy", "yaw": "psi_rad",
                 "length": "length", "width": "width"},
        time_units="ms", rate_hz=10.0, preset="interaction"),
}


def preset_spec(name: str | None, **overrides: Any) -> ConvertSpec:
    """A preset (or the plain defaults) with the options given (None: keep the preset's); the column map
    given is laid over the preset's."""
    if name is not None and name not in PRESETS:
        raise UserError(f"preset {name!r} is not known; allowed: {', '.join(PRESETS)}")
    base = PRESETS[name] if name else ConvertSpec()
    given = {k: v for k, v in overrides.items() if v is not None}
    if "columns" in given:
        given["columns"] = {**base.columns, **given["columns"]}
    if "classes" in given:
        given["classes"] = {**base.classes, **given["classes"]}
    return replace(base, **given).check()


# ----------------------------------------------------------------------------- reading

def _read(path: Path, spec: ConvertSpec) -> pd.DataFrame:
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path, sep=spec.delimiter, skipinitialspace=True)
    except (OSError, ValueError, pd.errors.ParserError) as e:
        raise UserError(f"{path}: cannot read: {str(e).strip().splitlines()[0] if str(e).strip() else e}") from None
    df.columns = [str(c).strip() for c in df.columns]
    if not len(df):
        raise UserError(f"{path}: no rows (a header-only file?)")
    if spec.preset == "levelx" and spec.columns.get("category") not in df.columns:
        df = _join_levelx_meta(path, df, spec)
    return df


def _join_levelx_meta(path: Path, df: pd.DataFrame, spec: ConvertSpec) -> pd.DataFrame:
    """levelX keeps classes in ``<id>_tracksMeta.csv`` beside ``<id>_tracks.csv``."""
    meta = Path(spec.meta) if spec.meta else path.with_name(path.name.replace("_tracks.", "_tracksMeta."))
    if meta == path or not meta.is_file():
        raise UserError(f"{path}: levelx tracks carry no class; the tracksMeta file {str(meta)!r} is not there "
                        "(give it with --meta)")
    m = pd.read_csv(meta, sep=spec.delimiter, skipinitialspace=True)
    m.columns = [str(c).strip() for c in m.columns]
    keys = [k for k in ("recordingId", "trackId") if k in m.columns and k in df.columns]
    cls = spec.columns.get("category", "class")
    if "trackId" not in keys or cls not in m.columns:
        raise UserError(f"{meta}: a tracksMeta file needs trackId and {cls} columns; it has {', '.join(m.columns)}")
    return df.merge(m[keys + [cls]], on=keys, how="left")


def _column(df: pd.DataFrame, spec: ConvertSpec, name: str, path: Path) -> np.ndarray | None:
    col = spec.columns.get(name, name)
    if col not in df.columns:
        return None
    values = pd.to_numeric(df[col], errors="coerce") if name != "category" else df[col]
    if name != "category" and values.isna().any():
        i = int(np.flatnonzero(values.isna().to_numpy())[0])
        raise UserError(f"{path}: column {col!r} ({name}) holds a non-numeric or empty value at row {i}")
    return values.to_numpy(dtype=float) if name != "category" else values.astype(str).to_numpy()


# ----------------------------------------------------------------------------- conversion

def _twin_frame_centre(intersection: int | str) -> tuple[tuple[float, float], Any]:
    from testbed.twin.network import junction_centre
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import profile_network, resolve_intersection

    profile = load_twin_profile(resolve_intersection(intersection))
    cx, cy = junction_centre(profile_network(profile))
    return (cx - profile.rsu.x_m, cy - profile.rsu.y_m), profile


def convert_frame(df: pd.DataFrame, spec: ConvertSpec, source: str | Path = "<DataFrame>",
                  intersection: int | str | None = None) -> pd.DataFrame:
    """``df`` (a file's rows, the file's column names) as a log DataFrame of the twin's schema, 10 Hz."""
    path = Path(str(source))
    spec.check()
    need = [n for n in ("track_id", "x", "y") if spec.columns.get(n, n) not in df.columns]
    if not any(spec.columns.get(n, n) in df.columns for n in ("t", "frame")):
        need.append("t or frame")
    if need:
        raise UserError(f"{path}: missing input column(s) {', '.join(need)} (file columns: "
                        f"{', '.join(map(str, df.columns[:20]))}); map them with --columns NAME=COLUMN")
    col = {n: _column(df, spec, n, path) for n in INPUTS}
    pos = POSITION_UNITS[spec.units]
    x, y = col["x"] * pos, col["y"] * pos
    if col["t"] is not None:
        t = col["t"] * TIME_UNITS[spec.time_units]
        in_period = None
    else:
        if spec.rate_hz is None:
            raise UserError(f"{path}: no time column; give the frame rate (--rate HZ) to time the frames")
        t = col["frame"] / spec.rate_hz
        in_period = 1.0 / spec.rate_hz
    vs = SPEED_UNITS[spec.speed_units]
    vx = col["vx"] * vs if col["vx"] is not None else None
    vy = col["vy"] * vs if col["vy"] is not None else None
    if (vx is None) != (vy is None):
        vx = vy = None  # one velocity component alone says nothing about the direction
    v = col["v"] * vs if col["v"] is not None else None
    yaw = col["yaw"]
    if yaw is not None and spec.heading_units == "deg":
        yaw = np.radians(yaw)
    if spec.axes == "image":
        y = -y
        vy = -vy if vy is not None else None
        yaw = -yaw if yaw is not None else None
    a = math.radians(spec.rotate_deg)
    tx, ty = spec.translate
    if spec.centre is not None:
        if intersection is None:
            raise UserError("--centre needs a twin (--intersection N or --twin DIR): the point is put on its "
                            "junction centre")
        (jx, jy), _ = _twin_frame_centre(intersection)
        cx, cy = spec.centre
        tx, ty = jx - (math.cos(a) * cx - math.sin(a) * cy), jy - (math.sin(a) * cx + math.cos(a) * cy)
    c, s = math.cos(a), math.sin(a)
    x, y = c * x - s * y + tx, s * x + c * y + ty
    if vx is not None and vy is not None:
        vx, vy = c * vx - s * vy, s * vx + c * vy
    if yaw is not None:
        yaw = yaw + a
    n = len(df)
    length = col["length"] * pos if col["length"] is not None else np.zeros(n)
    width = col["width"] * pos if col["width"] is not None else np.zeros(n)
    cats = _categories(col["category"], spec, n)
    group = col["group"] if col["group"] is not None else np.zeros(n)
    _check_input_speed(path, group, col["track_id"], t, x, y, v, vx, vy, cats)
    return _resample(group, col["track_id"], t, x, y, yaw, v, vx, vy, length, width, cats, in_period)


def _check_input_speed(path: Path, group, track, t, x, y, v, vx, vy, cats) -> None:
    """The speed ratio on the file's own samples, before resampling hides a wrong time unit or rate
    (resampled, a ms stamp read as seconds would pass the frame-period check)."""
    from testbed.twin.fit import FitSpec, speed_cause, speed_ratio, track_windows

    speed = v if v is not None else (np.hypot(vx, vy) if vx is not None else None)
    if speed is None:
        return  # speeds come from the positions: nothing to compare
    ids = pd.factorize(pd.MultiIndex.from_arrays([group, track]))[0]
    win = track_windows(pd.DataFrame({"track_id": ids, "t": t, "x": x, "y": y, "v": speed, "category": cats}))
    ratio, n = speed_ratio(win)
    spec = FitSpec()
    if ratio is not None and n >= spec.min_windows and not spec.speed_ratio[0] <= ratio <= spec.speed_ratio[1]:
        raise UserError(f"{path}: with these options the file's finite-difference speed is {ratio:.3g} x its "
                        f"speed (median over {n} moving windows of its own samples): {speed_cause(ratio)}")


def _categories(raw: np.ndarray | None, spec: ConvertSpec, n: int) -> np.ndarray:
    if raw is None:
        return np.full(n, "unknown", dtype=object)
    table = {**CLASS_MAP, **{k.lower(): v for k, v in spec.classes.items()}}
    return np.array([table.get(str(r).strip().lower(), "unknown") for r in raw], dtype=object)


def _resample(group, track, t, x, y, yaw, v, vx, vy, length, width, cats, in_period) -> pd.DataFrame:
    """Per (group, track): linear interpolation on the 0.1 s grid inside the track's own time span."""
    keys = pd.MultiIndex.from_arrays([group, track])
    codes, uniq = pd.factorize(keys, sort=True)
    groups = np.unique(np.asarray([u[0] for u in uniq]))
    order = np.lexsort((t, codes))
    codes, t = codes[order], t[order]
    arrays = {"x": x[order], "y": y[order], "length": length[order], "width": width[order]}
    if vx is not None and vy is not None:
        arrays["vx"], arrays["vy"] = vx[order], vy[order]
    if v is not None:
        arrays["v"] = v[order]
    yaw = yaw[order] if yaw is not None else None
    cats = cats[order]
    # groups follow one another: each group's time starts GROUP_GAP_S after the previous one ended
    group_of = np.asarray([uniq[k][0] for k in codes])
    offset = np.zeros(len(t))
    shift = 0.0
    for gval in (groups if len(groups) > 1 else ()):  # one group keeps its own times (epoch seconds)
        m = group_of == gval
        lo, hi = t[m].min(), t[m].max()
        offset[m] = shift - lo
        shift += (hi - lo) + GROUP_GAP_S
    t = t + offset
    t0 = 0.0
    starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
    ends = np.r_[starts[1:], len(codes)]
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "track_id", "x", "y", "yaw", "v", "v_lon", "v_lat",
                                                       "length", "width", "category")}
    med = np.median(np.diff(t)[np.diff(codes) == 0]) if len(t) > 1 and (np.diff(codes) == 0).any() else FRAME_PERIOD_S
    period = in_period or float(med)
    for new_id, (a, b) in enumerate(zip(starts, ends), start=1):
        tt = t[a:b]
        keep = np.r_[True, np.diff(tt) > 1e-9]  # a repeated stamp: the first row
        idx = np.arange(a, b)[keep]
        tt = t[idx]
        k0, k1 = math.ceil((tt[0] - t0) / FRAME_PERIOD_S - 1e-6), math.floor((tt[-1] - t0) / FRAME_PERIOD_S + 1e-6)
        if k1 < k0:
            continue
        grid = t0 + np.arange(k0, k1 + 1) * FRAME_PERIOD_S
        if len(tt) > 1:  # not across a gap: a grid point between two samples too far apart is dropped
            j = np.searchsorted(tt, grid - 1e-9)
            at_sample = np.abs(tt[np.minimum(j, len(tt) - 1)] - grid) < 1e-6
            jj = np.clip(j, 1, len(tt) - 1)
            grid = grid[at_sample | (tt[jj] - tt[jj - 1] <= MAX_GAP_PERIODS * period + 1e-9)]
        if not len(grid):
            continue
        ip = {k: np.interp(grid, tt, arr[idx]) for k, arr in arrays.items()}
        px, py = ip["x"], ip["y"]
        if "vx" in ip:
            gvx, gvy = ip["vx"], ip["vy"]
        else:
            gvx = np.gradient(px, grid) if len(grid) > 1 else np.zeros(1)
            gvy = np.gradient(py, grid) if len(grid) > 1 else np.zeros(1)
        speed = ip["v"] if "v" in ip else np.hypot(gvx, gvy)
        if yaw is not None:
            h = np.interp(grid, tt, np.unwrap(yaw[idx]))
        else:
            h = np.unwrap(np.arctan2(gvy, gvx)) if len(grid) else np.zeros(0)
        h = np.asarray(wrap_angle(h), dtype=float)
        ch, sh = np.cos(h), np.sin(h)
        if "vx" in ip or "v" not in ip:
            v_lon, v_lat = gvx * ch + gvy * sh, -gvx * sh + gvy * ch
        else:
            v_lon, v_lat = speed, np.zeros(len(grid))
        out["t"].append(grid)
        out["track_id"].append(np.full(len(grid), new_id, dtype=np.int64))
        for k, arr in (("x", px), ("y", py), ("yaw", h), ("v", np.abs(speed)), ("v_lon", v_lon), ("v_lat", v_lat),
                       ("length", ip["length"]), ("width", ip["width"])):
            out[k].append(arr)
        out["category"].append(np.full(len(grid), pd.Series(cats[idx]).mode().iloc[0], dtype=object))
    if not out["t"]:
        raise UserError("no track spans one 0.1 s step: nothing to resample")
    res = pd.DataFrame({k: np.concatenate(v) for k, v in out.items()})
    res["t"] = np.round(res["t"].to_numpy(), 6)
    res["frame"] = np.round(res["t"].to_numpy() / FRAME_PERIOD_S).astype(np.int64)
    return res


def convert_file(path: str | Path, out: str | Path, spec: ConvertSpec, *, intersection: int | str | None = None,
                 ) -> tuple[Path, dict[str, Any]]:
    """Convert ``path`` into the log ``out`` (Parquet or CSV by suffix); with a twin the result must fit it.
    Returns (the path written, a summary: rows, tracks, and the fit figures)."""
    from testbed.twin.direction import ClassifierSpec, classify_tracks
    from testbed.twin.fit import check_fit
    from testbed.twin.schema import validate_log, write_log

    path, out = Path(path), Path(out)
    spec.check()
    if not out.parent.is_dir():
        raise UserError(f"--out {str(out)!r}: folder {str(out.parent)!r} does not exist")
    raw = _read(path, spec)
    df = convert_frame(raw, spec, path, intersection)
    classifier = ClassifierSpec()
    name = None
    if intersection is not None:
        _, profile = _twin_frame_centre(intersection)
        classifier, name = (profile.classifier or classifier), profile.name
    classes = classify_tracks(df, **classifier.kwargs())
    df["direction"] = df["track_id"].map(classes).fillna("unknown")
    df = validate_log(df, f"{path} (converted)")
    report = check_fit(df, intersection, f"{path} (converted)")
    meta: dict[str, Any] = {"source": "ldt twin convert", "converted_from": str(path.resolve()),
                            "convert": {k: v for k, v in asdict(spec).items() if v not in (None, {}, ())}}
    if name:
        meta["intersection"] = name
    write_log(df, out, metadata=meta)
    return out, {"rows": int(len(df)), "tracks": int(df["track_id"].nunique()), "fit": report.to_dict()}


def parse_pairs(text: str | None, what: str) -> dict[str, str]:
    """``a=b,c=d`` -> ``{a: b, c: d}`` (for --columns and --classes)."""
    if not text:
        return {}
    out = {}
    for item in text.split(","):
        if "=" not in item:
            raise UserError(f"{what} {item!r}: expected NAME=VALUE, comma-separated")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def parse_xy(text: str | None, what: str) -> tuple[float, float] | None:
    """``"x,y"`` -> (x, y) in metres."""
    if text is None:
        return None
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{what} {text!r}: expected X,Y (two numbers, metres)") from None
    return a, b
