"""The conventional planner the local agents are compared with: Autoware-style rules + pure pursuit.

The paper's CAV drives with Autoware (its behaviour path planner, pure pursuit for control)
and the local agents are measured against it; the paper calls it "relatively conservative
... refrains from actively overtaking obstacles and instead opts to wait for their leaving".
This is a planner in that spirit, small enough to read in one sitting:

- **Path**: the route centreline (``testbed.rl.lanes.Route``). It never leaves it: no
  swerving, no lane change.
- **Steering**: pure pursuit of the rear axle (Autoware's reference point) towards the point
  one lookahead ahead (``lookahead = clip(lookahead_time_s * |v|, lookahead_min_m,
  lookahead_max_m)``), ``delta = atan(l_base * 2 sin(alpha) / L_d)``, on the rear-axle path
  that keeps the wheelbase midpoint (the state's position) on the centreline: in a curve
  of radius R that path lies ``R - sqrt(R^2 - (l/2)^2)`` inside it. Lateral error of the
  midpoint stays under 0.3 m on every route of both intersections (tests/rl/test_baseline.py).
- **Speed**: ``min(v_max_mps, route.speed_limit_mps)``, lowered in curves to keep the
  lateral acceleration under ``max_lateral_accel_mps2`` (a profile along the route that
  already brakes at ``decel_mps2`` before each curve), and by stop points, which are
  approached on ``v = sqrt(2 decel_mps2 d)``; the command moves towards the target by at
  most ``accel_mps2 * dt`` up and ``emergency_decel_mps2 * dt`` down.
- **Objects in the path** (the corridor rule, also the collision guard everywhere): the
  corridor is the centreline from the ego's front bumper to a stopping-distance horizon, as
  wide as the ego plus ``corridor_margin_m`` each side. Any object whose oriented box
  (pedestrians and cyclists inflated by ``vru_margin_m``) overlaps it now, or will within
  ``prediction_time_s`` at constant velocity, puts a stop point ``stop_gap_m`` before the
  first overlap. The planner stops there and **waits until the object has left**: it never
  drives around it, and there is deliberately no give-up timeout (the paper's Autoware
  waits too). ``status.waiting`` / ``status.waited_s`` expose the waiting so callers can
  count it and end a run on their own terms. A moving object ahead in the corridor gives a
  moving stop point, i.e. plain car following. Objects behind the ego in its own lane (a
  follower) are ignored, so a faster follower's predicted path never stops it; an object
  whose centre is within ``self_exclusion_radius_m`` of the ego's is taken to be the ego's
  own track (the RSU sees the CAV too) and ignored.
- **Right of way** (``right_of_way``; ``testbed.rl.planner_rules``), as Autoware's
  intersection, crosswalk and stop-line modules do it, read from the SUMO network the route
  was made from (either traffic side), never hard-coded. The ego's link at the junction it
  approaches and the links its ``<request response>`` row says it yields to (vehicle
  movements and pedestrian crossings) give conflict areas: the stretch of the route and of
  the foe's path where the two bodies would overlap. The stop line is the end of the
  approach lane; the front stops ``stop_line_margin_m`` before it. Until the ego is
  committed it stops there when

  1. its link is a stop sign (state ``s`` / ``w``) and it has not yet stood still at the
     line (``stop_line_reach_m``): ``rule = "stop_sign"``;
  2. a vehicle on a lane of a priority movement (objects are put on lanes by position and
     heading: the nearest lane whose direction is within ``lane_heading_tolerance_rad``),
     moving along its path at constant velocity, would be in that movement's conflict area
     while the ego passes it: from when the ego's front gets there until ``clear_margin_s``
     after its rear has left, accelerating at ``accel_mps2`` from its current speed; until it
     has accepted a gap the window lasts at least ``critical_gap_s``, the gap a driver waiting
     at the line takes (``rule = "yield"``). An object on an approach lane counts for every
     movement from that lane (its turn is not known);
  3. a pedestrian or cyclist, predicted at constant velocity, would be on the part of a
     crossing the ego drives over while it passes, ``crosswalk_margin_s`` either side
     (``rule = "crosswalk"``): one standing on the crosswalk in its way, or walking into it,
     not one standing at the far kerb;
  4. a standing object on its path past the line would leave the ego's rear inside the
     junction if it stopped behind it (``rule = "exit_blocked"``, Autoware's stuck-vehicle
     check), e.g. a queue behind the car parked past intersection 1's exit.

  It goes when none holds. It is committed once its front is ``stop_line_margin_m / 2`` past
  the stop point, or when it could no longer stop by then braking at
  ``emergency_decel_mps2``; from then on it clears the junction and only the corridor rule (a
  collision ahead) stops it there. ``status.rule``, ``status.yield_link`` and
  ``status.committed`` say what it did. Signals are not modelled (the twin's junctions have
  none; at a signalised junction it would apply the yield rows as if every link were green).
- At the route end it stops with its front at the end (``stop_at_end``); ``status.done``
  says it has arrived. It drives forwards only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from testbed.rl.kinematics import L_BASE_M, MAX_STEER_RAD, BicycleState
from testbed.rl.lanes import Route
from testbed.rl.planner_rules import STOP_STATES, Conflict, JunctionRules, Link
from testbed.twin.frame import CATEGORY_CODE

__all__ = ["ConventionalPlanner", "PlannerConfig", "PlannerStatus", "V_MAX_MPS"]

#: the paper's speed limit for the experiments (20 km/h), m/s
V_MAX_MPS = 20.0 / 3.6
_VRU_CODES = (CATEGORY_CODE["pedestrian"], CATEGORY_CODE["bicycle"])
_PEDESTRIAN = CATEGORY_CODE["pedestrian"]
#: time step of the pedestrians' constant-velocity prediction over a crosswalk, seconds
_CROSSWALK_STEP_S = 0.25
#: spacing of the points sampled on each object box's outline, metres (well under the corridor width)
_BOX_SAMPLE_M = 0.5


@dataclass(frozen=True)
class PlannerConfig:
    """Every parameter of the conventional planner (units in the names)."""

    #: wheelbase of the ego, metres (the bicycle model's l_base)
    l_base_m: float = L_BASE_M
    #: cruise speed when the road allows it, m/s (the paper's 20 km/h)
    v_max_mps: float = V_MAX_MPS
    #: ego box, metres: the front bumper is length/2 ahead of the midpoint, the corridor is width + margins
    ego_length_m: float = 4.5
    ego_width_m: float = 1.8
    #: front-wheel steering limit, radians
    max_steer_rad: float = MAX_STEER_RAD
    #: pure pursuit lookahead: time * |v|, clipped to [min, max], metres (the min keeps low speeds stable)
    lookahead_time_s: float = 0.6
    lookahead_min_m: float = 3.0
    lookahead_max_m: float = 12.0
    #: comfortable acceleration and deceleration (speed profile, planned stops), m/s^2
    accel_mps2: float = 1.5
    decel_mps2: float = 2.0
    #: the most it brakes per step when an object shows up closer than a comfortable stop, m/s^2
    emergency_decel_mps2: float = 5.0
    #: comfortable lateral acceleration in curves, m/s^2 (sets the turning speed)
    max_lateral_accel_mps2: float = 2.0
    #: free space kept beside the ego's body on each side of the corridor, metres
    corridor_margin_m: float = 0.3
    #: extra inflation of pedestrian and cyclist boxes, metres each side (they move unpredictably)
    vru_margin_m: float = 0.5
    #: distance kept between the ego's front and the first point of an object in the corridor, metres
    stop_gap_m: float = 3.0
    #: the corridor runs this far ahead of the front at least, metres ...
    horizon_min_m: float = 10.0
    #: ... and at least stop_gap + reaction distance + comfortable braking distance (reaction time, s)
    reaction_time_s: float = 1.0
    #: constant-velocity prediction of the objects: how far ahead, in steps of, seconds
    prediction_time_s: float = 2.0
    prediction_step_s: float = 0.5
    #: an object centred this close to the ego's centre is the ego's own track, metres
    self_exclusion_radius_m: float = 1.0
    #: below this speed the ego counts as standing (waiting), m/s
    standstill_mps: float = 0.1
    #: within this distance of a stop point the target speed is zero, metres
    stop_tolerance_m: float = 0.2
    #: stop with the front at the route's end (else cruise on past it along the end tangent)
    stop_at_end: bool = True
    #: ``status.done`` once the front is this close to the route's end (and stands, with stop_at_end), metres
    end_tolerance_m: float = 1.0
    # -- right of way (``testbed.rl.planner_rules``; the module docstring says how they are used) --
    #: give way by the junction's right of way and at its crosswalks (False: the corridor rule only)
    right_of_way: bool = True
    #: critical gap: a priority object predicted to reach its conflict area sooner than this is not a gap
    #: the ego takes from the stop line, seconds. Gap-acceptance studies put the critical gap of a turn
    #: from a stop- or yield-controlled minor road at about 4-7 s (the US Highway Capacity Manual's base
    #: values run from 4.1 s for a major-road left turn to 7.1 s for a minor-road turn across traffic);
    #: 5 s is the middle of the 4-6 s range quoted for a minor-road turn across one stream of traffic
    critical_gap_s: float = 5.0
    #: the ego's rear must have left a conflict area this long before a priority object enters it (a
    #: post-encroachment time: traffic-conflict studies count a PET under 1 s as a serious conflict), s
    clear_margin_s: float = 1.0
    #: the same margin between the ego and a pedestrian or cyclist on a crosswalk, seconds
    crosswalk_margin_s: float = 1.0
    #: half the width of a priority vehicle when its conflict area is drawn: half the widest class of the
    #: twin's vehicle mix (a bus, 2.5 m; ``testbed.twin.traffic``), metres
    foe_half_width_m: float = 1.25
    #: an object is on a lane when the lane runs within this of its yaw (lane matching), radians (45 deg)
    lane_heading_tolerance_rad: float = math.pi / 4.0
    #: ... and its centre is within half the lane's width plus this, metres
    lane_match_margin_m: float = 0.5
    #: where lanes coincide (a junction's entry), every lane within this of the nearest counts, metres
    lane_tie_m: float = 0.3
    #: the ego's front stops this far before the stop line (the end of the approach lane), metres; it is
    #: committed to the junction once its front is half of this past the stop point
    stop_line_margin_m: float = 1.0
    #: a stop sign (link state ``s`` / ``w``) needs a full stop with the front within this of the stop point
    #: before the ego may go, metres (False for ``stop_sign_full_stop``: treat it as a yield sign)
    stop_line_reach_m: float = 2.0
    stop_sign_full_stop: bool = True
    #: right of way is checked once the stop line is this close ahead of the front, metres
    decision_distance_m: float = 40.0
    #: a corridor object slower than this whose stop point would leave the ego's rear inside the
    #: junction blocks the exit: the ego waits at the stop line instead (Autoware's stuck-vehicle check), m/s
    stuck_speed_mps: float = 1.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if isinstance(value, bool):
                continue
            if not value >= 0 or (name in _POSITIVE and not value > 0):
                raise ValueError(f"PlannerConfig.{name} = {value!r}: must be {'> 0' if name in _POSITIVE else '>= 0'}")
        if self.lookahead_min_m > self.lookahead_max_m:
            raise ValueError("PlannerConfig: lookahead_min_m must not exceed lookahead_max_m")


_POSITIVE = {"l_base_m", "v_max_mps", "ego_length_m", "ego_width_m", "max_steer_rad", "lookahead_min_m",
             "lookahead_max_m", "accel_mps2", "decel_mps2", "emergency_decel_mps2", "max_lateral_accel_mps2",
             "prediction_step_s", "lane_heading_tolerance_rad"}


@dataclass(frozen=True)
class PlannerStatus:
    """What the last ``control`` call decided, for logs, KPIs and tests."""

    #: ego midpoint on the route: arc length and signed lateral error (left positive), metres
    s_m: float = 0.0
    lateral_m: float = 0.0
    #: the speed it aimed for and the one it commanded, m/s
    target_speed_mps: float = 0.0
    command_speed_mps: float = 0.0
    #: from the ego's front to the nearest stop point (object or route end), metres; inf when none
    stop_distance_m: float = math.inf
    #: an object in (or predicted in) the corridor sets a stop point
    blocked: bool = False
    #: blocked and standing still: the stop-and-wait state
    waiting: bool = False
    #: total time spent waiting since ``reset``, seconds
    waited_s: float = 0.0
    #: row of ``objects`` that blocks (the nearest), -1 when none
    blocking_object: int = -1
    lookahead_m: float = 0.0
    #: the front is within ``end_tolerance_m`` of the route's end (and, with ``stop_at_end``, stands)
    done: bool = False
    #: why the right of way stops the ego at the stop line: "" (it does not), "stop_sign", "exit_blocked",
    #: "yield" (a priority vehicle) or "crosswalk" (a pedestrian or cyclist on a crossing it passes)
    rule: str = ""
    #: the foe link (SUMO link index) the ego gives way to, -1 when none
    yield_link: int = -1
    #: the front has passed the stop line (or can no longer stop before it): the ego clears the junction
    committed: bool = False


class ConventionalPlanner:
    """Pure pursuit on a route with conservative stop-and-wait for objects (see the module docstring)."""

    def __init__(self, route: Route, l_base_m: float = L_BASE_M, v_max_mps: float = V_MAX_MPS,
                 rules: JunctionRules | None | bool = None, **params: float) -> None:
        """``params``: any other ``PlannerConfig`` field (a misspelt name is a TypeError).

        ``rules``: the right of way of the junction the route passes; None: looked up from the
        route (``JunctionRules.for_route``, which knows every route ``LaneMap`` makes); False:
        none. Without rules (or with ``right_of_way=False``) only the corridor rule acts."""
        self.route = route
        self.config = PlannerConfig(l_base_m=l_base_m, v_max_mps=v_max_mps, **params)
        self._speed_profile = self._curve_profile()
        self._rear_path = self._rear_axle_path()
        self.rules: JunctionRules | None = None
        self.link: Link | None = None
        self.conflicts: list[Conflict] = []
        if self.config.right_of_way and rules is not False:
            self.rules = JunctionRules.for_route(route) if rules is None or rules is True else rules
            self._setup_rules()
        self.reset()

    @classmethod
    def from_config(cls, route: Route, config: PlannerConfig,
                    rules: JunctionRules | None | bool = None) -> ConventionalPlanner:
        return cls(route, rules=rules, **asdict(config))

    def reset(self) -> None:
        """Forget the waiting time, the junction's state and the last status (a new run on the same route)."""
        self._waited_s = 0.0
        self._committed = False
        self._stopped_at_line = False
        self._gap_accepted = False
        self.status = PlannerStatus()

    def _setup_rules(self) -> None:
        """The ego's link, its stop line and junction exit on the route, and its conflict areas."""
        cfg, route = self.config, self.route
        self.link = self.rules.link_of(route) if self.rules is not None else None
        if self.link is None:
            return
        link = self.link
        entry = link.path[min(int(np.searchsorted(link.s_m, link.entry_s_m)), len(link.s_m) - 1)]
        self.s_stop_line_m = float(route.project(entry[0], entry[1])[0])
        self.s_junction_exit_m = float(route.project(link.path[-1, 0], link.path[-1, 1])[0])
        half = 0.5 * cfg.ego_width_m + cfg.corridor_margin_m
        self.conflicts = self.rules.conflicts(link, route, half, cfg.foe_half_width_m)

    @property
    def waiting(self) -> bool:
        return self.status.waiting

    @property
    def waited_s(self) -> float:
        return self.status.waited_s

    # -- speed profile ------------------------------------------------------------------------

    def _curve_profile(self) -> np.ndarray:
        """Allowed speed (m/s) at every centreline point: the road limit, the curve limit, and
        braking at ``decel_mps2`` ahead of each curve (a backward pass)."""
        cfg = self.config
        road = min(cfg.v_max_mps, self.route.speed_limit_mps)
        kappa = np.abs(self.route.curvature())
        v = np.minimum(road, np.sqrt(cfg.max_lateral_accel_mps2 / np.maximum(kappa, 1e-9)))
        ds = np.diff(self.route.s_m)
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * cfg.decel_mps2 * ds[i]))
        return v

    def _rear_axle_path(self) -> Route:
        """The path the rear axle must follow for the wheelbase midpoint to stay on the centreline.

        On a curve of radius R the rear axle runs inside the midpoint's circle, on radius
        sqrt(R^2 - (l/2)^2); pursuing the centreline itself with the rear axle would leave the
        midpoint (l/2)^2 / 2R outside it (0.2 m on intersection 1's right turn).
        """
        route, half = self.route, 0.5 * self.config.l_base_m
        kappa = route.curvature()
        radius = 1.0 / np.maximum(np.abs(kappa), 1e-9)
        inset = radius - np.sqrt(np.maximum(radius * radius - half * half, 0.0))
        inset = np.minimum(inset, half)
        normal = np.column_stack([-np.sin(route.heading), np.cos(route.heading)])  # to the left
        shifted = route.centreline + (np.sign(kappa) * inset)[:, None] * normal
        return Route.from_polyline(route.name + "/rear-axle", route.approach, route.exit, route.direction,
                                   route.lanes, shifted, route.speed_limit_mps)

    def horizon_m(self, v: float) -> float:
        """Length of the corridor ahead of the front at speed ``v``, metres."""
        cfg = self.config
        v = abs(v)
        return max(cfg.horizon_min_m, cfg.stop_gap_m + v * cfg.reaction_time_s + v * v / (2.0 * cfg.decel_mps2))

    # -- objects --------------------------------------------------------------------------------

    def _first_conflict(self, ego: BicycleState, s_ego: float, s_front: float, objects: np.ndarray,
                        horizon: float) -> tuple[float, int]:
        """(arc length of the first corridor overlap, object row), or (inf, -1)."""
        cfg = self.config
        if objects is None or len(objects) == 0:
            return math.inf, -1
        obj = np.asarray(objects, dtype=float)
        if obj.ndim != 2 or obj.shape[1] < 9:
            raise ValueError(f"objects: expected an (N, 9) array [c, l, w, x, y, yaw, v, v_lon, v_lat], "
                             f"got shape {obj.shape}")
        cat, length, width, x, y, yaw, _, v_lon, v_lat = obj[:, :9].T
        half_w = 0.5 * cfg.ego_width_m + cfg.corridor_margin_m
        dx, dy = x - ego.x, y - ego.y
        dist = np.hypot(dx, dy)
        vx = v_lon * np.cos(yaw) - v_lat * np.sin(yaw)
        vy = v_lon * np.sin(yaw) + v_lat * np.cos(yaw)
        speed = np.hypot(vx, vy)
        inflate = np.where(np.isin(cat.astype(int), _VRU_CODES), cfg.vru_margin_m, 0.0)
        length = np.maximum(length, 0.0) + 2.0 * inflate
        width = np.maximum(width, 0.0) + 2.0 * inflate
        reach = 0.5 * cfg.ego_length_m + horizon + speed * cfg.prediction_time_s + 0.5 * np.hypot(length, width)
        keep = (dist >= cfg.self_exclusion_radius_m) & (dist <= reach + 5.0)
        if keep.any():
            s_c, lat_c = self.route.project(x[keep], y[keep], near_s_m=s_ego, window_m=reach.max() + 5.0)
            follower = (s_c < s_ego) & (np.abs(lat_c) <= half_w + 0.5 * width[keep])
            keep[np.flatnonzero(keep)[follower]] = False
        rows = np.flatnonzero(keep)
        if len(rows) == 0:
            return math.inf, -1
        times = np.arange(0.0, cfg.prediction_time_s + 1e-9, cfg.prediction_step_s)
        near, window = s_front + 0.5 * horizon, 0.5 * horizon + 5.0
        # a box can only meet the corridor where its centre passes within half its diagonal of it: the
        # centres' tracks, projected on the same stretch of the route, drop the rest before the outlines
        # (exact: the in-window nearest distance is at most the distance to the corridor point it meets)
        _, lat_c = self.route.project(x[rows, None] + vx[rows, None] * times[None, :],
                                      y[rows, None] + vy[rows, None] * times[None, :], near_s_m=near, window_m=window)
        reach_lat = half_w + 0.5 * np.hypot(length[rows], width[rows]) + 1e-6
        # outline of each box (a unit-square template scaled per object), at each prediction time
        n_l = int(math.ceil(length[rows].max() / _BOX_SAMPLE_M)) + 1
        n_w = int(math.ceil(width[rows].max() / _BOX_SAMPLE_M)) + 1
        rows = rows[(np.abs(lat_c) <= reach_lat[:, None]).any(axis=1)]
        if len(rows) == 0:
            return math.inf, -1
        u = np.linspace(-0.5, 0.5, n_l)
        w = np.linspace(-0.5, 0.5, n_w)
        tu = np.r_[u, u, np.full(n_w, -0.5), np.full(n_w, 0.5)]
        tw = np.r_[np.full(n_l, -0.5), np.full(n_l, 0.5), w, w]
        c, s = np.cos(yaw[rows]), np.sin(yaw[rows])
        bx = tu[None, :] * length[rows, None]
        by = tw[None, :] * width[rows, None]
        px = x[rows, None] + bx * c[:, None] - by * s[:, None]
        py = y[rows, None] + bx * s[:, None] + by * c[:, None]
        px = px[:, None, :] + vx[rows, None, None] * times[None, :, None]
        py = py[:, None, :] + vy[rows, None, None] * times[None, :, None]
        s_p, lat_p = self.route.project(px, py, near_s_m=near, window_m=window)
        inside = (np.abs(lat_p) <= half_w) & (s_p >= s_front) & (s_p <= s_front + horizon)
        if not inside.any():
            return math.inf, -1
        first = np.where(inside, s_p, np.inf).reshape(len(rows), -1).min(axis=1)
        k = int(np.argmin(first))
        return float(first[k]), int(rows[k])

    # -- control --------------------------------------------------------------------------------

    def control(self, ego: BicycleState, objects: np.ndarray | None, dt: float = 0.1) -> tuple[float, float]:
        """``(v_r, delta)`` for the next ``dt`` seconds; ``objects`` is (N, 9) in the RSU frame (may be empty)."""
        cfg, route = self.config, self.route
        l = cfg.l_base_m
        c, s = math.cos(ego.yaw), math.sin(ego.yaw)
        # a global projection (no tracking hint): a few hundred segments, and no stale state to go wrong
        s_ego, lat = route.project(ego.x, ego.y)
        s_front = s_ego + 0.5 * cfg.ego_length_m
        v_now = float(ego.v)

        # steering: pure pursuit of the rear axle
        x_r, y_r = ego.x - 0.5 * l * c, ego.y - 0.5 * l * s
        rear = self._rear_path
        s_r, _ = rear.project(x_r, y_r)
        look = min(cfg.lookahead_max_m, max(cfg.lookahead_min_m, cfg.lookahead_time_s * abs(v_now)))
        gx, gy, _ = rear.point_at(s_r + look)
        dx, dy = gx - x_r, gy - y_r
        ly = -s * dx + c * dy
        d2 = dx * dx + dy * dy
        delta = math.atan(l * 2.0 * ly / d2) if d2 > 1e-9 else 0.0
        delta = max(-cfg.max_steer_rad, min(cfg.max_steer_rad, delta))

        # speed: road and curve limits, then the nearest stop point
        v_target = float(np.interp(s_ego, route.s_m, self._speed_profile))
        horizon = self.horizon_m(v_now)
        s_hit, blocker = self._first_conflict(ego, s_ego, s_front, objects, horizon)
        stop = math.inf
        if blocker >= 0:
            stop = s_hit - cfg.stop_gap_m - s_front
        rule_stop, rule, rule_obj, rule_link = self._right_of_way(ego, s_ego, s_front, v_now, objects, dt)
        if rule_stop < stop:
            stop, blocker = rule_stop, rule_obj
        else:  # an object stops it before the stop line: that is what it waits for
            rule, rule_link = "", -1
        if cfg.stop_at_end:
            stop = min(stop, route.length_m - s_front)
        if stop < math.inf:
            v_stop = 0.0 if stop <= cfg.stop_tolerance_m else math.sqrt(2.0 * cfg.decel_mps2 * stop)
            v_target = min(v_target, v_stop)
        if v_target >= v_now:
            v_cmd = min(v_target, v_now + cfg.accel_mps2 * dt)
        else:
            v_cmd = max(v_target, v_now - cfg.emergency_decel_mps2 * dt)
        v_cmd = max(v_cmd, 0.0)

        blocked = blocker >= 0 or bool(rule)
        waiting = blocked and abs(v_now) < cfg.standstill_mps and v_cmd < cfg.standstill_mps
        if waiting:
            self._waited_s += dt
        self.status = PlannerStatus(
            s_m=s_ego, lateral_m=lat, target_speed_mps=v_target, command_speed_mps=v_cmd, stop_distance_m=stop,
            blocked=blocked, waiting=waiting, waited_s=self._waited_s, blocking_object=blocker, lookahead_m=look,
            done=route.length_m - s_front <= cfg.end_tolerance_m
            and (not cfg.stop_at_end or abs(v_now) < cfg.standstill_mps),
            rule=rule, yield_link=rule_link, committed=self._committed)
        return v_cmd, delta

    # -- right of way -----------------------------------------------------------------------------

    def _time_to(self, s_from: float, v0: float, s_to: float) -> float:
        """Seconds for the ego's midpoint to go from ``s_from`` to ``s_to`` starting at ``v0``,
        accelerating at ``accel_mps2`` up to the slowest allowed speed on the way."""
        d = s_to - s_from
        if d <= 0.0:
            return 0.0
        route, a = self.route, self.config.accel_mps2
        i0, i1 = np.searchsorted(route.s_m, [s_from, s_to])
        v_cap = float(self._speed_profile[max(0, min(i0, len(route.s_m) - 1)):max(i1, i0 + 1)].min())
        v_cap = max(v_cap, 0.5)
        v0 = min(max(float(v0), 0.0), v_cap)
        d_acc = (v_cap * v_cap - v0 * v0) / (2.0 * a)
        if d <= d_acc:
            return (-v0 + math.sqrt(v0 * v0 + 2.0 * a * d)) / a
        return (v_cap - v0) / a + (d - d_acc) / v_cap

    def _right_of_way(self, ego: BicycleState, s_ego: float, s_front: float, v_now: float, objects,
                      dt: float) -> tuple[float, str, int, int]:
        """(distance from the front to the stop point, rule, object row, foe link) of the junction's
        rules; ``(inf, "", -1, -1)`` when they let the ego go.

        Before the stop line only: once the front is ``stop_line_margin_m / 2`` past the stop
        point, or can no longer stop by then braking at ``emergency_decel_mps2``, the ego is
        committed and clears the junction (only the corridor rule, an imminent collision, stops it
        there)."""
        cfg = self.config
        none = (math.inf, "", -1, -1)
        if self.link is None or self._committed:
            return none
        line = self.s_stop_line_m - cfg.stop_line_margin_m
        dist = line - s_front
        # committed once the front is half the margin past the stop point, or cannot stop by then (the
        # braking distance at emergency_decel_mps2 plus one step at the current speed): while it yields,
        # its front stays that far before the stop line, so that it still stands on the approach lane
        # (SUMO then keeps it there, and the vehicles behind it queue behind it)
        slack = dist + 0.5 * cfg.stop_line_margin_m
        v = max(v_now, 0.0)
        if slack < 0.0 or (v > cfg.standstill_mps and v * v / (2.0 * cfg.emergency_decel_mps2) + v * dt > slack):
            self._committed = True
            return none
        if dist > cfg.decision_distance_m:
            return none
        dist = max(dist, 0.0)
        standing = abs(v_now) < cfg.standstill_mps
        if self.link.state in STOP_STATES and cfg.stop_sign_full_stop and not self._stopped_at_line:
            if standing and dist <= cfg.stop_line_reach_m:
                self._stopped_at_line = True
            else:
                return dist, "stop_sign", -1, -1
        obj, rows = None, None
        if objects is not None and len(objects):
            obj = np.asarray(objects, dtype=float)
            # the ego's own track (the RSU sees the CAV too) is no foe
            rows = np.flatnonzero(np.hypot(obj[:, 3] - ego.x, obj[:, 4] - ego.y) >= cfg.self_exclusion_radius_m)
            obj = obj[rows] if len(rows) else None
        found = None if obj is None or not self.conflicts else self._priority_object(s_ego, v_now, obj)
        if found is not None:
            self._gap_accepted = False
            row, link, rule = found
            return dist, rule, int(rows[row]), link
        self._gap_accepted = True
        stuck = -1 if obj is None else self._exit_blocker(obj)
        if stuck >= 0:
            return dist, "exit_blocked", int(rows[stuck]), -1
        return none

    def _exit_blocker(self, obj: np.ndarray) -> int:
        """Row of a standing object on the ego's path past the stop line that would leave the ego's
        rear inside the junction if it stopped behind it (its rear less than ``ego_length_m +
        stop_gap_m`` past the junction's exit), or -1. Centres only: a cheap look beyond the
        corridor's horizon, which at a standstill ends 10 m ahead."""
        cfg = self.config
        speed = np.hypot(obj[:, 7], obj[:, 8])
        rows = np.flatnonzero(speed < cfg.stuck_speed_mps)
        if len(rows) == 0:
            return -1
        lo, hi = self.s_stop_line_m, self.s_junction_exit_m + cfg.ego_length_m + cfg.stop_gap_m
        s_c, lat_c = self.route.project(obj[rows, 3], obj[rows, 4], near_s_m=0.5 * (lo + hi),
                                        window_m=0.5 * (hi - lo) + 10.0)
        rear = s_c - 0.5 * obj[rows, 1]
        half_w = 0.5 * cfg.ego_width_m + cfg.corridor_margin_m
        on_path = (np.abs(lat_c) <= half_w + 0.5 * obj[rows, 2]) & (rear > lo) & (rear < hi)
        hit = np.flatnonzero(on_path)
        return int(rows[hit[np.argmin(rear[hit])]]) if len(hit) else -1

    def _priority_object(self, s_ego: float, v_now: float, obj: np.ndarray) -> tuple[int, int, str] | None:
        """(object row, foe link, rule) of the first object with priority that would be in a conflict
        area while the ego passes it, or None.

        The ego passes conflict area k from when its front reaches ``ego_s_m[0]`` until its rear
        has left ``ego_s_m[1]`` (``_time_to`` from the current state), plus ``clear_margin_s``
        (``crosswalk_margin_s`` on a crossing); until the ego has accepted a gap, the window
        lasts at least ``critical_gap_s``. Objects move at constant velocity: a vehicle along its
        lane's path, a pedestrian or cyclist in the plane."""
        cfg, rules = self.config, self.rules
        half_l = 0.5 * cfg.ego_length_m
        cat, length, width, x, y, yaw, _, v_lon, v_lat = obj[:, :9].T
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy = v_lon * c - v_lat * s, v_lon * s + v_lat * c
        vehicles = np.flatnonzero(cat.astype(int) != _PEDESTRIAN)
        vrus = np.flatnonzero(np.isin(cat.astype(int), _VRU_CODES))
        lanes = None
        for conf in self.conflicts:
            t_in = self._time_to(s_ego, v_now, conf.ego_s_m[0] - half_l)
            t_out = self._time_to(s_ego, v_now, conf.ego_s_m[1] + half_l)
            link = conf.link
            u_a, u_b = conf.foe_u_m
            if link.kind == "crossing":
                if len(vrus) == 0:
                    continue
                t_lo, t_hi = max(0.0, t_in - cfg.crosswalk_margin_s), t_out + cfg.crosswalk_margin_s
                a, b = link.path[0], link.path[-1]
                axis = (b - a) / max(math.hypot(*(b - a)), 1e-9)
                times = np.arange(t_lo, t_hi + 1e-9, _CROSSWALK_STEP_S)
                px = x[vrus, None] + vx[vrus, None] * times[None, :] - a[0]
                py = y[vrus, None] + vy[vrus, None] * times[None, :] - a[1]
                u = px * axis[0] + py * axis[1]
                v = -px * axis[1] + py * axis[0]
                r = 0.5 * np.maximum(length[vrus], width[vrus])[:, None] + cfg.vru_margin_m
                inside = (u >= u_a - r) & (u <= u_b + r) & (np.abs(v) <= link.half_width_m + r)
                hit = np.flatnonzero(inside.any(axis=1))
                if len(hit):
                    return int(vrus[hit[0]]), link.index, "crosswalk"
                continue
            if len(vehicles) == 0:
                continue
            if lanes is None:
                lanes = rules.match_lanes(x[vehicles], y[vehicles], yaw[vehicles], cfg.lane_heading_tolerance_rad,
                                          cfg.lane_match_margin_m, cfg.lane_tie_m)
            on = [k for k, ls in enumerate(lanes) if ls & set(link.lanes)]
            if not on:
                continue
            rows = vehicles[on]
            u, _, hd = link.project(x[rows], y[rows])
            front = u + 0.5 * length[rows]
            rear = u - 0.5 * length[rows]
            vp = vx[rows] * np.cos(hd) + vy[rows] * np.sin(hd)
            moving = vp > cfg.standstill_mps
            with np.errstate(divide="ignore", invalid="ignore"):
                foe_in = np.where(front >= u_a, 0.0, np.where(moving, (u_a - front) / vp, np.inf))
                foe_out = np.where(rear > u_b, -np.inf, np.where(moving, (u_b - rear) / vp, np.inf))
            t_hi = t_out + cfg.clear_margin_s
            if not self._gap_accepted:
                t_hi = max(t_hi, cfg.critical_gap_s)
            clash = (foe_in <= t_hi) & (foe_out >= t_in - cfg.clear_margin_s)
            if clash.any():
                k = int(np.flatnonzero(clash)[np.argmin(foe_in[clash])])
                return int(rows[k]), link.index, "yield"
        return None
