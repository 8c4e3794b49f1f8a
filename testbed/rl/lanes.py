"""Lane geometry of an intersection in the RSU frame: lane offsets for the reward, routes for the planners.

``LaneMap.for_intersection(n)`` reads the built SUMO network with sumolib (junction-internal
lanes included) once per process and shifts every coordinate into the RSU frame (network
coordinates minus the RSU position of the twin profile). It answers two questions:

- ``lateral_offset(x, y, yaw)``: the paper's deviation ``Delta`` of ``r_dev = 1 - 2 Delta / w``:
  the distance (m, >= 0) to the nearest centreline of a vehicle lane (passenger cars allowed,
  junction-internal lanes included) whose direction at the nearest point is within
  ``DIRECTION_TOLERANCE_RAD`` (60 deg) of ``yaw``. Only such lanes within ``aligned_radius_m``
  (default two lane widths) count: where none runs that way that close (a car standing
  across a straight road, whose nearest "aligned" lane would be the crossing road tens of
  metres away), it falls back to the nearest lane of any direction. A car driving the
  wrong way on a two-way road thus gets the distance to the lane of its direction (one lane
  width), as it should. The value
  is geometric only: it is defined everywhere, inside or outside the RSU's sensor range,
  and is never NaN; clipping or masking by range is the caller's business.
- ``movement_offset(x, y, direction, track)``: the same Delta measured against each recorded
  track's own movement (the route of its approach), the reference of the datasets and of the
  closed-loop evaluation (see its docstring for why);
- ``route(direction, approach)``: a ``Route`` through the junction for one movement, with the
  SUMO edges to give a vehicle and a densely resampled centreline from the start of the
  approach lane, through the junction-internal lane(s), to the end of the exit lane.

Default routes (the paper's two right-turn routes, ``default_route(n)``):

- intersection 1: S2C -> C2E, the south approach's right turn, which passes the car parked
  on C2E 12.5-17 m past the junction (the paper's field-test route #1);
- intersection 2: E2C -> C2N, the right turn from the main road (W-E) into the minor road
  in the north-east corner, the corner where the RSU stands (14, 14): the main-road right
  turn the RSU sees best, as route #1 passes its RSU. It turns by about -75 deg (the junction
  is skewed).

When a movement has several lane connections (the main road of intersection 2 goes straight
on two lanes), the route takes the right-most lane that makes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from testbed.errors import UserError
from testbed.twin.frame import wrap_angle
from testbed.twin.network import centre_node
from testbed.twin.traffic import MOVEMENTS, SUMO_DIR_TO_MOVEMENT, load_twin_profile
from testbed.twin.world import intersection_geometry, intersection_info, resolve_intersection

__all__ = ["LaneMap", "Route", "RouteError", "default_route", "resolve_route", "DIRECTION_TOLERANCE_RAD",
           "RESAMPLE_STEP_M", "DEFAULT_ROUTES"]

#: a lane counts for ``lateral_offset`` when its direction is within this of the object's yaw
DIRECTION_TOLERANCE_RAD = math.radians(60.0)
#: spacing of a route's resampled centreline, metres
RESAMPLE_STEP_M = 0.5
#: points per chunk in ``lateral_offset`` (chunk x segments floats stay in cache; fastest here)
_CHUNK_POINTS = 1024
#: the paper's right-turn routes: intersection number -> (direction, approach edge)
DEFAULT_ROUTES: dict[int, tuple[str, str]] = {1: ("right", "S2C"), 2: ("right", "E2C")}


class RouteError(UserError):
    """A route was asked for a movement or approach the intersection does not have."""


def resample_polyline(points: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(line, s)``: an (n, 2) polyline (repeated points allowed) resampled evenly every ~``step_m``,
    with the arc length of every point."""
    pts = np.asarray(points, dtype=float)
    pts = pts[np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]]
    cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    s = np.linspace(0.0, cum[-1], max(2, int(math.ceil(cum[-1] / step_m)) + 1))
    return np.column_stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])]), s


def internal_lanes(net, conn) -> list:
    """The internal lanes a sumolib connection drives through the junction, in order (its ``via`` chain)."""
    to_lane, via, chain = conn.getToLane(), conn.getViaLaneID(), []
    for _ in range(16):  # an internal chain has a few lanes at most
        if not via:
            break
        internal = net.getLane(via)
        chain.append(internal)
        nxt = [c for c in internal.getOutgoing() if c.getToLane() == to_lane]
        via = nxt[0].getViaLaneID() if nxt else ""
    return chain


@dataclass(eq=False)
class Route:
    """One movement through the junction, in the RSU frame.

    ``centreline`` (K, 2) is resampled every ~``RESAMPLE_STEP_M`` along the lane centrelines;
    ``s_m`` (K,) is the arc length at each point and ``heading`` (K,) the tangent's yaw.
    ``edges`` is what a SUMO vehicle is given (normal edges only: SUMO adds the internal
    ones), ``lanes`` the lane ids the centreline follows (internal ones included).
    """

    name: str
    approach: str
    exit: str
    direction: str
    edges: list[str]
    lanes: list[str]
    centreline: np.ndarray
    speed_limit_mps: float
    s_m: np.ndarray = field(repr=False)
    heading: np.ndarray = field(repr=False)

    @classmethod
    def from_polyline(cls, name: str, approach: str, exit: str, direction: str, lanes: list[str],
                      points: np.ndarray, speed_limit_mps: float, step_m: float = RESAMPLE_STEP_M) -> Route:
        """Resample ``points`` (an (n, 2) polyline, duplicates allowed) every ~``step_m``."""
        line, s = resample_polyline(points, step_m)
        d = np.gradient(line, axis=0)
        return cls(name, approach, exit, direction, [approach, exit], list(lanes), line, float(speed_limit_mps),
                   s, np.arctan2(d[:, 1], d[:, 0]))

    @property
    def key(self) -> str:
        """``S2C-right``: approach and movement, the name ``--route`` takes and a bundle's manifest records
        (``name`` adds the exit edge; one approach has one exit per movement, so the key is unique)."""
        return f"{self.approach}-{self.direction}"

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    @property
    def heading_change_rad(self) -> float:
        """Signed heading change from start to end (negative = a right turn)."""
        return float(wrap_angle(self.heading[-1] - self.heading[0]))

    def curvature(self, window_m: float = 2.0) -> np.ndarray:
        """Signed curvature (1/m, left positive) at each point, heading change over +-``window_m``."""
        n = len(self.s_m)
        h = max(1, int(round(window_m / max(self.s_m[1] - self.s_m[0], 1e-9))))
        i0 = np.clip(np.arange(n) - h, 0, n - 1)
        i1 = np.clip(np.arange(n) + h, 0, n - 1)
        dpsi = wrap_angle(self.heading[i1] - self.heading[i0])
        return dpsi / np.maximum(self.s_m[i1] - self.s_m[i0], 1e-9)

    def project(self, x, y, near_s_m: float | None = None, window_m: float = 15.0):
        """``(s_m, lateral_m)`` of point(s): arc length of the nearest centreline point and the
        signed distance to it (left of the direction of travel positive).

        Before the start and past the end the first / last segment is extended, so ``s`` runs
        negative or beyond ``length_m`` and ``lateral`` is measured from the extended tangent.
        ``near_s_m`` restricts the search to segments within ``window_m`` of that arc length
        (a tracker's hint: the nearest point of a route that comes back on itself).
        Floats give floats, arrays give arrays of their shape.
        """
        scalar = np.ndim(x) == 0 and np.ndim(y) == 0
        px = np.asarray(x, dtype=float)
        py = np.asarray(y, dtype=float)
        shape = np.broadcast(px, py).shape
        p = np.column_stack([np.broadcast_to(px, shape).ravel(), np.broadcast_to(py, shape).ravel()])
        line, s = self.centreline, self.s_m
        lo, hi = 0, len(s) - 1
        if near_s_m is not None:
            lo = max(0, int(np.searchsorted(s, near_s_m - window_m)) - 1)
            hi = min(len(s) - 1, int(np.searchsorted(s, near_s_m + window_m)) + 1)
        a = line[lo:hi]
        d = line[lo + 1:hi + 1] - a
        seg_len = np.hypot(d[:, 0], d[:, 1])
        rel = p[:, None, :] - a[None, :, :]
        t = (rel[..., 0] * d[:, 0] + rel[..., 1] * d[:, 1]) / (seg_len * seg_len)
        t_lo = np.zeros(len(a))
        t_hi = np.ones(len(a))
        if lo == 0:
            t_lo[0] = -np.inf  # extend the first segment backwards
        if hi == len(s) - 1:
            t_hi[-1] = np.inf  # and the last one forwards
        tc = np.clip(t, t_lo, t_hi)
        qx = rel[..., 0] - tc * d[:, 0]
        qy = rel[..., 1] - tc * d[:, 1]
        j = np.argmin(qx * qx + qy * qy, axis=1)
        rows = np.arange(len(p))
        s_out = s[lo + j] + tc[rows, j] * seg_len[j]
        # the distance to the nearest point, signed by the side (not the distance to the segment's line,
        # which is smaller for a point past a segment's clamped end)
        side = d[j, 0] * rel[rows, j, 1] - d[j, 1] * rel[rows, j, 0]
        cross = np.where(side < 0.0, -1.0, 1.0) * np.hypot(qx[rows, j], qy[rows, j])
        if scalar:
            return float(s_out[0]), float(cross[0])
        return s_out.reshape(shape), cross.reshape(shape)

    def offset(self, x, y) -> np.ndarray:
        """|lateral| (m) of many points from this route's centreline (``project`` in chunks, so a
        dataset's points never build one huge array); a float64 array of the inputs' broadcast shape."""
        px, py = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        shape = px.shape
        px, py = px.ravel(), py.ravel()
        out = np.empty(len(px))
        for i0 in range(0, len(px), _CHUNK_POINTS):
            sl = slice(i0, i0 + _CHUNK_POINTS)
            out[sl] = np.abs(self.project(px[sl], py[sl])[1])
        return out.reshape(shape)

    def point_at(self, s_m):
        """``(x, y, heading)`` at arc length(s) ``s_m``; beyond either end, along the end tangent."""
        s = np.asarray(s_m, dtype=float)
        line, ss, hd = self.centreline, self.s_m, self.heading
        x = np.interp(s, ss, line[:, 0])
        y = np.interp(s, ss, line[:, 1])
        # unwrap so interpolation never runs the long way round +-pi
        heading = wrap_angle(np.interp(s, ss, np.unwrap(hd)))
        before, after = s < 0.0, s > ss[-1]
        x = np.where(before, line[0, 0] + s * math.cos(hd[0]), x)
        y = np.where(before, line[0, 1] + s * math.sin(hd[0]), y)
        x = np.where(after, line[-1, 0] + (s - ss[-1]) * math.cos(hd[-1]), x)
        y = np.where(after, line[-1, 1] + (s - ss[-1]) * math.sin(hd[-1]), y)
        if np.ndim(s_m) == 0:
            return float(x), float(y), float(heading)
        return x, y, heading


class LaneMap:
    """Vehicle lanes and routes of one intersection, RSU frame (see the module docstring)."""

    def __init__(self, net_path: str | Path, rsu_xy: tuple[float, float], lane_width_m: float,
                 name: str = "", intersection_number: int | None = None,
                 aligned_radius_m: float | None = None) -> None:
        """``aligned_radius_m``: how far ``lateral_offset`` looks for a lane of the object's
        direction before it falls back to any direction (default ``2 * lane_width_m``;
        ``math.inf`` for no limit)."""
        import sumolib

        self.name = name or Path(net_path).stem
        self.number = intersection_number
        self.net_path = Path(net_path)
        self.rsu_xy = (float(rsu_xy[0]), float(rsu_xy[1]))
        self.lane_width_m = float(lane_width_m)
        self.aligned_radius_m = 2.0 * self.lane_width_m if aligned_radius_m is None else float(aligned_radius_m)
        net = sumolib.net.readNet(str(net_path), withInternal=True, withPedestrianConnections=False)
        self._net = net
        self._build_segments(net)
        self._routes = self._build_routes(net)

    @classmethod
    def for_intersection(cls, intersection: int | str) -> LaneMap:
        """The lane map of ``1`` / ``"intersection-2"`` / a profile path (one per process)."""
        return _lane_map_cached(resolve_intersection(intersection))

    # -- geometry -------------------------------------------------------------------------------

    def _shape(self, lane) -> np.ndarray:
        return np.asarray(lane.getShape(), dtype=float) - np.asarray(self.rsu_xy)

    def _build_segments(self, net) -> None:
        starts, ends, lane_ids = [], [], []
        self.vehicle_lanes: list[str] = []
        for edge in net.getEdges():
            if edge.getFunction() not in ("", "normal", "internal"):
                continue
            for lane in edge.getLanes():
                if not lane.allows("passenger"):
                    continue
                shape = self._shape(lane)
                if len(shape) < 2:
                    continue
                k = len(self.vehicle_lanes)
                self.vehicle_lanes.append(lane.getID())
                starts.append(shape[:-1])
                ends.append(shape[1:])
                lane_ids.append(np.full(len(shape) - 1, k))
        a = np.concatenate(starts)
        d = np.concatenate(ends) - a
        length2 = (d * d).sum(axis=1)
        ok = length2 > 1e-12
        self._seg_a = a[ok]
        self._seg_d = d[ok]
        self._seg_len2 = length2[ok]
        self._seg_heading = np.arctan2(self._seg_d[:, 1], self._seg_d[:, 0])
        self._seg_lane = np.concatenate(lane_ids)[ok]

    def nearest_lane(self, x, y, yaw) -> tuple[np.ndarray, np.ndarray]:
        """``(offset_m, lane_index)`` per point: the direction-filtered nearest vehicle lane
        (index into ``vehicle_lanes``) and the distance to its centreline."""
        x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, yaw)))
        shape = x.shape
        x, y, yaw = x.ravel(), y.ravel(), yaw.ravel()
        off = np.empty(len(x))
        idx = np.empty(len(x), dtype=np.int64)
        a, d, l2 = self._seg_a, self._seg_d, self._seg_len2
        hc, hs = np.cos(self._seg_heading), np.sin(self._seg_heading)
        cos_tol = math.cos(DIRECTION_TOLERANCE_RAD)
        r2 = self.aligned_radius_m ** 2
        for i0 in range(0, len(x), _CHUNK_POINTS):
            sl = slice(i0, i0 + _CHUNK_POINTS)
            rx = x[sl, None] - a[None, :, 0]
            ry = y[sl, None] - a[None, :, 1]
            t = np.clip((rx * d[:, 0] + ry * d[:, 1]) / l2, 0.0, 1.0)
            qx = rx - t * d[:, 0]
            qy = ry - t * d[:, 1]
            dist2 = qx * qx + qy * qy
            # |yaw - heading| <= tolerance  <=>  cos(yaw - heading) >= cos(tolerance)
            aligned = np.add(np.multiply.outer(np.cos(yaw[sl]), hc), np.multiply.outer(np.sin(yaw[sl]), hs)) >= cos_tol
            filtered = np.where(aligned & (dist2 <= r2), dist2, np.inf)
            j = np.argmin(filtered, axis=1)
            rows = np.arange(len(j))
            none = ~np.isfinite(filtered[rows, j])
            if none.any():
                j[none] = np.argmin(dist2[none], axis=1)
            off[sl] = np.sqrt(dist2[rows, j])
            idx[sl] = self._seg_lane[j]
        return off.reshape(shape), idx.reshape(shape)

    def lateral_offset(self, x, y, yaw) -> np.ndarray:
        """|Delta| (m): distance to the nearest vehicle-lane centreline running within 60 deg of ``yaw``
        (within ``aligned_radius_m``; else the nearest lane of any direction).

        Inputs broadcast (floats or arrays); the result is a float64 array of their shape.
        """
        return self.nearest_lane(x, y, yaw)[0]

    def movement_offset(self, x, y, direction: str, track) -> tuple[np.ndarray, np.ndarray, list[Route]]:
        """Delta for r_dev against each track's own movement: ``(|Delta| (m) per point, route index
        per point, the candidate routes)``.

        Every point of a track (``track``: an integer id per point) is measured against the one
        route of ``direction`` (``routes(direction)``: one per approach) that the whole track fits
        best (least mean squared offset over its points): the centreline from its approach lane
        through the junction-internal lane(s) to its exit lane. That is what the paper's "lane
        centreline" means for a turn, and it is the reference the closed-loop evaluation measures
        (``testbed.rl.env.PassMeter``: ``route.project`` of the ego's route), so training and
        evaluation score lane keeping against one reference. The nearest lane of any movement
        (``lateral_offset``) would instead reward a turning car for lying on a crossing lane."""
        candidates = self.routes(direction)
        if not candidates:
            raise RouteError(f"{self.name}: no {direction} route")
        px, py = (np.asarray(v, dtype=float).ravel() for v in (x, y))
        tr = np.asarray(track).ravel()
        if not (len(px) == len(py) == len(tr)):
            raise ValueError(f"x, y and track must have one value per point, got {len(px)}, {len(py)}, {len(tr)}")
        if len(px) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), candidates
        off = np.stack([r.offset(px, py) for r in candidates])  # (R, N)
        _, inv = np.unique(tr, return_inverse=True)
        inv = inv.reshape(-1)
        n_tracks = int(inv.max()) + 1
        counts = np.bincount(inv, minlength=n_tracks)
        score = np.stack([np.bincount(inv, weights=o * o, minlength=n_tracks) for o in off]) / counts
        choice = np.argmin(score, axis=0)[inv]  # ties: the first route by approach id
        return off[choice, np.arange(len(px))], choice.astype(np.int64), candidates

    # -- routes ---------------------------------------------------------------------------------

    def _build_routes(self, net) -> list[Route]:
        centre = centre_node(net)
        routes = []
        for e_in in sorted((e for e in centre.getIncoming() if e.getFunction() in ("", "normal")),
                           key=lambda e: e.getID()):
            by_exit: dict[str, list] = {}
            for lane in e_in.getLanes():
                if not lane.allows("passenger"):
                    continue
                for conn in lane.getOutgoing():
                    by_exit.setdefault(conn.getTo().getID(), []).append(conn)
            for exit_id in sorted(by_exit):
                conns = by_exit[exit_id]
                names = {SUMO_DIR_TO_MOVEMENT[c.getDirection()] for c in conns
                         if c.getDirection() in SUMO_DIR_TO_MOVEMENT}
                if len(names) != 1:  # the same rule as testbed.twin.traffic.read_layout (no U-turns)
                    continue
                direction = names.pop()
                conn = min(conns, key=lambda c: c.getFromLane().getIndex())
                routes.append(self._route_of(net, e_in.getID(), exit_id, direction, conn))
        return routes

    def _route_of(self, net, approach: str, exit_id: str, direction: str, conn) -> Route:
        to_lane = conn.getToLane()
        lanes = [conn.getFromLane(), *internal_lanes(net, conn), to_lane]
        points = np.concatenate([self._shape(lane) for lane in lanes])
        speed = min(lanes[0].getSpeed(), to_lane.getSpeed())
        return Route.from_polyline(f"{approach}-{direction}-{exit_id}", approach, exit_id, direction,
                                   [lane.getID() for lane in lanes], points, speed)

    @property
    def all_routes(self) -> list[Route]:
        return list(self._routes)

    def routes(self, direction: str) -> list[Route]:
        """Every route of one movement (``straight`` / ``left`` / ``right``), by approach edge."""
        if direction not in MOVEMENTS:
            raise RouteError(f"direction {direction!r} is not allowed; allowed: {', '.join(MOVEMENTS)}")
        return [r for r in self._routes if r.direction == direction]

    def route(self, intersection_direction: str, approach: str | None = None) -> Route:
        """The route of a movement from ``approach`` (an incoming edge id).

        Without ``approach``: the approach of this intersection's default route when it has
        that movement, else the first approach (by edge id) that does.
        """
        candidates = self.routes(intersection_direction)
        if approach is None:
            preferred = DEFAULT_ROUTES.get(self.number, (None, None))[1]
            chosen = [r for r in candidates if r.approach == preferred] or candidates
            if not chosen:
                raise RouteError(f"{self.name}: no {intersection_direction} route")
            return chosen[0]
        for r in candidates:
            if r.approach == approach:
                return r
        allowed = ", ".join(r.approach for r in candidates) or "none"
        raise RouteError(f"{self.name}: no {intersection_direction} route from approach {approach!r}; "
                         f"allowed: {allowed}")

    @property
    def route_keys(self) -> list[str]:
        """Every route's ``key`` (``S2C-right``, ...), in approach order: what ``--route`` allows."""
        return [r.key for r in sorted(self._routes, key=lambda r: (r.approach, MOVEMENTS.index(r.direction)))]

    def route_named(self, name: str) -> Route:
        """The route ``name`` names: its key (``S2C-right``: approach and movement) or its full name
        (``S2C-right-C2E``). Anything else is a ``RouteError`` listing every key this twin has, so a
        bad ``--route`` is refused, with the valid ones, before any world starts."""
        text = str(name).strip()
        for r in self._routes:
            if text in (r.key, r.name):
                return r
        raise RouteError(f"route {name!r}: {self.name} has no such route; allowed: {', '.join(self.route_keys)} "
                         "(approach edge-movement)")

    def default_route(self) -> Route:
        """The paper's right-turn route of this intersection (see the module docstring)."""
        if self.number not in DEFAULT_ROUTES:
            raise RouteError(f"{self.name}: no default route; known for intersections "
                             f"{', '.join(map(str, DEFAULT_ROUTES))}")
        direction, approach = DEFAULT_ROUTES[self.number]
        return self.route(direction, approach)


@cache
def _lane_map_cached(resolved: str) -> LaneMap:
    net_path, rsu_xy, _ = intersection_geometry(resolved)
    info = intersection_info(load_twin_profile(resolved), net_path)
    return LaneMap(net_path, rsu_xy, info.lane_width_m, name=info.name, intersection_number=info.number)


def default_route(intersection: int | str) -> Route:
    """The paper's right-turn route: S2C -> C2E at intersection 1, E2C -> C2N at intersection 2."""
    return LaneMap.for_intersection(intersection).default_route()


def resolve_route(intersection: int | str, route: str | None = None, direction: str | None = None) -> Route:
    """The route ``--route`` / ``--direction`` name at ``intersection``: ``route`` (``S2C-right``) when
    given, else ``direction``'s route from the default approach (``LaneMap.route``; right when neither).
    Both given and disagreeing (``--route S2C-left --direction right``) is refused, not resolved
    silently one way."""
    lanes = LaneMap.for_intersection(intersection)
    if route is None:
        return lanes.route(direction or "right")
    chosen = lanes.route_named(route)
    if direction is not None and direction != chosen.direction:
        raise RouteError(f"--route {route} is a {chosen.direction} route, --direction says {direction}: give one "
                         "of them (or both agreeing)")
    return chosen
