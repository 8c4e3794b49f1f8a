"""What a CAV knows of its surroundings: its own sensor (onboard perception) fused with the RSUs' CP.

Two parts, both pure (no I/O), for the CAV process:

``OnboardPerception``: the CAV's roof sensor, modelled with the RSU's sensor model
(:class:`testbed.twin.perception.RsuPerception`: range, 2.5D occlusion, misses, noise, false
positives) by moving the ground truth into a frame centred on the CAV (a translation: all frames
are x east, y north) with the CAV itself left out (its own box would contain the sensor and hide
everything), so that range and line of sight are measured from the CAV. The detections are moved
back to the RSU frame *before* tracking, so the tracker runs in a fixed frame and its velocities
are over the ground, not relative to the moving CAV (ego motion is compensated with the CAV's
true position: localisation is assumed exact). Published tracks are those within the sensor
range of the CAV's current position.

:func:`fuse`: late fusion at object level, in the frame of the onboard objects (the RSU frame
whose map origin is ``origin_xy``):

1. CP messages whose perception time is more than ``max_age_s`` before ``now`` are dropped, and
   so are those perceived more than ``max_future_s`` after it (a frame from the future is no
   sensor's: a message stamped ``t = 1e9`` would otherwise never go stale).
2. The rest are moved into the frame (``msg.origin - origin_xy``) and, with ``predict``, moved
   forward by constant velocity over their age, ``now - msg.t``; their position variance grows by
   ``(cp_speed_sd_mps * age)^2`` for the velocity's error over that time.
3. CP objects within ``ego_gate_m`` of the ego are the RSU's view of the ego itself and are dropped.
4. Message by message (in the order given), CP objects are associated one-to-one with the fused
   list so far (the onboard objects first, then what earlier messages added): a pair is allowed
   when the centres are at most ``gate_m`` apart (Euclidean) and the coarse classes agree
   (vehicle: car, truck, bus, motorcycle; vulnerable road user: bicycle, pedestrian; ``unknown``
   agrees with both, as in the RSU tracker); allowed pairs are taken greedily, nearest first.
5. A matched pair keeps the existing object's state (category, size, heading, velocity: the
   onboard track, which the CAV sees at ``now``) with its position blended with the CP one by
   inverse variance per axis: ``x = (x_a / var_a + x_b / var_b) / (1 / var_a + 1 / var_b)``,
   ``var = 1 / (1 / var_a + 1 / var_b)``. The onboard variance is ``onboard_var_m2``, the CP one
   the message's ``var_x`` / ``var_y`` (floored at 1e-6 m^2).
6. Unmatched onboard objects stay; unmatched CP objects are added: that is what CP is for, the
   objects the CAV cannot see (occluded or beyond its range). The same object seen by two RSUs
   but not by the CAV is added once: the second RSU's copy matches the first's.

Each fused object has a source tag (:data:`SOURCES`): ``onboard``, ``cp`` (only CP saw it) or
``both`` (an onboard object that CP confirmed). Counts: ``n_onboard`` onboard objects in,
``n_cp`` CP objects in (fresh messages, ego copies excluded), ``n_matched`` fused objects tagged
``both``, ``n_cp_only`` tagged ``cp``; ``len(fused) == n_onboard + n_cp_only``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from testbed.nodes.cp_message import CpMessage, to_state_rows
from testbed.twin.frame import CATEGORIES, VEHICLE_CATEGORIES, GroundTruthFrame, PerceivedFrame
from testbed.twin.perception import OcclusionSpec, PerceptionSpec, RsuPerception
from testbed.twin.tracking import TrackerSpec

SOURCES = ("onboard", "cp", "both")
SOURCE_ONBOARD, SOURCE_CP, SOURCE_BOTH = 0, 1, 2

#: three frames at 10 Hz: older object lists describe a scene that has moved on
DEFAULT_MAX_AGE_S = 0.3
#: a CP frame may be perceived a little after the CAV's own frame (it came first); 2.5 frames at 10 Hz
DEFAULT_MAX_FUTURE_S = 0.25
DEFAULT_GATE_M = 2.0
#: CP objects this close to the ego's centre are the RSU's view of the ego (neighbours in the next
#: lane are ~3.5 m away, a leader's centre >= ~4.5 m)
DEFAULT_EGO_GATE_M = 2.0
#: the onboard track's position variance (m^2): onboard_spec's position noise, 0.1 m
DEFAULT_ONBOARD_VAR_M2 = 0.1 ** 2
#: error of a CP object's velocity used to predict it to ``now`` (m/s)
DEFAULT_CP_SPEED_SD_MPS = 1.0
_MIN_VAR = 1.0e-6

_C, _L, _W, _X, _Y, _YAW, _V, _V_LON, _V_LAT = range(9)
#: coarse class per category code: 0 vehicle, 1 vulnerable road user, -1 unknown (agrees with both)
COARSE_CLASS = np.array([0 if c in VEHICLE_CATEGORIES else (-1 if c == "unknown" else 1) for c in CATEGORIES],
                        dtype=np.int8)


def onboard_spec(range_m: float = 40.0, sensor_height_m: float = 1.9, *, position_sd_m: float = 0.1,
                 heading_sd_rad: float = 0.03, size_sd_m: float = 0.1, speed_sd_mps: float = 0.0,
                 detection_probability: float = 0.95, detection_range_falloff: float = 0.2,
                 false_positives_per_frame: float = 0.05, occlusion: bool = True,
                 tracker: TrackerSpec | None = None) -> PerceptionSpec:
    """The CAV's sensor as a PerceptionSpec. Engineering assumptions, not measurements:

    a roof LiDAR 1.9 m above the road (lower than the RSU's pole-mounted 5 m sensor, so a car
    hides what is close behind it and a bus or truck hides everything behind it), 40 m of
    useful range for object detection (a 32-beam sensor's returns thin out beyond that; the RSU
    gets 50 m), detection probability 0.95 at close range falling by 20 % at full range, 0.1 m
    position noise (nearer objects than the RSU's), 0.03 rad heading noise and 0.05 false
    positives per frame. ``detection_probability=1`` with zero noise and no false positives
    gives a deterministic sensor for tests.
    """
    return PerceptionSpec(
        sensor_range_m=float(range_m), position_sd_m=position_sd_m, heading_sd_rad=heading_sd_rad,
        size_sd_m=size_sd_m, speed_sd_mps=speed_sd_mps,
        detection_probability=(float(detection_probability),) * len(CATEGORIES),
        detection_range_falloff=detection_range_falloff, false_positives_per_frame=false_positives_per_frame,
        occlusion=OcclusionSpec(enabled=occlusion, sensor_height_m=sensor_height_m),
        tracker=tracker if tracker is not None else TrackerSpec(),
    )


class OnboardPerception:
    """One CAV's own sensor and tracker; call ``perceive`` once per frame, in time order."""

    def __init__(self, spec: PerceptionSpec, cav_id: str, rng: np.random.Generator) -> None:
        self.spec = spec
        self.cav_id = cav_id
        self._sensor = RsuPerception(spec, cav_id, rng)  # the sensor model and its tracker

    def perceive(self, gt: GroundTruthFrame, ego_xy: tuple[float, float] | None = None) -> PerceivedFrame:
        """The CAV's tracks in the RSU frame (``rsu_id`` = the CAV's id), never including the CAV.

        ``gt``: every object, RSU frame; the CAV itself (sumo id ``cav_id``) may be among them and
        is left out. ``ego_xy``: the sensor's position (the CAV's centre), RSU frame; default: the
        CAV's entry in ``gt`` (ValueError if it has none).
        """
        ids = gt.sumo_id
        try:
            k = ids.index(self.cav_id)
        except ValueError:
            k = -1
        if ego_xy is None:
            if k < 0:
                raise ValueError(f"{self.cav_id!r} is not in frame {gt.frame}'s ground truth; pass ego_xy")
            ex, ey = float(gt.x[k]), float(gt.y[k])
        else:
            ex, ey = float(ego_xy[0]), float(ego_xy[1])
        sel = (lambda a: np.delete(np.asarray(a), k)) if k >= 0 else np.asarray  # noqa: E731
        local = GroundTruthFrame(
            t=gt.t, frame=gt.frame, sumo_id=ids[:k] + ids[k + 1:] if k >= 0 else ids,
            category=sel(gt.category), length=sel(gt.length), width=sel(gt.width),
            x=sel(gt.x) - ex, y=sel(gt.y) - ey, yaw=sel(gt.yaw), v=sel(gt.v), v_lon=sel(gt.v_lon),
            v_lat=sel(gt.v_lat))
        det = self._sensor.detect(local)
        det.z[:, 0] += ex
        det.z[:, 1] += ey
        # tracked in the fixed (RSU) frame, published within range of the CAV
        return self._sensor.track(gt.t, gt.frame, det, centre=(ex, ey))


@dataclass
class FusedObjects:
    """The fused object list: one row per object (RSU frame of the onboard objects)."""

    #: (N, 9) the paper's states [c, l, w, x, y, theta, v, v_lon, v_lat], float64
    states: np.ndarray
    #: (N,) int8 codes into SOURCES
    source: np.ndarray
    #: (N,) position variances after blending (m^2)
    var_x: np.ndarray
    var_y: np.ndarray
    #: (N,) int64: the onboard track id (-1 if not given), or the CP object id of a CP-only object
    object_id: np.ndarray
    #: (N,) int32: the RSU whose CP first matched or added the object, -1 for onboard-only
    rsu_id: np.ndarray
    n_onboard: int = 0
    n_cp: int = 0
    n_matched: int = 0
    n_cp_only: int = 0
    #: CP messages dropped as older than max_age_s (or perceived more than max_future_s ahead)
    n_stale: int = 0
    #: CP objects dropped as the ego itself
    n_ego_dropped: int = 0
    #: the RSUs whose messages were used
    rsus_used: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.states)

    @property
    def source_names(self) -> list[str]:
        return [SOURCES[s] for s in self.source.tolist()]


def _associate(ax: np.ndarray, ay: np.ndarray, ac: np.ndarray, bx: np.ndarray, by: np.ndarray, bc: np.ndarray,
               gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs (rows into a, rows into b) within the gate and coarse class, greedy nearest first."""
    if not len(ax) or not len(bx):
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    d2 = (bx[None, :] - ax[:, None]) ** 2 + (by[None, :] - ay[:, None]) ** 2
    ok = (d2 <= gate_m * gate_m) & ((ac[:, None] == bc[None, :]) | (ac[:, None] < 0) | (bc[None, :] < 0))
    r, c = ok.nonzero()
    if len(r) <= 1 or (np.bincount(r).max() == 1 and np.bincount(c).max() == 1):
        return r, c  # no contests: greedy takes every allowed pair
    order = np.argsort(d2[r, c], kind="stable")
    used_a: set[int] = set()
    used_b: set[int] = set()
    rows, cols = [], []
    for i, j in zip(r[order].tolist(), c[order].tolist()):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            rows.append(i)
            cols.append(j)
    return np.array(rows, dtype=np.intp), np.array(cols, dtype=np.intp)


def fuse(onboard: PerceivedFrame | np.ndarray, cp: Sequence[CpMessage], ego_xy: tuple[float, float], now: float,
         max_age_s: float = DEFAULT_MAX_AGE_S, *, origin_xy: tuple[float, float] = (0.0, 0.0),
         gate_m: float = DEFAULT_GATE_M, ego_gate_m: float | None = DEFAULT_EGO_GATE_M,
         onboard_var_m2: float = DEFAULT_ONBOARD_VAR_M2, predict: bool = True,
         cp_speed_sd_mps: float = DEFAULT_CP_SPEED_SD_MPS,
         max_future_s: float = DEFAULT_MAX_FUTURE_S) -> FusedObjects:
    """Late fusion of the CAV's onboard objects with the latest CP message of each RSU (module docstring).

    ``onboard``: a PerceivedFrame from :class:`OnboardPerception`, or (N, 9) state rows, in the frame
    whose map origin is ``origin_xy`` (m), at time ``now`` (s, the twin's clock, as ``CpMessage.t``);
    ``cp``: decoded messages (may be empty); ``ego_xy``: the ego's centre in the same frame;
    ``max_age_s``: CP messages perceived longer ago than this are ignored. ``ego_gate_m=None``
    keeps CP objects near the ego.
    """
    if isinstance(onboard, PerceivedFrame):
        S = onboard.state_matrix()
        ids = np.asarray(onboard.track_id, dtype=np.int64)
    else:
        S = np.array(onboard, dtype=np.float64).reshape(-1, 9)
        ids = np.full(len(S), -1, dtype=np.int64)
    n_on = len(S)
    var_x = np.full(n_on, max(float(onboard_var_m2), _MIN_VAR))
    var_y = var_x.copy()
    src = np.full(n_on, SOURCE_ONBOARD, dtype=np.int8)
    rsu = np.full(n_on, -1, dtype=np.int32)
    n_cp = n_stale = n_ego = 0
    used: list[int] = []
    ex, ey = float(ego_xy[0]), float(ego_xy[1])
    for msg in cp:
        age = now - msg.t
        if age > max_age_s or age < -max_future_s:
            n_stale += 1
            continue
        used.append(msg.rsu_id)
        if not len(msg):
            continue
        C = to_state_rows(msg, origin_xy)
        cvx = np.maximum(np.asarray(msg.var_x, dtype=np.float64), _MIN_VAR)
        cvy = np.maximum(np.asarray(msg.var_y, dtype=np.float64), _MIN_VAR)
        if predict and age > 0.0:
            c, s = np.cos(C[:, _YAW]), np.sin(C[:, _YAW])
            C[:, _X] += age * (C[:, _V_LON] * c - C[:, _V_LAT] * s)
            C[:, _Y] += age * (C[:, _V_LON] * s + C[:, _V_LAT] * c)
            grow = (cp_speed_sd_mps * age) ** 2
            cvx, cvy = cvx + grow, cvy + grow
        if ego_gate_m is not None:
            far = (C[:, _X] - ex) ** 2 + (C[:, _Y] - ey) ** 2 > ego_gate_m * ego_gate_m
            if not far.all():
                n_ego += int(len(far) - np.count_nonzero(far))
                C, cvx, cvy = C[far], cvx[far], cvy[far]
                oid = np.asarray(msg.object_id, dtype=np.int64)[far]
            else:
                oid = np.asarray(msg.object_id, dtype=np.int64)
        else:
            oid = np.asarray(msg.object_id, dtype=np.int64)
        n_cp += len(C)
        cc = COARSE_CLASS[C[:, _C].astype(np.intp)]
        sc = COARSE_CLASS[S[:, _C].astype(np.intp)]
        r, k = _associate(S[:, _X], S[:, _Y], sc, C[:, _X], C[:, _Y], cc, gate_m)
        if len(r):
            wa_x, wb_x = 1.0 / var_x[r], 1.0 / cvx[k]
            wa_y, wb_y = 1.0 / var_y[r], 1.0 / cvy[k]
            S[r, _X] = (S[r, _X] * wa_x + C[k, _X] * wb_x) / (wa_x + wb_x)
            S[r, _Y] = (S[r, _Y] * wa_y + C[k, _Y] * wb_y) / (wa_y + wb_y)
            var_x[r] = 1.0 / (wa_x + wb_x)
            var_y[r] = 1.0 / (wa_y + wb_y)
            was_onboard = src[r] == SOURCE_ONBOARD
            src[r[was_onboard]] = SOURCE_BOTH
            rsu[r[was_onboard]] = msg.rsu_id
        new = np.ones(len(C), dtype=bool)
        new[k] = False
        if new.any():
            S = np.concatenate([S, C[new]])
            var_x = np.concatenate([var_x, cvx[new]])
            var_y = np.concatenate([var_y, cvy[new]])
            src = np.concatenate([src, np.full(int(new.sum()), SOURCE_CP, dtype=np.int8)])
            rsu = np.concatenate([rsu, np.full(int(new.sum()), msg.rsu_id, dtype=np.int32)])
            ids = np.concatenate([ids, oid[new]])
    return FusedObjects(
        states=S, source=src, var_x=var_x, var_y=var_y, object_id=ids, rsu_id=rsu, n_onboard=n_on, n_cp=n_cp,
        n_matched=int(np.count_nonzero(src == SOURCE_BOTH)), n_cp_only=int(np.count_nonzero(src == SOURCE_CP)),
        n_stale=n_stale, n_ego_dropped=n_ego, rsus_used=used)
