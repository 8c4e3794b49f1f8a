"""The RSU's imperfect sensor at 10 Hz: range, occlusion, misses, noise, false positives, then tracking.

``RsuPerception.perceive(gt)`` turns a ``GroundTruthFrame`` (every object SUMO
simulates, RSU frame) into the ``PerceivedFrame`` the RSU publishes. It runs in
two stages, both usable on their own:

1. ``detect(gt) -> Detections`` (the sensor):

   - range: an object is a candidate when its centre is within
     ``sensor_range_m`` of the RSU (the origin);
   - occlusion (2D line of sight from the origin, when ``occlusion.enabled``):
     each object's footprint is its oriented box (length x width, yaw); its
     angular interval is the span of its four corners' bearings. Another
     object *j* blocks object *i* where their intervals overlap if *j*'s
     centre is nearer to the RSU than *i*'s and *j*'s category is in
     ``occlusion.occluders``. The covered fraction ``f`` of *i* is the length
     of the union of the blocked parts of its interval over the interval's
     length (pairwise and sorted-union, vectorised in numpy). Rule:
     ``f >= occlusion.full_fraction`` (0.8) -> not detected;
     ``occlusion.partial_fraction <= f < full_fraction`` -> the detection
     probability is scaled by ``(full - f) / (full - partial)`` (linear from
     1 down to 0); ``f < partial_fraction`` (0.3) -> unaffected. An object
     whose box contains the RSU hides everything. Height (2.5D, on by
     default): the sensor sits ``occlusion.sensor_height_m`` (5 m) above the
     road and every category has a typical height (``CATEGORY_HEIGHT_M``);
     a nearer object blocks only where the sight line over its top hides
     ``i`` to less than ``min_visible_m`` (0.5 m) below ``i``'s top, i.e.
     ``H - (H - h_j) r_i / r_j > h_i - min_visible_m`` (ranges of centres).
     So cars rarely hide cars from a pole-mounted sensor, while a bus or a
     truck hides what is close behind it; ``sensor_height_m: null`` gives
     the pure 2D rule (every nearer box blocks), which makes objects next to
     the RSU shadow wide sectors.
   - misses: detected with probability ``detection_probability`` (one number,
     or a mapping per category with ``default``) times
     ``1 - detection_range_falloff * (r / sensor_range_m)^2`` times the
     occlusion factor;
   - noise (per detection, independent): position ``N(0, position_sd_m)``
     per axis, heading ``N(0, heading_sd_rad)`` (wrapped), length and width
     ``N(0, size_sd_m)`` (floored at 0.1 m); the category is kept;
   - false positives: clutter sources are born as a Poisson process, placed
     uniformly over the sensor disc, with a size uniform in 0.5-2.5 m x
     0.5-2.0 m and a random heading, and live a uniform 1..L frames
     (``false_positive_lifetime_frames``); each frame a live source gives one
     detection (with position, heading and size noise). The birth rate is
     ``false_positives_per_frame / mean lifetime`` so that the number of false
     detections in a frame is Poisson with mean ``false_positives_per_frame``
     in steady state (an M/G/inf queue). Their category is
     ``false_positive_category`` (``unknown``) and their label "".

2. ``Tracker.step`` (``testbed.twin.tracking``): association, constant-velocity
   Kalman filter, M-of-N birth, coasting, ids. The published velocity is the
   tracker's estimate projected on the tracked (noisy, smoothed) heading:
   ``v_lon = vx cos(yaw) + vy sin(yaw)``, ``v_lat = -vx sin(yaw) + vy cos(yaw)``,
   ``v = |(vx, vy)|``; ``speed_sd_mps`` (default 0) adds a further Gaussian
   error to the published speed (both components scaled alike), for sensors
   whose tracker is worse than this one. Tracks whose estimated position is
   beyond ``sensor_range_m`` are not published.

Randomness comes only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from testbed.config import Reader
from testbed.twin.frame import CATEGORIES, CATEGORY_CODE, GroundTruthFrame, PerceivedFrame
from testbed.twin.kernels import covered_fraction_kernel
from testbed.twin.tracking import Detections, Tracker, TrackerSpec, _wrap

PERCEPTION_KEYS = (
    "sensor_range_m", "position_sd_m", "heading_sd_rad", "size_sd_m", "speed_sd_mps",
    "detection_probability", "detection_range_falloff", "false_positives_per_frame",
    "false_positive_lifetime_frames", "false_positive_category", "occlusion", "tracker",
)
OCCLUSION_KEYS = ("enabled", "full_fraction", "partial_fraction", "occluders", "sensor_height_m", "min_visible_m")
TRACKER_KEYS = (
    "measurement_sd_m", "accel_sd_mps2", "init_speed_sd_mps", "gate_chi2", "gate_max_m", "confirm_hits",
    "confirm_window", "max_coast_frames", "publish_coast_frames", "heading_gain", "size_gain",
)


#: typical heights of road users (m), for the sensor-height test of the occlusion model
CATEGORY_HEIGHT_M = {"car": 1.5, "truck": 3.5, "bus": 3.2, "motorcycle": 1.4, "bicycle": 1.7, "pedestrian": 1.75,
                     "unknown": 1.5}


@dataclass(frozen=True)
class OcclusionSpec:
    enabled: bool = True
    full_fraction: float = 0.8
    partial_fraction: float = 0.3
    occluders: tuple[str, ...] = CATEGORIES
    #: the sensor's mounting height (m); None: pure 2D line of sight (every nearer box blocks)
    sensor_height_m: float | None = 5.0
    #: with a sensor height: an object whose top shows at least this much above a nearer one's shadow is not blocked
    min_visible_m: float = 0.5


@dataclass(frozen=True)
class PerceptionSpec:
    """The ``perception:`` section of a twin profile, validated."""

    sensor_range_m: float = 50.0
    position_sd_m: float = 0.15
    heading_sd_rad: float = 0.05
    size_sd_m: float = 0.1
    speed_sd_mps: float = 0.0
    #: detection probability per category, in CATEGORIES order
    detection_probability: tuple[float, ...] = (0.98,) * len(CATEGORIES)
    detection_range_falloff: float = 0.0
    false_positives_per_frame: float = 0.1
    false_positive_lifetime_frames: int = 3
    false_positive_category: str = "unknown"
    occlusion: OcclusionSpec = field(default_factory=OcclusionSpec)
    tracker: TrackerSpec = field(default_factory=TrackerSpec)


def parse_perception(data: Any, source: str = "<memory>", path: str = "perception") -> PerceptionSpec:
    """Validate a ``perception:`` mapping (unknown keys, ranges) into a ``PerceptionSpec``."""
    r = Reader(source, path, data)
    d = PerceptionSpec()
    rng_m = r.number("sensor_range_m", d.sensor_range_m, minimum=0.0, min_exclusive=True, maximum=1000.0)
    pos_sd = r.number("position_sd_m", d.position_sd_m, minimum=0.0, maximum=10.0)
    hdg_sd = r.number("heading_sd_rad", d.heading_sd_rad, minimum=0.0, maximum=np.pi)
    size_sd = r.number("size_sd_m", d.size_sd_m, minimum=0.0, maximum=5.0)
    spd_sd = r.number("speed_sd_mps", d.speed_sd_mps, minimum=0.0, maximum=20.0)

    probs = list(d.detection_probability)
    if r.has("detection_probability"):
        raw = r.raw("detection_probability")
        if isinstance(raw, dict):
            pr = r.sub("detection_probability")
            default = pr.number("default", d.detection_probability[0], minimum=0.0, maximum=1.0)
            probs = [pr.number(name, default, minimum=0.0, maximum=1.0) for name in CATEGORIES]
            pr.finish(("default",) + CATEGORIES)
        else:
            p = r.number("detection_probability", minimum=0.0, maximum=1.0)
            probs = [p] * len(CATEGORIES)
    falloff = r.number("detection_range_falloff", d.detection_range_falloff, minimum=0.0, maximum=1.0)
    fp_rate = r.number("false_positives_per_frame", d.false_positives_per_frame, minimum=0.0, maximum=100.0)
    fp_life = r.integer("false_positive_lifetime_frames", d.false_positive_lifetime_frames, minimum=1, maximum=1000)
    fp_cat = r.choice("false_positive_category", d.false_positive_category, CATEGORIES)

    occ = OcclusionSpec()
    if r.has("occlusion"):
        raw = r.raw("occlusion")
        if isinstance(raw, bool):
            occ = OcclusionSpec(enabled=raw)
        else:
            o = r.sub("occlusion")
            enabled = o.raw("enabled") if o.has("enabled") else True
            if not isinstance(enabled, bool):
                o.fail("enabled", f"expected true or false, got {enabled!r}")
            full = o.number("full_fraction", occ.full_fraction, minimum=0.0, min_exclusive=True, maximum=1.0)
            partial = o.number("partial_fraction", min(occ.partial_fraction, full), minimum=0.0, maximum=1.0)
            if partial > full:
                o.fail("partial_fraction", f"{partial:g} is above full_fraction {full:g}")
            occluders = occ.occluders
            if o.has("occluders"):
                lst = o.raw("occluders")
                if not isinstance(lst, list) or any(c not in CATEGORIES for c in lst):
                    o.fail("occluders", f"expected a list of categories from: {', '.join(CATEGORIES)}; got {lst!r}")
                occluders = tuple(lst)
            height = occ.sensor_height_m
            if o.has("sensor_height_m") and o.raw("sensor_height_m") is None:
                height = None
            else:
                height = o.number("sensor_height_m", height, minimum=0.0, min_exclusive=True, maximum=100.0)
            visible = o.number("min_visible_m", occ.min_visible_m, minimum=0.0, maximum=10.0)
            o.finish(OCCLUSION_KEYS)
            occ = OcclusionSpec(enabled=enabled, full_fraction=full, partial_fraction=partial, occluders=occluders,
                                sensor_height_m=height, min_visible_m=visible)

    td = TrackerSpec()
    trk = td
    if r.has("tracker"):
        t = r.sub("tracker")
        window = t.integer("confirm_window", td.confirm_window, minimum=1, maximum=100)
        hits = t.integer("confirm_hits", td.confirm_hits, minimum=1, maximum=100)
        if hits > window:
            t.fail("confirm_hits", f"{hits} is above confirm_window {window}")
        coast = t.integer("max_coast_frames", td.max_coast_frames, minimum=0, maximum=1000)
        trk = TrackerSpec(
            measurement_sd_m=t.number("measurement_sd_m", None, minimum=0.0, min_exclusive=True, maximum=10.0),
            accel_sd_mps2=t.number("accel_sd_mps2", td.accel_sd_mps2, minimum=0.0, min_exclusive=True, maximum=50.0),
            init_speed_sd_mps=t.number("init_speed_sd_mps", td.init_speed_sd_mps, minimum=0.0, min_exclusive=True,
                                       maximum=100.0),
            gate_chi2=t.number("gate_chi2", td.gate_chi2, minimum=0.0, min_exclusive=True, maximum=1000.0),
            gate_max_m=t.number("gate_max_m", td.gate_max_m, minimum=0.0, min_exclusive=True, maximum=100.0),
            confirm_hits=hits,
            confirm_window=window,
            max_coast_frames=coast,
            publish_coast_frames=t.integer("publish_coast_frames", min(td.publish_coast_frames, coast), minimum=0,
                                           maximum=coast),
            heading_gain=t.number("heading_gain", td.heading_gain, minimum=0.0, min_exclusive=True, maximum=1.0),
            size_gain=t.number("size_gain", td.size_gain, minimum=0.0, min_exclusive=True, maximum=1.0),
        )
        t.finish(TRACKER_KEYS)
    r.finish(PERCEPTION_KEYS)
    return PerceptionSpec(
        sensor_range_m=rng_m, position_sd_m=pos_sd, heading_sd_rad=hdg_sd, size_sd_m=size_sd, speed_sd_mps=spd_sd,
        detection_probability=tuple(probs), detection_range_falloff=falloff, false_positives_per_frame=fp_rate,
        false_positive_lifetime_frames=fp_life, false_positive_category=fp_cat, occlusion=occ, tracker=trk,
    )


def covered_fraction(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray,
                     occluder: np.ndarray | None = None, height: np.ndarray | None = None,
                     sensor_height_m: float | None = None, min_visible_m: float = 0.5) -> np.ndarray:
    """Fraction of each object's angular interval (seen from the origin) hidden by nearer occluders' boxes.

    ``occluder``: bool per object, whether it can block others (default: all). With
    ``sensor_height_m`` and ``height`` (per object), a nearer object *j* blocks *i* only if the
    shadow of *j*'s top, seen from the sensor, reaches within ``min_visible_m`` of *i*'s top at
    *i*'s range: ``H - (H - h_j) r_i / r_j > h_i - min_visible_m``. Intervals are
    measured relative to each object's centre bearing, so nothing wraps; each object's hidden
    part is the length of the union of its occluders' intervals (a sorted sweep). The loops run
    compiled (``testbed.twin.kernels``).
    """
    n = len(x)
    if n < 2:
        return np.zeros(n)
    f64 = np.float64
    use_height = sensor_height_m is not None and height is not None
    return covered_fraction_kernel(
        np.asarray(x, dtype=f64), np.asarray(y, dtype=f64), np.asarray(yaw, dtype=f64),
        np.asarray(length, dtype=f64), np.asarray(width, dtype=f64),
        np.ones(n, dtype=bool) if occluder is None else np.asarray(occluder, dtype=bool),
        np.asarray(height, dtype=f64) if use_height else np.zeros(n), use_height,
        float(sensor_height_m) if use_height else 0.0, float(min_visible_m))


class RsuPerception:
    """One RSU's sensor and tracker; call ``perceive`` once per frame, in time order."""

    def __init__(self, spec: PerceptionSpec, rsu_id: str, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rsu_id = rsu_id
        self.rng = rng
        # the speed noise added after tracking has a stream of its own, so that the sensor
        # (detect) and the tracker (track) may run in different processes and still
        # reproduce exactly what perceive() gives
        self._speed_rng = rng.spawn(1)[0] if rng is not None else None
        tspec = spec.tracker
        if tspec.measurement_sd_m is None:
            tspec = replace(tspec, measurement_sd_m=max(spec.position_sd_m, 0.02))
        self.tracker = Tracker(tspec)
        self._p_cat = np.asarray(spec.detection_probability, dtype=float)
        occ = np.zeros(len(CATEGORIES), dtype=bool)
        occ[[CATEGORY_CODE[c] for c in spec.occlusion.occluders]] = True
        self._occ_cat = occ
        self._all_occlude = bool(occ.all())
        self._height = np.array([CATEGORY_HEIGHT_M[c] for c in CATEGORIES])
        self._fp_code = np.int8(CATEGORY_CODE[spec.false_positive_category])
        life = spec.false_positive_lifetime_frames
        self._fp_birth_rate = spec.false_positives_per_frame / ((life + 1) / 2.0)
        # live clutter sources: x, y, yaw, length, width, frames left
        self._fp = np.zeros((0, 6))
        self._sd = np.array([spec.position_sd_m, spec.position_sd_m, spec.heading_sd_rad, spec.size_sd_m,
                             spec.size_sd_m])
        #: the last frame's (indices into the ground truth in range, their covered fractions), for inspection
        self.last_covered: tuple[np.ndarray, np.ndarray] = (np.zeros(0, dtype=np.int64), np.zeros(0))

    # -- the sensor ---------------------------------------------------------------------------------
    def visibility(self, gt: GroundTruthFrame, known: tuple | None = None) -> tuple:
        """The sensor's geometry, without randomness: objects in range and how much of each
        nearer objects hide. Deterministic, so the expensive part, ``(in_range, covered)``,
        may be computed in another process (``testbed.twin.stream`` does, next to SUMO)
        and handed back as ``known``."""
        spec = self.spec
        x, y = np.asarray(gt.x, dtype=float), np.asarray(gt.y, dtype=float)
        r2 = x * x + y * y
        if known is None:
            cand = (r2 <= spec.sensor_range_m ** 2).nonzero()[0]
        else:
            cand = known[0]
        G = np.array([x, y, gt.yaw, gt.length, gt.width], dtype=float).T[cand]
        cat = np.asarray(gt.category, dtype=np.int8)[cand]
        if known is not None:
            f = known[1]
        elif spec.occlusion.enabled and len(cand) > 1:
            o = spec.occlusion
            f = covered_fraction(G[:, 0], G[:, 1], G[:, 2], G[:, 3], G[:, 4],
                                 None if self._all_occlude else self._occ_cat[cat], self._height[cat],
                                 o.sensor_height_m, o.min_visible_m)
        else:
            f = None
        return cand, G, cat, r2[cand], f

    def detect(self, gt: GroundTruthFrame, known: tuple | None = None) -> Detections:
        """The sensor alone: range, occlusion, misses, noise and false positives (no tracking).
        ``known``: this frame's ``(in_range, covered)`` if already computed (see ``visibility``)."""
        spec, rng = self.spec, self.rng
        R = spec.sensor_range_m
        cand, G, cat, r2c, f = self.visibility(gt, known)
        n = len(cand)
        p = self._p_cat[cat]
        if spec.detection_range_falloff > 0.0:
            p = p * (1.0 - spec.detection_range_falloff * (r2c / (R * R)))
        if f is not None:
            o = spec.occlusion
            self.last_covered = (cand, f)
            if o.full_fraction > o.partial_fraction:
                scale = (o.full_fraction - f) * (1.0 / (o.full_fraction - o.partial_fraction))
                p = p * np.minimum(np.maximum(scale, 0.0), 1.0)
            else:
                p = p * (f < o.full_fraction)
        else:
            self.last_covered = (cand, np.zeros(n))
        hit = (rng.random(n) < p).nonzero()[0]
        Z = G[hit]
        dcat = cat[hit]
        ids = gt.sumo_id
        label = [ids[i] for i in cand[hit].tolist()]

        # false positives: age the live sources, give birth, emit one detection each
        fp = self._fp
        if len(fp):
            fp[:, 5] -= 1.0
            fp = fp[fp[:, 5] > 0.0]
        nb = rng.poisson(self._fp_birth_rate) if self._fp_birth_rate > 0.0 else 0
        if nb:
            u = rng.random((nb, 6))
            rr = R * np.sqrt(u[:, 0])
            th = 2.0 * np.pi * u[:, 1]
            born = np.column_stack([rr * np.cos(th), rr * np.sin(th), np.pi * (2.0 * u[:, 2] - 1.0),
                                    0.5 + 2.0 * u[:, 3], 0.5 + 1.5 * u[:, 4],
                                    np.floor(u[:, 5] * spec.false_positive_lifetime_frames) + 1.0])
            fp = np.concatenate([fp, born]) if len(fp) else born
        self._fp = fp
        m = len(fp)
        if m:
            Z = np.concatenate([Z, fp[:, :5]])
            dcat = np.concatenate([dcat, np.full(m, self._fp_code)])
            label += [""] * m
        Z = Z + rng.standard_normal(Z.shape) * self._sd
        Z[:, 2] = _wrap(Z[:, 2])
        np.maximum(Z[:, 3:5], 0.1, out=Z[:, 3:5])
        return Detections(dcat, Z, label)

    # -- sensor + tracker ---------------------------------------------------------------------------
    def perceive(self, gt: GroundTruthFrame, known: tuple | None = None) -> PerceivedFrame:
        return self.track(gt.t, gt.frame, self.detect(gt, known))

    def track(self, t: float, frame: int, det: Detections, centre: tuple[float, float] = (0.0, 0.0)) -> PerceivedFrame:
        """The tracker's half of ``perceive``: detections of one frame in, published tracks out.

        ``centre``: where the sensor is in the frame of the detections (the RSU: the origin; a
        CAV's onboard sensor tracks in the RSU frame and publishes around its own position)."""
        tr = self.tracker.step(t, det)
        R = self.spec.sensor_range_m
        dx, dy = tr.x - centre[0], tr.y - centre[1]
        inr = dx * dx + dy * dy <= R * R
        vx, vy, yaw = tr.vx, tr.vy, tr.yaw
        label = tr.label
        if np.count_nonzero(inr) < len(inr):
            vx, vy, yaw = vx[inr], vy[inr], yaw[inr]
            label = [lab for lab, keep in zip(label, inr.tolist()) if keep]
            tr_sel = lambda a: a[inr]  # noqa: E731
        else:
            tr_sel = lambda a: a  # noqa: E731
        c, s = np.cos(yaw), np.sin(yaw)
        v_lon = vx * c + vy * s
        v_lat = vy * c - vx * s
        v = np.hypot(vx, vy)
        if self.spec.speed_sd_mps > 0.0 and len(v):
            v_new = np.maximum(v + self.spec.speed_sd_mps * self._speed_rng.standard_normal(len(v)), 0.0)
            scale = np.where(v > 1e-9, v_new / np.maximum(v, 1e-9), 0.0)
            v, v_lon, v_lat = v_new, v_lon * scale, v_lat * scale
        return PerceivedFrame(
            t=t, frame=frame, rsu_id=self.rsu_id, track_id=tr_sel(tr.track_id), category=tr_sel(tr.category),
            length=tr_sel(tr.length), width=tr_sel(tr.width), x=tr_sel(tr.x), y=tr_sel(tr.y), yaw=yaw, v=v,
            v_lon=v_lon, v_lat=v_lat, sumo_id=label,
        )
