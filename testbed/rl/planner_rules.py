"""Right of way for the conventional planner, read from the SUMO network (not hard-coded).

A junction's right of way is in its built network (``*.net.xml``): every link (a lane-to-lane
connection through the junction, or a pedestrian crossing) has an index, and the
junction's ``<request index=i response=... foes=...>`` row says which links link *i* must
yield to (``response``: bit *j*, counted from the right, is 1 when *i* yields to *j*) and
which ones it conflicts with (``foes``). Each connection also has a state: ``M`` (major,
yields to nobody), ``m`` (minor, yields), ``=`` (equal), ``s`` (stop sign: stop, then yield),
``w`` (all-way stop), ``o`` / ``O`` (a signal's link, its phase unknown here). Crossings
(``:J_c*`` lanes, entered from a walking area) have priority over every vehicle link whose
response row has their bit.

``JunctionRules.for_route(route)`` reads all that once per network with sumolib and puts it
in the RSU frame, and ``JunctionRules.link_of(route)`` finds the ego's own link from the
route's lanes (approach lane, internal lanes, exit lane). Nothing assumes a traffic side:
the same code reads a ``--lefthand`` network (``lefthand`` says which one it got), where the
paper's right turn is the one that crosses oncoming traffic and so yields to it.

``conflicts(link, route, ...)`` turns the rows into geometry the planner can check objects
against: for every link the ego yields to, the arc-length interval of the ego's route and the
interval of the foe's path (approach lane + internal lanes, or the crossing's axis) where the
two bodies would overlap. ``match_lanes`` maps objects to lanes by position and heading
(the nearest lane whose direction agrees), so the planner knows which object is on which
priority movement.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from testbed.rl.lanes import internal_lanes, resample_polyline

__all__ = ["JunctionRules", "Link", "Conflict", "RulesError", "LINK_STATES", "STOP_STATES"]

#: SUMO link states (sumo.dlr.de "Networks/SUMO Road Networks", "Connections": state)
LINK_STATES = {"M": "major", "m": "minor", "=": "equal", "s": "stop", "w": "all-way stop", "Z": "zipper",
               "o": "signal off/unknown", "O": "signal off, major", "g": "green minor", "G": "green major",
               "r": "red", "y": "yellow", "u": "red-yellow"}
#: states that require a full stop at the stop line before the ego may go
STOP_STATES = frozenset({"s", "w"})
#: resampling step of the link paths, metres
_STEP_M = 0.5


class RulesError(ValueError):
    """The network does not have what the rules need (the message names the junction, lane or link)."""


@dataclass(frozen=True, eq=False)
class Link:
    """One link of a junction: a vehicle connection through it or a pedestrian crossing.

    ``path`` (K, 2) in the RSU frame: for a vehicle link the approach lane, then the internal
    lane(s) up to the exit lane; for a crossing its axis from one kerb to the other.
    ``entry_s_m`` is the arc length on ``path`` where the junction starts (the end of the
    approach lane, i.e. the stop line; 0 for a crossing), ``half_width_m`` half the lane's
    (or crossing's) width.
    """

    index: int
    kind: str  # "vehicle" or "crossing"
    state: str
    direction: str
    from_lane: str
    via_lanes: tuple[str, ...]
    to_lane: str
    path: np.ndarray = field(repr=False)
    s_m: np.ndarray = field(repr=False)
    entry_s_m: float
    half_width_m: float

    @property
    def lanes(self) -> tuple[str, ...]:
        """The lanes an object on this link can be on (approach + internal; the crossing itself)."""
        return ((self.from_lane,) if self.from_lane else ()) + self.via_lanes

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def project(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(arc length, signed lateral offset, tangent heading) of points on this link's path
        (the end segments extended)."""
        return _project(self.path, self.s_m, np.asarray(x, dtype=float), np.asarray(y, dtype=float))


@dataclass(frozen=True)
class Conflict:
    """Where the ego's route and a link it yields to overlap.

    ``ego_s_m``: arc-length interval on the ego's route (its centreline points whose body,
    ``ego_half_width_m`` each side, meets the foe's); ``foe_u_m``: the interval on the foe's
    path (for a crossing, along its axis); ``link``: the foe link.
    """

    link: Link
    ego_s_m: tuple[float, float]
    foe_u_m: tuple[float, float]


def _project(line: np.ndarray, s: np.ndarray, px: np.ndarray, py: np.ndarray):
    """Nearest point on a polyline (end segments extended): (s, signed lateral, heading) per point."""
    shape = np.broadcast(px, py).shape
    p = np.column_stack([np.broadcast_to(px, shape).ravel(), np.broadcast_to(py, shape).ravel()])
    a = line[:-1]
    d = line[1:] - a
    seg2 = np.maximum((d * d).sum(axis=1), 1e-12)
    rel = p[:, None, :] - a[None, :, :]
    t = (rel[..., 0] * d[:, 0] + rel[..., 1] * d[:, 1]) / seg2
    lo = np.zeros(len(a))
    hi = np.ones(len(a))
    lo[0], hi[-1] = -np.inf, np.inf
    tc = np.clip(t, lo, hi)
    qx = rel[..., 0] - tc * d[:, 0]
    qy = rel[..., 1] - tc * d[:, 1]
    j = np.argmin(qx * qx + qy * qy, axis=1)
    rows = np.arange(len(p))
    seg = np.sqrt(seg2)
    s_out = s[j] + tc[rows, j] * seg[j]
    side = d[j, 0] * rel[rows, j, 1] - d[j, 1] * rel[rows, j, 0]
    lat = np.where(side < 0.0, -1.0, 1.0) * np.hypot(qx[rows, j], qy[rows, j])
    heading = np.arctan2(d[j, 1], d[j, 0])
    return s_out.reshape(shape), lat.reshape(shape), heading.reshape(shape)


class JunctionRules:
    """The right of way of one junction of a SUMO network, in the RSU frame (see the module docstring).

    ``links[i]`` is link *i*; ``response[i, j]`` is True when link *i* yields to link *j*,
    ``foes[i, j]`` when they conflict at all.
    """

    def __init__(self, net_path: str | Path, rsu_xy: tuple[float, float] = (0.0, 0.0),
                 junction_id: str | None = None) -> None:
        import sumolib

        self.net_path = Path(net_path)
        self.rsu_xy = (float(rsu_xy[0]), float(rsu_xy[1]))
        net = sumolib.net.readNet(str(net_path), withInternal=True, withPedestrianConnections=True)
        self._net = net
        root = ET.parse(net_path).getroot()
        self.lefthand = root.get("lefthand", "false").lower() == "true"
        if junction_id is None:  # the junction with the most normal incoming edges (the intersection)
            nodes = [n for n in net.getNodes() if n.getType() not in ("dead_end", "internal")]
            if not nodes:
                raise RulesError(f"{net_path}: no junction")
            junction_id = max(nodes, key=lambda n: sum(e.getFunction() in ("", "normal")
                                                       for e in n.getIncoming())).getID()
        node = net.getNode(junction_id)
        self.junction_id = junction_id
        self.junction_type = node.getType()
        rows = {}
        for j in root.iter("junction"):
            if j.get("id") == junction_id:
                for r in j.iter("request"):
                    rows[int(r.get("index"))] = (r.get("response"), r.get("foes"))
        n = len(rows)
        if n == 0 or sorted(rows) != list(range(n)):
            raise RulesError(f"{net_path}: junction {junction_id!r} has no complete request rows "
                             f"(found {sorted(rows)})")
        self.response = np.zeros((n, n), dtype=bool)
        self.foes = np.zeros((n, n), dtype=bool)
        for i, (resp, foes) in rows.items():
            if len(resp) != n or len(foes) != n:
                raise RulesError(f"{net_path}: junction {junction_id!r} request {i}: rows of {len(resp)} / "
                                 f"{len(foes)} bits, expected {n}")
            self.response[i] = [c == "1" for c in reversed(resp)]
            self.foes[i] = [c == "1" for c in reversed(foes)]
        links: dict[int, Link] = {}
        for edge in node.getIncoming():
            for lane in edge.getLanes():
                for conn in lane.getOutgoing():
                    idx = node.getLinkIndex(conn)
                    if idx < 0 or idx in links:
                        continue
                    link = self._link_of(net, conn, idx)
                    if link is not None:
                        links[idx] = link
        missing = sorted(set(range(n)) - set(links))
        if missing:
            raise RulesError(f"{net_path}: junction {junction_id!r}: no connection found for link(s) {missing}")
        self.links = [links[i] for i in range(n)]
        self._build_lane_index(net)

    # -- reading -------------------------------------------------------------------------------

    def _shape(self, lane) -> np.ndarray:
        return np.asarray(lane.getShape(), dtype=float)[:, :2] - np.asarray(self.rsu_xy)

    def _link_of(self, net, conn, idx: int) -> Link | None:
        to_lane = conn.getToLane()
        from_lane = conn.getFromLane()
        if to_lane.getEdge().getFunction() == "crossing":
            shape = self._shape(to_lane)
            path, s = resample_polyline(shape, _STEP_M)
            return Link(idx, "crossing", conn.getState(), conn.getDirection(), "", (to_lane.getID(),), "",
                        path, s, 0.0, 0.5 * float(to_lane.getWidth()))
        if from_lane.getEdge().getFunction() not in ("", "normal"):
            return None
        chain = internal_lanes(net, conn)
        approach = self._shape(from_lane)
        parts = [approach] + [self._shape(lane) for lane in chain]
        path, s = resample_polyline(np.concatenate(parts), _STEP_M)
        entry, _, _ = _project(path, s, approach[-1:, 0], approach[-1:, 1])
        return Link(idx, "vehicle", conn.getState(), conn.getDirection(), from_lane.getID(),
                    tuple(lane.getID() for lane in chain), to_lane.getID(), path, s, float(entry[0]),
                    0.5 * float(from_lane.getWidth()))

    def _build_lane_index(self, net) -> None:
        """Segments of every vehicle lane (normal and internal; no sidewalks, crossings, walking areas)."""
        a_list, d_list, lane_of, self.lane_ids, half = [], [], [], [], []
        for edge in net.getEdges():
            if edge.getFunction() not in ("", "normal", "internal"):
                continue
            for lane in edge.getLanes():
                if not (lane.allows("passenger") or lane.allows("bicycle") or lane.allows("motorcycle")):
                    continue
                shape = self._shape(lane)
                if len(shape) < 2:
                    continue
                k = len(self.lane_ids)
                self.lane_ids.append(lane.getID())
                half.append(0.5 * float(lane.getWidth()))
                a_list.append(shape[:-1])
                d_list.append(np.diff(shape, axis=0))
                lane_of.append(np.full(len(shape) - 1, k))
        a, d = np.concatenate(a_list), np.concatenate(d_list)
        ok = (d * d).sum(axis=1) > 1e-12
        self._seg_a, self._seg_d, self._seg_lane = a[ok], d[ok], np.concatenate(lane_of)[ok]
        self._seg_heading = np.arctan2(self._seg_d[:, 1], self._seg_d[:, 0])
        self._lane_half = np.asarray(half)
        self._lane_index = {lid: k for k, lid in enumerate(self.lane_ids)}

    # -- finding ---------------------------------------------------------------------------------

    @classmethod
    def for_route(cls, route) -> JunctionRules | None:
        """The rules of the network ``route`` (a ``testbed.rl.lanes.Route``) was made from, or None.

        Routes come from ``LaneMap.for_intersection`` (one per intersection and process): the
        lane map that holds this very route object (or an equal one: the same lanes and
        centreline) gives the network path and the RSU position."""
        from testbed.rl.lanes import LaneMap

        for name in _profile_names():
            try:
                lane_map = LaneMap.for_intersection(name)
            except Exception:  # noqa: BLE001 - a profile that does not build is no candidate
                continue
            for r in lane_map.all_routes:
                if r is route or (list(r.lanes) == list(route.lanes) and r.centreline.shape == route.centreline.shape
                                  and np.allclose(r.centreline, route.centreline, atol=1e-6)):
                    return cls.cached(lane_map.net_path, lane_map.rsu_xy)
        return None

    @classmethod
    def cached(cls, net_path: str | Path, rsu_xy: tuple[float, float]) -> JunctionRules:
        """One ``JunctionRules`` per (network file, RSU position) and process."""
        return _rules_cached(str(net_path), float(rsu_xy[0]), float(rsu_xy[1]))

    def link_of(self, route) -> Link | None:
        """The ego's link: the vehicle link whose approach lane, internal lanes and exit lane the
        route follows (None when the route does not pass this junction)."""
        lanes = list(route.lanes)
        for link in self.links:
            if link.kind != "vehicle" or link.from_lane not in lanes:
                continue
            k = lanes.index(link.from_lane)
            if tuple(lanes[k + 1:k + 1 + len(link.via_lanes)]) == link.via_lanes and link.to_lane in lanes[k + 1:]:
                return link
        return None

    def yields_to(self, index: int) -> list[int]:
        """Links that link ``index`` must give way to (its response row)."""
        return [int(j) for j in np.flatnonzero(self.response[index])]

    # -- objects ---------------------------------------------------------------------------------

    def match_lanes(self, x, y, yaw, heading_tolerance_rad: float, margin_m: float,
                    tie_m: float) -> list[set[str]]:
        """Per object, the lanes it is on: the nearest vehicle lane whose direction at the nearest
        point is within ``heading_tolerance_rad`` of ``yaw`` and whose centreline is within half
        its width + ``margin_m``, plus every such lane within ``tie_m`` of that distance (where
        lanes split at a junction's entry they coincide). Empty when no lane agrees."""
        x, y, yaw = (np.asarray(v, dtype=float).reshape(-1) for v in (x, y, yaw))
        if len(x) == 0:
            return []
        a, d = self._seg_a, self._seg_d
        l2 = (d * d).sum(axis=1)
        rx = x[:, None] - a[None, :, 0]
        ry = y[:, None] - a[None, :, 1]
        t = np.clip((rx * d[:, 0] + ry * d[:, 1]) / l2, 0.0, 1.0)
        dist = np.hypot(rx - t * d[:, 0], ry - t * d[:, 1])
        agree = np.cos(yaw[:, None] - self._seg_heading[None, :]) >= math.cos(heading_tolerance_rad)
        ok = agree & (dist <= self._lane_half[self._seg_lane][None, :] + margin_m)
        dist = np.where(ok, dist, np.inf)
        out: list[set[str]] = []
        for i in range(len(x)):
            best = dist[i].min()
            if not np.isfinite(best):
                out.append(set())
                continue
            segs = np.flatnonzero(dist[i] <= best + tie_m)
            out.append({self.lane_ids[k] for k in set(self._seg_lane[segs].tolist())})
        return out

    def conflicts(self, link: Link, route, ego_half_width_m: float, foe_half_width_m: float) -> list[Conflict]:
        """The conflict areas of every link ``link`` yields to, on ``route`` (the ego's route on ``link``).

        Vehicle foes: the points of the ego's route and of the foe's path *inside the junction*
        closer than ``ego_half_width_m + foe_half_width_m``. Crossings: the ego's route points
        whose body meets the crossing's strip (half its width + ``ego_half_width_m``), and the
        part of the crossing's axis they span, widened by ``ego_half_width_m``."""
        s_entry, _ = route.project(*link.path[np.searchsorted(link.s_m, link.entry_s_m)])
        pts, s_r = route.centreline, route.s_m
        inside = s_r >= s_entry - ego_half_width_m
        out: list[Conflict] = []
        for j in self.yields_to(link.index):
            foe = self.links[j]
            if foe.kind == "crossing":
                a, b = foe.path[0], foe.path[-1]
                axis = (b - a) / max(np.hypot(*(b - a)), 1e-9)
                rel = pts - a
                u = rel @ axis
                v = rel @ np.array([-axis[1], axis[0]])
                hit = inside & (np.abs(v) <= foe.half_width_m + ego_half_width_m) \
                    & (u >= -ego_half_width_m) & (u <= foe.length_m + ego_half_width_m)
                if not hit.any():
                    continue
                out.append(Conflict(foe, (float(s_r[hit].min()), float(s_r[hit].max())),
                                    (float(u[hit].min() - ego_half_width_m), float(u[hit].max() + ego_half_width_m))))
                continue
            fin = foe.s_m >= foe.entry_s_m - 1e-9
            fp, fs = foe.path[fin], foe.s_m[fin]
            dist = np.hypot(pts[:, None, 0] - fp[None, :, 0], pts[:, None, 1] - fp[None, :, 1])
            close = (dist <= ego_half_width_m + foe_half_width_m) & inside[:, None]
            if not close.any():
                continue
            ri, fi = np.nonzero(close)
            out.append(Conflict(foe, (float(s_r[ri].min()), float(s_r[ri].max())),
                                (float(fs[fi].min()), float(fs[fi].max()))))
        return out


@cache
def _rules_cached(net_path: str, rx: float, ry: float) -> JunctionRules:
    return JunctionRules(net_path, (rx, ry))


def _profile_names() -> Sequence[str]:
    """Twin profiles to look a route up in: the two paper intersections first, then the others."""
    from testbed.config import list_profile_files

    names = ["intersection-1", "intersection-2"]
    try:
        names += sorted({p.stem for p in list_profile_files("twin")} - set(names))
    except Exception:  # noqa: BLE001 - the two paper intersections still work
        pass
    return names
