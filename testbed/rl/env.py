"""Closed-loop evaluation: a policy (or the conventional planner) drives an ego through the SUMO twin.

``LocalDrivingEnv`` owns one ``SumoWorld`` (libsumo allows one per process) and runs many
episodes on it, at 10 Hz and much faster than real time. One episode:

1. **Start** (``reset(episode_seed)``): the world goes back to the traffic snapshot of that
   episode seed; the ego (``ego_length_m`` x ``ego_width_m``) is put on the route
   ``start_before_m`` before the point where the route enters the *local range* (a circle
   of ``local_range_m`` around the junction centre, by default, or around the RSU, the RSU
   frame's origin: ``range_reference``; ``range_centre`` is the one rule), and at least
   ``start_before_stop_line_m`` before the stop line of the route's junction (``start_s``), at
   ``initial_speed_mps``. Where the range begins near or inside the junction (route #1: 7.7 m
   before the stop line around the junction centre, inside the junction around the RSU), 10 m
   before the range is too close to the line at 20 km/h: the ego could not stop there any more,
   and the planner's stop sign, gap acceptance and entry crosswalk would never act; from 20 m
   before the line the approach holds that decision,
   driven by the planner for every agent alike.
2. **Approach**: the conventional planner drives until the ego's centre is inside the range
   (at most ``max_approach_s``; then the policy takes over wherever the ego is).
3. **Episode**: the policy drives; ``step(action)`` decodes ``a = [v_x, v_y, yaw_rate]`` at the
   ego's yaw (``action_to_control``), integrates the kinematic bicycle, moves the ego in SUMO
   (``SumoWorld.move_ego``), steps SUMO, perceives, encodes the next observation and computes
   the paper's reward on it (``reward_from_observation``, lateral offset ``|route.project|``).
   It ends when the ego leaves the range (``completed`` when it leaves at the route's end:
   past the exit point less ``completion_tolerance_m``, within a lane width of the route),
   after ``max_episode_s`` (``timed_out``), or at a collision if ``stop_on_collision``.

Comparable evaluations: every episode seed has one start, chosen once and saved as a SUMO
snapshot (``SumoWorld.save_state``; restored by restarting SUMO from the state file, see
``testbed.twin.world``), so evaluation *k* of a training run meets exactly the traffic that
evaluation *k + 1* meets, and the same policy gets the same ``EpisodeResult`` every time.
The start is the first frame, from a seeded time on, where the density class of the objects
in the intersection area is the one asked for (``low`` / ``middle`` / ``high``; ``mixed`` cycles
the three over the episode seeds, inside the matching block of the mixed demand) and the ego's
start spot is free. Starts are searched on one fast-forward pass from the post-warm-up state
(``prepare``), so a seed's start does not depend on which other seeds were asked for.

Perception: ``truth`` (default: the other objects' ground truth within the RSU's sensor
range, fast and noise-free) or ``rsu`` (``RsuPerception`` of the twin profile, with the ego
in the scene as the RSU would see it, and the track that is the ego dropped).

Traffic (``traffic``): ``reactive`` (default) is SUMO's human drivers, who see the ego as a
vehicle and react to it; ``replay`` is the paper's HiL, "real traffic data perceived by RSUs and a
simulated vehicle": the objects of a recorded RSU object log (``log``, default the cached
30-minute mixed recording of the world seed, ``testbed.twin.replay.ensure_replay_log``) replayed
frame by frame around the ego, non-reactive (``testbed.twin.replay.ReplayWorld``). In replay the
log's objects are the ground truth: collisions, TTC and near misses are measured against them,
the perception is ``truth`` (the log already is what the RSU perceived; ``rsu`` is refused), and
no simulator reports collisions (``sumo_collisions`` is 0). The start rule is the same, on the
log's frames: the density class of the log's objects in the intersection area and a free start
spot. ``density`` names the class wanted, not the log's demand (``mixed`` cycles the classes over
the episode seeds). The log is known whole, so instead of stepping forward from a seeded time
and giving up after ``max_start_search_s`` (which in the reactive mode bounds SUMO's time), the
start is drawn among every frame of the wanted class with a free start spot (``eligible_frames``
in ``start_info``, in time order): episode seed *k* takes the one at quantile
``frac(u0 + k * 0.618...)`` (``u0`` seeded by the world seed; the golden-ratio recurrence spreads
any run of seeds evenly over the log, so starts are distinct and apart). The first-match rule
would give every seed that lands in one blocked stretch the same start, and a queue on the
start spot makes such stretches long (at #1 high density, 10 seeds gave 3 distinct starts that
way; independent uniform draws still gave near-twins a frame apart). With ``start_times_s`` it
is the first such frame from that time on. Each seed's start is its own, whatever other seeds
were asked for. A start leaves room for the longest approach and episode
before the log's end. The
recording's own vehicle on the ego's spot: a matched start has none (the rule keeps the spot
free); on an unmatched start (no frame of the class with a free spot), the tracks whose box
overlaps the ego's start box grown by 1 m at the ego's first frame are left out of the episode
(``excluded_tracks`` in ``start_info``), as if that vehicle were the ego (a matched start can
also have one when an object reaches the spot in the 0.1 s between the judged frame and the
ego's first). Every
``EpisodeResult`` says which traffic made it (``traffic``); ``traffic_info()`` adds the log and
its sha256.

KPIs (``EpisodeResult``): mean per-step reward ``total`` over the episode (the normalized
reward of the TD3+BC evaluation), mean safety / efficiency / deviation terms, travel time
inside the range, minimum TTC (the reward's TTC to the LF / MF / RF objects), collisions
(oriented-box overlap of the ego with a ground-truth object, counted once per object), near
misses (times the TTC drops below ``near_miss_ttc_s``), and the policy call's time per step.
"""

from __future__ import annotations

import atexit
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from testbed.errors import UserError
from testbed.rl.baseline import ConventionalPlanner
from testbed.rl.decoder import action_to_control
from testbed.rl.kinematics import L_BASE_M, BicycleState, KinematicBicycle, state_vector
from testbed.rl.lanes import Route, default_route, resolve_route
from testbed.rl.observation import DEFAULT_MAX_RANGE_M, encode_observation
from testbed.rl.reward import REWARD_DIRECTIONS, RewardConfig, RewardTerms, load_reward_config, reward_from_observation
from testbed.twin.frame import CATEGORY_CODE, FRAME_PERIOD_S, UNKNOWN_DIRECTION, GroundTruthFrame
from testbed.twin.replay import TRAFFIC_MODES, ReplayWorld, ensure_replay_log
from testbed.twin.traffic import DENSITIES, load_twin_profile
from testbed.twin.world import (
    DENSITY_CLASSES,
    SumoWorld,
    WorldSnapshot,
    density_class,
    intersection_info,
    profile_network,
    resolve_intersection,
)

__all__ = ["EnvConfig", "LocalDrivingEnv", "EpisodeResult", "EnvError", "evaluate_policy", "boxes_overlap",
           "close_cached_envs", "PERCEPTION_MODES", "RANGE_REFERENCES", "PassMeter", "start_search", "start_is_clear",
           "truth_objects", "range_crossings", "find_start", "TRAFFIC_MODES", "start_blockers",
           "drove_into_ego", "replay_starts", "on_start_spot",
           "start_s", "route_stop_line_m", "DEFAULT_EVAL_TRAFFIC", "DEFAULT_RANGE_REFERENCE", "range_centre",
           "local_range_facts"]

PERCEPTION_MODES = ("truth", "rsu")
#: the traffic of the training-time evaluation (``evaluate_policy``, ``ldt agents train|sweep``): the
#: paper's HiL, recorded objects replayed around the ego (the world seed's cached log, < 1000 in training)
DEFAULT_EVAL_TRAFFIC = "replay"
#: 1 / golden ratio: the replay's starts of successive episode seeds, an additive recurrence mod 1
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

RANGE_REFERENCES = ("rsu", "centre")
#: the local driving range is centred on the junction centre: the paper's 15 m range "is sufficient to
#: cover the entire intersection" (Sec. IV); around the RSU (#2's stands 19.8 m from the centre) it
#: held no turn at #2. "rsu" is the setting before 2026-12-21 (docs/agents.md, "The local range")
DEFAULT_RANGE_REFERENCE = "centre"
_CAR = CATEGORY_CODE["car"]
_PEDESTRIAN = CATEGORY_CODE["pedestrian"]


class EnvError(UserError):
    """The environment was configured or used wrongly (the message says what is allowed)."""


@dataclass(frozen=True)
class EnvConfig:
    """Everything an evaluation episode depends on besides the world, route and seeds (units in the names)."""

    #: radius of the local driving range (the paper: 15 m), metres
    local_range_m: float = 15.0
    #: centre of the local range: "centre" (the junction centre, default: the paper defines the 15 m range
    #: as one that "is sufficient to cover the entire intersection", so it is centred on the intersection,
    #: wherever the RSU stands) or "rsu" (the RSU, origin of the RSU frame: the setting before 2026-12-21,
    #: whose range held no turn at #2). ``range_centre`` gives the point
    range_reference: str = DEFAULT_RANGE_REFERENCE
    #: the ego starts this far along the route before the point where the route enters the range, metres
    start_before_m: float = 10.0
    #: ... and at least this far before the stop line of the route's junction (the planner's
    #: ``s_stop_line_m``), metres; None: no such bound
    start_before_stop_line_m: float | None = 20.0
    #: the ego's speed at the start, m/s; None: the route's speed limit, at most 20 km/h
    initial_speed_mps: float | None = None
    #: longest episode (the part inside the range), seconds; then it ends as timed out
    max_episode_s: float = 60.0
    #: longest approach (the planner's part before the range), seconds; then the policy takes over
    max_approach_s: float = 30.0
    #: "truth" (ground truth within the RSU sensor range) or "rsu" (RsuPerception of the twin profile)
    perception: str = "truth"
    #: objects farther than this from the ego are not observed (the paper's V2I range), metres
    observation_range_m: float = DEFAULT_MAX_RANGE_M
    #: episode starts are searched from this frame time on (traffic settled after the profile's warm-up),
    #: seconds; with "mixed", from this far into the block of the wanted level
    settle_s: float = 20.0
    #: fixed densities: a seed's search starts uniformly in [settle_s, settle_s + start_window_s), seconds
    start_window_s: float = 240.0
    #: explicit search start times (frame time, s), used in turn by episode seed (overrides the window)
    start_times_s: tuple[float, ...] | None = None
    #: wait for the density class of the density asked for (objects in the intersection area)
    match_density: bool = True
    #: give up waiting for the density class (and start anyway) after this long, seconds
    max_start_search_s: float = 120.0
    #: no vehicle or cyclist centre within this of the ego's start point at the start, metres
    start_clearance_m: float = 10.0
    #: wheelbase of the bicycle model, metres
    l_base_m: float = L_BASE_M
    #: the ego's box, metres
    ego_length_m: float = 4.5
    ego_width_m: float = 1.8
    #: SUMO id of the ego
    ego_id: str = "ego"
    #: end the episode at the first collision (else drive on and count each object hit once)
    stop_on_collision: bool = False
    #: a TTC below this is a near miss, seconds
    near_miss_ttc_s: float = 1.0
    #: "completed" needs the ego to leave the range at most this far before the route's exit point, metres
    completion_tolerance_m: float = 2.0

    def __post_init__(self) -> None:
        if self.range_reference not in RANGE_REFERENCES:
            raise EnvError(f"range_reference {self.range_reference!r} is not allowed; "
                           f"allowed: {', '.join(RANGE_REFERENCES)}")
        if self.perception not in PERCEPTION_MODES:
            raise EnvError(f"perception {self.perception!r} is not allowed; allowed: {', '.join(PERCEPTION_MODES)}")
        positive = ("local_range_m", "max_episode_s", "max_approach_s", "observation_range_m", "l_base_m",
                    "ego_length_m", "ego_width_m", "near_miss_ttc_s", "max_start_search_s")
        non_negative = ("start_before_m", "settle_s", "start_window_s", "start_clearance_m",
                        "completion_tolerance_m")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise EnvError(f"EnvConfig.{name} = {v!r}: allowed: a finite number > 0")
        for name in non_negative:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise EnvError(f"EnvConfig.{name} = {v!r}: allowed: a finite number >= 0")
        v = self.start_before_stop_line_m
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise EnvError(f"EnvConfig.start_before_stop_line_m = {v!r}: allowed: None or a finite number >= 0")
        if self.initial_speed_mps is not None and not (0 <= self.initial_speed_mps < 50):
            raise EnvError(f"EnvConfig.initial_speed_mps = {self.initial_speed_mps!r}: allowed: None or 0-50")
        if self.start_times_s is not None:
            times = tuple(float(t) for t in self.start_times_s)
            if not times or any(not (math.isfinite(t) and t >= 0) for t in times):
                raise EnvError(f"EnvConfig.start_times_s = {self.start_times_s!r}: allowed: None or a non-empty "
                               "list of frame times >= 0")
            object.__setattr__(self, "start_times_s", times)
        if not self.ego_id or not isinstance(self.ego_id, str):
            raise EnvError(f"EnvConfig.ego_id = {self.ego_id!r}: allowed: a non-empty string")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class EpisodeResult:
    """KPIs of one closed-loop episode (the part inside the local range).

    Equal for equal seeds and policies: the timings (``inference_ms_*``, ``wall_s``) are left out
    of ``==``.
    """

    episode_seed: int
    #: control steps of the episode (10 Hz)
    steps: int
    #: mean per-step reward ``total`` over the episode (the paper's reward, eq. 6)
    normalized_reward: float
    mean_safety: float
    mean_effi: float
    mean_dev: float
    #: time spent in the episode (inside the local range), seconds
    travel_time_s: float
    #: smallest TTC to the LF / MF / RF objects over the episode, seconds (inf: never closing)
    min_ttc_s: float
    #: distinct ground-truth objects the ego's box overlapped
    collisions: int
    collided_with: tuple[str, ...]
    #: times the TTC dropped below ``near_miss_ttc_s``
    near_misses: int
    #: left the range at the route's end
    completed: bool
    #: ran for ``max_episode_s``
    timed_out: bool
    #: steps the planner drove before the range (the approach)
    approach_steps: int
    #: frame time of the first episode step, seconds
    start_time_s: float
    #: objects in the intersection area when the ego was placed, and their density class (low / middle / high)
    start_objects_in_area: int
    start_density_class: str
    #: distinct objects SUMO itself reported colliding with the ego (lanes only, not inside the junction)
    sumo_collisions: int
    #: of ``collisions``, those the object drove into: the ego was standing (< 0.5 m/s) at the first
    #: contact, or the object came from behind it, faster (``PassMeter``); in replay, mostly the
    #: non-reactive recording's doing
    passive_collisions: int = 0
    #: the traffic around the ego: "reactive" (SUMO's drivers) or "replay" (a recorded object log)
    traffic: str = "reactive"
    #: the policy call's time per step, milliseconds
    inference_ms_mean: float = field(default=0.0, compare=False)
    inference_ms_max: float = field(default=0.0, compare=False)
    #: wall-clock time of the whole episode (reset included), seconds
    wall_s: float = field(default=0.0, compare=False)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["collided_with"] = list(self.collided_with)
        return d


@dataclass(frozen=True)
class _Start:
    snapshot: WorldSnapshot | None  # reactive: SUMO's state at the start
    objects_in_area: int
    density_class: str
    matched: bool
    frame: int | None = None  # replay: the log frame the start rule chose
    eligible: int | None = None  # replay: frames of the wanted class with a free spot the start was drawn from
    excluded: tuple[str, ...] = ()  # replay: the recording's tracks on the ego's start spot, left out


# ----------------------------------------------------------------------------- geometry

def _corners(x, y, yaw, length, width) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) corner coordinates of oriented boxes."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    u = np.array([0.5, 0.5, -0.5, -0.5])[None, :] * length[:, None]
    v = np.array([0.5, -0.5, -0.5, 0.5])[None, :] * width[:, None]
    return x[:, None] + u * c - v * s, y[:, None] + u * s + v * c


def boxes_overlap(box: tuple[float, float, float, float, float], x, y, yaw, length, width) -> np.ndarray:
    """(N,) bool: does the oriented box ``(x, y, yaw, length, width)`` overlap each of N boxes?

    Separating-axis test on the four edge normals of each pair (touching counts as overlap).
    Boxes are centred at ``(x, y)``, metres, ``yaw`` radians; sizes metres.
    """
    ox, oy, oyaw, ol, ow = (np.asarray(a, dtype=float).reshape(-1) for a in (x, y, yaw, length, width))
    n = len(ox)
    if n == 0:
        return np.zeros(0, dtype=bool)
    ex, ey, eyaw, el, ew = (float(v) for v in box)
    # quick reject on centre distance
    near = np.hypot(ox - ex, oy - ey) <= 0.5 * (math.hypot(el, ew) + np.hypot(ol, ow))
    out = np.zeros(n, dtype=bool)
    if not near.any():
        return out
    idx = np.flatnonzero(near)
    m = len(idx)
    ecx, ecy = _corners(np.full(m, ex), np.full(m, ey), np.full(m, eyaw), np.full(m, el), np.full(m, ew))
    ocx, ocy = _corners(ox[idx], oy[idx], oyaw[idx], ol[idx], ow[idx])
    separated = np.zeros(m, dtype=bool)
    for ang in (np.full(m, eyaw), np.full(m, eyaw + 0.5 * math.pi), oyaw[idx], oyaw[idx] + 0.5 * math.pi):
        ax, ay = np.cos(ang)[:, None], np.sin(ang)[:, None]
        pe = ecx * ax + ecy * ay
        po = ocx * ax + ocy * ay
        separated |= (pe.max(axis=1) < po.min(axis=1)) | (po.max(axis=1) < pe.min(axis=1))
    out[idx] = ~separated
    return out


def route_stop_line_m(route: Route) -> float | None:
    """Arc length of the stop line of the route's junction (the conventional planner's), or None."""
    return getattr(ConventionalPlanner(route), "s_stop_line_m", None)


def start_s(route: Route, range_centre: tuple[float, float], config: EnvConfig,
            s_stop_line_m: float | None = None) -> float:
    """Arc length of the fast mode's start on ``route``: ``start_before_m`` before the range entry,
    and at least ``start_before_stop_line_m`` before ``s_stop_line_m`` when both are given; not
    before the route's first point. One definition for the env and the networked world's replay rule."""
    s_enter, _ = range_crossings(route, range_centre, config.local_range_m)
    s = s_enter - config.start_before_m
    if config.start_before_stop_line_m is not None and s_stop_line_m is not None:
        s = min(s, float(s_stop_line_m) - config.start_before_stop_line_m)
    return max(s, float(route.s_m[0]))


def range_centre(intersection: Any, reference: str = DEFAULT_RANGE_REFERENCE) -> tuple[float, float]:
    """The centre of a twin's local driving range, RSU frame (m): the one rule for the fast mode's
    episode, the networked world's pass, the CAV's mode switch and a bundle's manifest.

    ``intersection``: the world's ``IntersectionInfo`` (anything with ``centre_rsu``), or what names a
    twin (``1``, ``"intersection-2"``, a profile path or twin folder: its profile and built network are
    read). ``reference``: ``"centre"`` the junction centre (``centre_rsu``), ``"rsu"`` the RSU (0, 0).
    """
    if reference not in RANGE_REFERENCES:
        raise EnvError(f"range_reference {reference!r} is not allowed; allowed: {', '.join(RANGE_REFERENCES)}")
    if reference == "rsu":
        return (0.0, 0.0)
    centre = getattr(intersection, "centre_rsu", None)
    if centre is None:
        profile = load_twin_profile(resolve_intersection(intersection))
        centre = intersection_info(profile, profile_network(profile)).centre_rsu
    return (float(centre[0]), float(centre[1]))


def local_range_facts(intersection: Any, config: EnvConfig | None = None) -> dict[str, Any]:
    """What a bundle's manifest records of the local range its training evaluation drove
    (``evaluation.local_range``): reference, radius and centre (RSU frame), so that an agent trained
    in another range is named as such."""
    cfg = config or EnvConfig()
    cx, cy = range_centre(intersection, cfg.range_reference)
    return {"reference": cfg.range_reference, "radius_m": float(cfg.local_range_m),
            "centre_rsu_m": [round(cx, 3), round(cy, 3)]}


def range_crossings(route: Route, centre: tuple[float, float], radius: float) -> tuple[float, float]:
    """Arc lengths where the route's centreline first enters and last leaves the circle."""
    d = np.hypot(route.centreline[:, 0] - centre[0], route.centreline[:, 1] - centre[1])
    inside = d <= radius
    if not inside.any():
        raise EnvError(f"route {route.name} never enters the local range ({radius:g} m around "
                       f"({centre[0]:.1f}, {centre[1]:.1f}) in the RSU frame)")
    i0 = int(np.argmax(inside))
    i1 = len(inside) - 1 - int(np.argmax(inside[::-1]))
    s = route.s_m

    def cross(a: int, b: int) -> float:  # linear interpolation of the crossing between points a and b
        if a == b or not (0 <= a < len(s) and 0 <= b < len(s)):
            return float(s[max(0, min(a, len(s) - 1))])
        da, db = d[a] - radius, d[b] - radius
        t = da / (da - db) if da != db else 0.0
        return float(s[a] + t * (s[b] - s[a]))

    s_in = cross(i0 - 1, i0) if i0 > 0 else float(s[0])
    s_out = cross(i1, i1 + 1) if i1 < len(s) - 1 else float(s[-1])
    return s_in, s_out


# ----------------------------------------------------------------------------- starts and passes

def start_search(seed: int, episode_seed: int, density: str, traffic, config: EnvConfig,
                 dt: float = FRAME_PERIOD_S) -> tuple[float, str | None]:
    """(frame time the start search of ``episode_seed`` begins, wanted density class or None).

    Shared by the fast mode (``LocalDrivingEnv.prepare``) and the networked loop's world
    process, so that run *k* of a cell starts its search at the same traffic time in both."""
    cfg = config
    rng = np.random.default_rng([int(seed), int(episode_seed), 0x57A27])
    if density == "mixed":
        cycle = traffic.mixed_cycle
        level = cycle[int(episode_seed) % len(cycle)]
        block = traffic.mixed_block_s
        slack = max(0.0, block - cfg.settle_s - cfg.max_start_search_s)
        t = (int(episode_seed) % len(cycle)) * block + cfg.settle_s + float(rng.uniform(0.0, slack))
    else:
        level = density
        t = cfg.settle_s + float(rng.uniform(0.0, cfg.start_window_s)) if cfg.start_window_s > 0 else cfg.settle_s
    if cfg.start_times_s is not None:
        t = cfg.start_times_s[int(episode_seed) % len(cfg.start_times_s)]
    return round(t / dt) * dt, (level if cfg.match_density else None)


def start_blockers(gt: GroundTruthFrame, pose: tuple[float, float, float], config: EnvConfig) -> np.ndarray:
    """(N,) bool: the objects that keep the start spot from being free: a vehicle (anything but a
    pedestrian) within ``start_clearance_m`` of the ego's start pose, or any object on its box (+1 m)."""
    x0, y0, h0 = pose
    if not len(gt):
        return np.zeros(0, dtype=bool)
    near = (gt.category != _PEDESTRIAN) & (np.hypot(gt.x - x0, gt.y - y0) < config.start_clearance_m)
    return near | boxes_overlap((x0, y0, h0, config.ego_length_m + 2.0, config.ego_width_m + 2.0),
                                gt.x, gt.y, gt.yaw, gt.length, gt.width)


def start_is_clear(gt: GroundTruthFrame, pose: tuple[float, float, float], config: EnvConfig) -> bool:
    """No vehicle within ``start_clearance_m`` of the ego's start pose and no object on its box (+1 m)."""
    return not start_blockers(gt, pose, config).any()


def find_start(world: SumoWorld | ReplayWorld, seed: int, episode_seed: int, density: str,
               pose: tuple[float, float, float], config: EnvConfig,
               rule_pose: tuple[float, float, float] | None = None) -> dict[str, Any]:
    """Run ``world`` forward to episode ``episode_seed``'s start and stop there (no snapshot).

    The networked loop's form of ``LocalDrivingEnv.prepare`` for one seed: from
    ``start_search``'s time, step until the density class of the objects in the intersection
    area is the one asked for and ``pose`` is free, or ``max_start_search_s`` has passed.
    Returns what ``LocalDrivingEnv.start_info`` returns.

    A ``ReplayWorld`` goes to the frame after the start ``replay_starts`` picks (judged at
    ``rule_pose``, default ``pose``: the networked world passes the fast mode's start spot, so that
    both modes start run *k* at the same log frame), with the objects on ``pose`` left out."""
    if isinstance(world, ReplayWorld):
        st = replay_starts(world, seed, [episode_seed], density, rule_pose or pose, config, ego_pose=pose)[
            int(episode_seed)]
        world.seek(st.frame + 1)
        world.exclude_tracks(st.excluded)
        return replay_start_info(world, st)
    t, wanted = start_search(seed, episode_seed, density, world.profile.traffic, config, world.step_s)
    if t > world.time_s + 1e-9:
        world.advance(t - world.time_s)
    deadline = world.time_s + config.max_start_search_s
    while True:
        gt = world.step()
        count = world.objects_in_area(gt)
        klass = density_class(count)
        ok = start_is_clear(gt, pose, config) and (wanted is None or wanted == klass)
        if ok or gt.t >= deadline - 1e-9:
            return {"start_time_s": round(world.time_s, 9), "objects_in_area": count, "density_class": klass,
                    "matched": bool(ok)}


def _replay_span(world: ReplayWorld, config: EnvConfig) -> tuple[int, int]:
    """(first, last) replay frame an episode may start at: after ``settle_s`` (the tracker's start),
    with room for the longest approach and episode before the log ends."""
    dt = world.step_s
    lo = int(round(config.settle_s / dt))
    need = int(math.ceil((config.max_approach_s + config.max_episode_s) / dt - 1e-9)) + 2
    hi = world.n_frames - 1 - need
    if hi < lo:
        raise EnvError(f"{world.log_path}: {world.duration_s:g} s of log; a replay episode needs settle_s + "
                       f"max_approach_s + max_episode_s + 0.2 s = {config.settle_s + (need + 1) * dt:g} s")
    return lo, hi


def on_start_spot(gt: GroundTruthFrame, pose: tuple[float, float, float], config: EnvConfig) -> tuple[str, ...]:
    """Ids of the objects whose box overlaps the ego's start box grown by 1 m (``start_is_clear``'s box)."""
    x0, y0, h0 = pose
    hit = boxes_overlap((x0, y0, h0, config.ego_length_m + 2.0, config.ego_width_m + 2.0), gt.x, gt.y, gt.yaw,
                        gt.length, gt.width)
    return tuple(sorted(gt.sumo_id[i] for i in np.flatnonzero(hit)))


def replay_starts(world: ReplayWorld, seed: int, episode_seeds, density: str, pose: tuple[float, float, float],
                  config: EnvConfig, ego_pose: tuple[float, float, float] | None = None) -> dict[int, _Start]:
    """The start rule on a log's frames (see the module docstring), for each of ``episode_seeds``:
    the eligible frames (the wanted class, ``pose`` free) and episode seed *k*'s pick among them.
    ``ego_pose`` (default ``pose``) is where the ego appears: the objects on it at the next frame
    are the ones left out. The networked world judges the rule at the fast mode's spot and places
    its ego at its own (``find_start``), so run *k* starts at the same log frame in both modes."""
    lo, hi = _replay_span(world, config)
    counts = world.area_counts
    classes = np.full(len(counts), "", dtype=object)
    for name, a, b in DENSITY_CLASSES:
        classes[(counts >= a) & (counts <= b)] = name
    rel, rows = world.rows()
    blocked = np.bincount(rel[start_blockers(rows, pose, config)], minlength=world.n_frames) > 0
    cycle = world.profile.traffic.mixed_cycle
    frames = np.arange(lo, hi + 1)
    free = frames[~blocked[lo:hi + 1]]
    u0 = float(np.random.default_rng([int(seed), 0x5E91A7]).random())
    out: dict[int, _Start] = {}
    for k in (int(v) for v in episode_seeds):
        wanted = (cycle[k % len(cycle)] if density == "mixed" else density) if config.match_density else None
        of_class = frames if wanted is None else frames[classes[lo:hi + 1] == wanted]
        eligible = free if wanted is None else free[classes[free] == wanted]
        pool = eligible if len(eligible) else (of_class if len(of_class) else frames)
        if config.start_times_s is not None:
            t0 = min(max(int(round(config.start_times_s[k % len(config.start_times_s)] / world.step_s)), lo), hi)
            later = pool[pool >= t0]
            i = int(later[0] if len(later) else pool[0])
        else:  # episode k at quantile frac(u0 + k / golden ratio) of the pool: seeds spread over the log
            i = int(pool[min(int(((u0 + k * _GOLDEN) % 1.0) * len(pool)), len(pool) - 1)])
        out[k] = _Start(None, int(counts[i]), density_class(int(counts[i])), bool(len(eligible)), frame=i,
                        eligible=int(len(eligible)),
                        excluded=on_start_spot(world.frame_at(i + 1), ego_pose or pose, config))
    return out


def replay_start_info(world: ReplayWorld, st: _Start) -> dict[str, Any]:
    """``start_info``'s dict of a replay start."""
    return {"start_time_s": round((st.frame + 1) * world.step_s, 9), "objects_in_area": st.objects_in_area,
            "density_class": st.density_class, "matched": st.matched, "traffic": "replay",
            "log_frame": world.frame_first + st.frame, "log_t": world.log_time(st.frame),
            "eligible_frames": st.eligible, "excluded_tracks": list(st.excluded)}


def truth_objects(gt: GroundTruthFrame, sensor_range_m: float) -> np.ndarray:
    """(N, 9) states of the ground-truth objects within the RSU's sensor range (``truth`` perception)."""
    r = float(sensor_range_m)
    keep = gt.x * gt.x + gt.y * gt.y <= r * r
    return np.column_stack([gt.category.astype(float), gt.length, gt.width, gt.x, gt.y, gt.yaw, gt.v,
                            gt.v_lon, gt.v_lat])[keep]


#: at a first contact below this speed the ego was standing: the object drove into it, m/s
PASSIVE_EGO_SPEED_MPS = 0.5


def drove_into_ego(state: BicycleState, gt: GroundTruthFrame, i: int) -> bool:
    """Did object ``i`` of ``gt`` drive into the ego at this first contact? Yes when the ego was
    standing (|v| < ``PASSIVE_EGO_SPEED_MPS``), or when the object's centre is behind the ego's and
    it moves faster than the ego along the ego's heading (a rear-end by a follower). A rule of
    thumb, not a blame: it separates the non-reactive replay's objects running into the ego from
    the ego running into them."""
    if abs(state.v) < PASSIVE_EGO_SPEED_MPS:
        return True
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    behind = (gt.x[i] - state.x) * c + (gt.y[i] - state.y) * s < 0.0
    return bool(behind and gt.v[i] * math.cos(gt.yaw[i] - state.yaw) > state.v)


class PassMeter:
    """The KPIs of one pass through the local range, one 0.1 s step at a time.

    One definition for both modes: ``LocalDrivingEnv`` (fast mode) feeds it what its ego
    perceives; the world process of the networked loop feeds it the ground truth within the
    RSU's sensor range, whatever the CAV itself perceived, so the KPIs measure what happened,
    not what the CAV believed. A step: the observation of the ego among ``objects``, the
    paper's reward on it, the TTC to the LF / MF / RF objects (a near miss when it drops below
    ``near_miss_ttc_s``), box overlaps with every ground-truth object (a collision, counted once
    per object), and the end of the pass: leaving the range (``completed`` when at the route's
    end, within a lane width of it), ``max_episode_s`` (``timed_out``) or, with
    ``stop_on_collision``, the first collision.
    """

    def __init__(self, route: Route, range_centre: tuple[float, float], s_exit_m: float, lane_width_m: float,
                 reward_cfg: RewardConfig, config: EnvConfig, inside_at_start: bool = True) -> None:
        self.route = route
        self.range_centre = (float(range_centre[0]), float(range_centre[1]))
        self.s_exit_m = float(s_exit_m)
        self.lane_width_m = float(lane_width_m)
        # v_max of r_effi: the route's speed limit when the profile says "route" (testbed.rl.reward)
        self.reward_cfg = reward_cfg.for_route(route)
        self.config = config
        self.steps = 0
        self.sums = np.zeros(4)  # total, safety, effi, dev
        self.min_ttc = math.inf
        self.near_misses = 0
        self.hit: set[str] = set()
        #: of ``hit``: the objects that drove into the ego (``drove_into_ego`` at the first contact)
        self.passive: set[str] = set()
        self.sumo_hit: set[str] = set()
        self.completed = False
        self.timed_out = False
        self.done = False
        self.s_m = math.nan
        self.lateral_m = math.nan
        self._below = False
        self._was_inside = bool(inside_at_start)

    def inside(self, x: float, y: float) -> bool:
        return math.hypot(x - self.range_centre[0], y - self.range_centre[1]) <= self.config.local_range_m

    def step(self, state: BicycleState, gt: GroundTruthFrame, objects: np.ndarray,
             sumo_collisions=()) -> tuple[np.ndarray, RewardTerms, bool, dict[str, Any]]:
        """Account one step after the ego moved to ``state`` and the world stepped to ``gt``."""
        cfg = self.config
        self.steps += 1
        self.s_m, self.lateral_m = self.route.project(state.x, state.y)
        ego = state_vector(state, cfg.ego_length_m, cfg.ego_width_m, _CAR, cfg.l_base_m)
        obs = encode_observation(ego, objects, max_range_m=cfg.observation_range_m)
        terms = reward_from_observation(obs, self.route.direction, abs(self.lateral_m), self.lane_width_m,
                                        self.reward_cfg)
        self.sums += (terms.total, terms.safety, terms.effi, terms.dev)
        ttc = min(terms.tau_lf, terms.tau_mf, terms.tau_rf)
        self.min_ttc = min(self.min_ttc, ttc)
        below = ttc < cfg.near_miss_ttc_s
        if below and not self._below:
            self.near_misses += 1
        self._below = below
        hit = boxes_overlap((state.x, state.y, state.yaw, cfg.ego_length_m, cfg.ego_width_m), gt.x, gt.y, gt.yaw,
                            gt.length, gt.width)
        new_idx = [i for i in np.flatnonzero(hit) if gt.sumo_id[i] not in self.hit]
        new_hits = [gt.sumo_id[i] for i in new_idx]
        self.hit.update(new_hits)
        self.passive.update(gt.sumo_id[i] for i in new_idx if drove_into_ego(state, gt, i))
        self.sumo_hit.update(sumo_collisions)
        inside = self.inside(state.x, state.y)
        done = False
        if self._was_inside and not inside:
            done = True
            self.completed = (self.s_m >= self.s_exit_m - cfg.completion_tolerance_m
                              and abs(self.lateral_m) <= self.lane_width_m)
        self._was_inside = self._was_inside or inside
        if not done and self.steps * FRAME_PERIOD_S >= cfg.max_episode_s - 1e-9:
            done = True
            self.timed_out = True
        if cfg.stop_on_collision and self.hit:
            done = True
        self.done = done
        info = {"t": gt.t, "step": self.steps, "inside": inside, "s_m": self.s_m, "lateral_m": self.lateral_m,
                "ttc_s": ttc, "new_collisions": new_hits, "collisions": len(self.hit), "objects": len(objects),
                "completed": self.completed, "timed_out": self.timed_out}
        return obs, terms, done, info

    def kpis(self) -> dict[str, Any]:
        """The pass's KPIs so far (``EpisodeResult``'s driving fields)."""
        mean = self.sums / max(self.steps, 1)
        return {"steps": self.steps, "normalized_reward": float(mean[0]), "mean_safety": float(mean[1]),
                "mean_effi": float(mean[2]), "mean_dev": float(mean[3]),
                "travel_time_s": round(self.steps * FRAME_PERIOD_S, 9), "min_ttc_s": float(self.min_ttc),
                "collisions": len(self.hit), "collided_with": tuple(sorted(self.hit)),
                "near_misses": self.near_misses, "completed": self.completed, "timed_out": self.timed_out,
                "sumo_collisions": len(self.sumo_hit), "passive_collisions": len(self.passive)}


# ----------------------------------------------------------------------------- the environment

Policy = Callable[[np.ndarray], Any]


class LocalDrivingEnv:
    """An ego on ``route`` at ``intersection`` among SUMO's human traffic (see the module docstring).

    ``route``: default ``default_route(intersection)``; ``density``: the world's demand
    (``low`` / ``middle`` / ``high`` / ``mixed``); ``seed``: the world's traffic seed (demand
    and SUMO), episode seeds pick starts in that traffic; ``reward_cfg``: default
    ``load_reward_config("default")``.

    ``traffic``: ``reactive`` (SUMO) or ``replay`` (``log``, a recorded object log of this
    intersection; default the cached recording of world seed ``seed``, made on first use). In
    replay, ``density`` is the class the starts wait for and ``seed`` seeds the starts (and
    names the default log).
    """

    def __init__(self, intersection: int | str, route: Route | None = None, density: str = "mixed", seed: int = 0,
                 reward_cfg: RewardConfig | None = None, config: EnvConfig = EnvConfig(),
                 backend: str = "libsumo", traffic: str = "reactive", log: str | None = None) -> None:
        self._world: SumoWorld | ReplayWorld | None = None
        self._closed = False
        if density not in DENSITIES:
            raise EnvError(f"density {density!r} is not allowed; allowed: {', '.join(DENSITIES)}")
        if not isinstance(config, EnvConfig):
            raise EnvError(f"config must be an EnvConfig, got {type(config).__name__}")
        if traffic not in TRAFFIC_MODES:
            raise EnvError(f"traffic {traffic!r} is not allowed; allowed: {', '.join(TRAFFIC_MODES)}")
        if traffic == "reactive" and log is not None:
            raise EnvError(f"log {str(log)!r} given with traffic 'reactive': a log is replayed only with "
                           "traffic 'replay'")
        if traffic == "replay" and config.perception != "truth":
            raise EnvError(f"perception {config.perception!r} with traffic 'replay': the log already is what the "
                           "RSU perceived; allowed: truth")
        self.traffic = traffic
        self.intersection_name = intersection
        self.route = route if route is not None else default_route(intersection)
        if self.route.direction not in REWARD_DIRECTIONS:
            raise EnvError(f"route {self.route.name}: direction {self.route.direction!r} has no reward")
        self.density = density
        self.seed = int(seed)
        self.config = config
        self.reward_cfg = (reward_cfg or load_reward_config("default")).for_route(self.route)
        self.dt = FRAME_PERIOD_S
        self.bicycle = KinematicBicycle(l_base_m=config.l_base_m)
        self.planner = ConventionalPlanner(self.route, l_base_m=config.l_base_m, ego_length_m=config.ego_length_m,
                                           ego_width_m=config.ego_width_m)
        try:
            if traffic == "replay":
                self._world = ReplayWorld(intersection, log if log is not None
                                          else ensure_replay_log(intersection, self.seed))
            else:
                self._world = SumoWorld(intersection, density, seed=self.seed, backend=backend, snapshots=True)
            world = self._world
            self.intersection = world.intersection
            self.lane_width_m = float(self.intersection.lane_width_m)
            self.range_centre = range_centre(self.intersection, config.range_reference)
            self.s_enter_m, self.s_exit_m = range_crossings(self.route, self.range_centre, config.local_range_m)
            stop_line = getattr(self.planner, "s_stop_line_m", None)
            self.s_start_m = start_s(self.route, self.range_centre, config, stop_line)
            self.start_pose = self.route.point_at(self.s_start_m)
            v0 = config.initial_speed_mps
            self.initial_speed_mps = float(min(self.route.speed_limit_mps, 20.0 / 3.6) if v0 is None else v0)
            self._base = (world.save_state(world.run_dir / "base.state.xml") if traffic == "reactive" else None)
        except BaseException:
            self.close()
            raise
        self._starts: dict[int, _Start] = {}
        self._perception = None
        self._gt: GroundTruthFrame | None = None
        self._objects = np.zeros((0, 9))
        self._episode_seed: int | None = None
        self._state: BicycleState | None = None
        self._active = False
        self._done = True

    # -- properties -----------------------------------------------------------------------------

    @property
    def world(self) -> SumoWorld | ReplayWorld:
        if self._world is None or self._closed:
            raise EnvError("the environment is closed")
        return self._world

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def state(self) -> BicycleState | None:
        """The ego's bicycle state (RSU frame) after the last step."""
        return self._state

    @property
    def objects(self) -> np.ndarray:
        """(N, 9) states of the other objects the ego perceived at the last step."""
        return self._objects

    @property
    def frame(self) -> GroundTruthFrame | None:
        """The ground truth of the last step (the other objects, RSU frame; in replay, the log's)."""
        return self._gt

    def traffic_info(self) -> dict[str, Any]:
        """Which traffic made this environment's results, for every output: the mode and the world
        seed; in replay also the log, its sha256, seed, density and length."""
        info: dict[str, Any] = {"traffic": self.traffic, "world_seed": self.seed}
        if self.traffic == "replay":
            info |= self.world.info()
        return info

    # -- starts ---------------------------------------------------------------------------------

    def _target(self, episode_seed: int) -> tuple[float, str | None]:
        """(frame time the start search begins, wanted density class or None)."""
        return start_search(self.seed, episode_seed, self.density, self.world.profile.traffic, self.config, self.dt)

    def _start_clear(self, gt: GroundTruthFrame) -> bool:
        return start_is_clear(gt, self.start_pose, self.config)

    def prepare(self, episode_seeds) -> None:
        """Find and snapshot the starts of ``episode_seeds`` not prepared yet (one fast-forward pass)."""
        world = self.world
        todo = sorted({int(k) for k in episode_seeds} - set(self._starts))
        if not todo:
            return
        world.remove_ego()  # the search moves the world away: an episode under way is over
        self._active = False
        self._done = True
        if self.traffic == "replay":
            self._prepare_replay(todo)
            return
        targets = {k: self._target(k) for k in todo}
        order = sorted(todo, key=lambda k: (targets[k][0], k))
        world.load_state(self._base)
        t0 = self._base.frame * self.dt
        pending = list(order)
        active: list[int] = []
        deadline: dict[int, float] = {}
        now = t0  # frame time of the state SUMO is in (the next frame's time)
        max_search = self.config.max_start_search_s
        while pending or active:
            if not active:
                t_next = targets[pending[0]][0]
                if t_next > now + 1e-9:
                    world.advance(t_next - now)
                    now = world.time_s
            gt = world.step()
            t = gt.t
            now = world.time_s
            while pending and targets[pending[0]][0] <= t + 1e-9:
                k = pending.pop(0)
                active.append(k)
                deadline[k] = t + max_search
            count = world.objects_in_area(gt)
            klass = density_class(count)
            clear = self._start_clear(gt)
            snap = None
            for k in list(active):
                wanted = targets[k][1]
                ok = clear and (wanted is None or wanted == klass)
                if ok or t >= deadline[k] - 1e-9:
                    if snap is None:
                        snap = world.save_state(world.run_dir / f"start-{gt.frame}.state.xml")
                    self._starts[k] = _Start(snap, count, klass, ok)
                    active.remove(k)

    def _prepare_replay(self, todo: list[int]) -> None:
        """The start rule on the log's frames (``replay_starts``)."""
        self._starts |= replay_starts(self.world, self.seed, todo, self.density, self.start_pose, self.config)

    def start_info(self, episode_seed: int) -> dict[str, Any]:
        """Where episode ``episode_seed`` starts: frame time, objects in the area, class, matched
        (replay: also the log frame, the log's own t there, how many frames the start was drawn
        from, the recording's tracks left out)."""
        self.prepare([episode_seed])
        st = self._starts[int(episode_seed)]
        if st.frame is not None:
            return replay_start_info(self.world, st)
        return {"start_time_s": st.snapshot.frame * self.dt, "objects_in_area": st.objects_in_area,
                "density_class": st.density_class, "matched": st.matched, "traffic": "reactive"}

    # -- observing ------------------------------------------------------------------------------

    def _ego_vector(self) -> np.ndarray:
        cfg = self.config
        return state_vector(self._state, cfg.ego_length_m, cfg.ego_width_m, _CAR, cfg.l_base_m)

    def _perceive(self, gt: GroundTruthFrame) -> np.ndarray:
        if self.config.perception == "truth":
            return truth_objects(gt, self.intersection.sensor_range_m)
        # the RSU sees the ego too (it occludes and is tracked); its own track is dropped afterwards
        e = self._ego_vector()
        ego_id = self.config.ego_id
        scene = GroundTruthFrame(
            t=gt.t, frame=gt.frame, sumo_id=list(gt.sumo_id) + [ego_id],
            category=np.r_[gt.category, np.int8(_CAR)].astype(np.int8), length=np.r_[gt.length, e[1]],
            width=np.r_[gt.width, e[2]], x=np.r_[gt.x, e[3]], y=np.r_[gt.y, e[4]], yaw=np.r_[gt.yaw, e[5]],
            v=np.r_[gt.v, e[6]], v_lon=np.r_[gt.v_lon, e[7]], v_lat=np.r_[gt.v_lat, e[8]],
            true_direction=np.r_[gt.true_direction, np.int8(UNKNOWN_DIRECTION)].astype(np.int8),
            parked=np.r_[gt.parked, False])
        pf = self._perception.perceive(scene)
        states = pf.state_matrix()
        if len(pf):
            states = states[np.array([sid != ego_id for sid in pf.sumo_id], dtype=bool)]
        return states

    def _observe(self) -> np.ndarray:
        return encode_observation(self._ego_vector(), self._objects, max_range_m=self.config.observation_range_m)

    def _inside(self) -> bool:
        st = self._state
        return math.hypot(st.x - self.range_centre[0], st.y - self.range_centre[1]) <= self.config.local_range_m

    def _advance(self, v_r: float, delta: float) -> GroundTruthFrame:
        self._state = self.bicycle.step(self._state, float(v_r), float(delta), self.dt)
        st = self._state
        self.world.move_ego(st.x, st.y, st.yaw)
        gt = self.world.step()
        self._gt = gt
        self._objects = self._perceive(gt)
        return gt

    # -- episodes -------------------------------------------------------------------------------

    def reset(self, episode_seed: int = 0) -> np.ndarray:
        """Start episode ``episode_seed``: restore its traffic, place the ego, let the planner drive it
        into the range; returns the first observation (36,) float32 of the episode."""
        world = self.world
        k = int(episode_seed)
        self.prepare([k])
        start = self._starts[k]
        if start.frame is not None:
            world.seek(start.frame + 1)  # the frame after the one the start rule judged, as a SUMO snapshot
        else:
            world.load_state(start.snapshot)
        self._active = False
        cfg = self.config
        if cfg.perception == "rsu":
            from testbed.twin.perception import RsuPerception

            self._perception = RsuPerception(world.profile.perception, f"rsu-{world.profile.name}",
                                             np.random.default_rng([self.seed, k, 1]))
        x0, y0, h0 = self.start_pose
        lane = self.route.lanes[0]
        world.add_ego(self.route.edges, depart_pos_m=max(0.0, self.s_start_m + 0.5 * cfg.ego_length_m),
                      length_m=cfg.ego_length_m, width_m=cfg.ego_width_m, ego_id=cfg.ego_id,
                      depart_lane=int(lane.rsplit("_", 1)[1]) if lane.rsplit("_", 1)[-1].isdigit() else "best")
        self._active = True
        self._episode_seed = k
        self._start = start
        self.planner.reset()
        self._state = BicycleState(x0, y0, h0, self.initial_speed_mps)
        world.move_ego(x0, y0, h0)
        if start.excluded:
            # the recording's own vehicle where the ego appears is taken for the ego: left out of the episode
            world.exclude_tracks(start.excluded)
        self._gt = world.step()
        self._objects = self._perceive(self._gt)
        self._approach_steps = 0
        max_steps = int(round(cfg.max_approach_s / self.dt))
        while not self._inside() and self._approach_steps < max_steps:
            v_r, delta = self.planner.control(self._state, self._objects, self.dt)
            self._advance(v_r, delta)
            self._approach_steps += 1
        self._t_start = self._gt.t + self.dt
        self._meter = PassMeter(self.route, self.range_centre, self.s_exit_m, self.lane_width_m, self.reward_cfg,
                                cfg, inside_at_start=self._inside())
        self._done = False
        self._obs = self._observe()
        return self._obs

    def step(self, action) -> tuple[np.ndarray, RewardTerms, bool, dict[str, Any]]:
        """Apply ``a = [v_x, v_y, yaw_rate]`` (m/s, m/s, rad/s, RSU frame) for one 0.1 s step.

        Returns ``(obs (36,) float32, RewardTerms of obs, done, info)``; a non-finite action
        component counts as 0.
        """
        a = np.nan_to_num(np.asarray(action, dtype=float).reshape(-1), nan=0.0, posinf=0.0, neginf=0.0)
        if a.shape != (3,):
            raise EnvError(f"action must have 3 values [v_x, v_y, yaw_rate], got shape {np.shape(action)}")
        self._check_running()
        v_r, delta = action_to_control(float(a[0]), float(a[1]), float(a[2]), float(self._state.yaw),
                                       self.config.l_base_m, self.bicycle.max_steer_rad)
        return self.step_control(v_r, delta)

    def step_control(self, v_r: float, delta: float) -> tuple[np.ndarray, RewardTerms, bool, dict[str, Any]]:
        """Apply the control ``(v_r, delta)`` (rear-axle speed m/s, steering rad) for one step."""
        self._check_running()
        gt = self._advance(v_r, delta)
        obs, terms, done, info = self._meter.step(self._state, gt, self._objects, self.world.ego_collisions())
        self._obs = obs
        self._done = done
        info |= {"v_r": float(v_r), "delta": float(delta)}
        return obs, terms, done, info

    def _check_running(self) -> None:
        if self._closed:
            raise EnvError("the environment is closed")
        if self._done:
            raise EnvError("the episode is over (or was never started): call reset(episode_seed)")

    def result(self, inference_ms: list[float] | None = None, wall_s: float = 0.0) -> EpisodeResult:
        """The KPIs of the current (or just finished) episode."""
        inf = inference_ms or [0.0]
        return EpisodeResult(
            episode_seed=int(self._episode_seed), **self._meter.kpis(), approach_steps=self._approach_steps,
            start_time_s=round(self._t_start, 9), start_objects_in_area=int(self._start.objects_in_area),
            start_density_class=self._start.density_class, traffic=self.traffic, inference_ms_mean=float(np.mean(inf)),
            inference_ms_max=float(np.max(inf)), wall_s=float(wall_s))

    def run_episode(self, policy: Policy | ConventionalPlanner, episode_seed: int = 0) -> EpisodeResult:
        """Drive one episode with ``policy`` (obs (36,) -> action (3,)) or a ``ConventionalPlanner``."""
        t0 = time.perf_counter()
        obs = self.reset(episode_seed)
        is_planner = isinstance(policy, ConventionalPlanner) or (hasattr(policy, "control")
                                                                 and hasattr(policy, "reset"))
        if is_planner:
            policy.reset()
        times: list[float] = []
        clock = time.perf_counter
        done = False
        while not done:
            if is_planner:
                c0 = clock()
                v_r, delta = policy.control(self._state, self._objects, self.dt)
                times.append((clock() - c0) * 1e3)
                obs, _, done, _ = self.step_control(v_r, delta)
            else:
                c0 = clock()
                action = policy(obs)
                times.append((clock() - c0) * 1e3)
                obs, _, done, _ = self.step(action)
        return self.result(times, time.perf_counter() - t0)

    # -- closing --------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop SUMO and remove its run folder; safe to call more than once."""
        self._closed = True
        self._done = True
        world, self._world = self._world, None
        if world is not None:
            world.close()

    def __enter__(self) -> LocalDrivingEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


# ----------------------------------------------------------------------------- evaluation callback

_CACHE: dict[tuple, LocalDrivingEnv] = {}


def close_cached_envs() -> None:
    """Close the environment ``evaluate_policy`` keeps between calls."""
    while _CACHE:
        _, env = _CACHE.popitem()
        env.close()


atexit.register(close_cached_envs)


def _cached_env(intersection: int | str, direction: str, density: str, seed: int,
                config: EnvConfig, route_name: str | None = None, traffic: str = DEFAULT_EVAL_TRAFFIC
                ) -> LocalDrivingEnv:
    key = (str(intersection), direction, route_name, density, int(seed), config, traffic)
    env = _CACHE.get(key)
    if env is not None and not env.closed:
        return env
    if traffic not in TRAFFIC_MODES:  # refused before the cached world closes
        raise EnvError(f"traffic {traffic!r} is not allowed; allowed: {', '.join(TRAFFIC_MODES)}")
    route = resolve_route(intersection, route_name, direction)  # a bad name is refused before the world closes
    close_cached_envs()  # libsumo: one world per process
    env = LocalDrivingEnv(intersection, route=route, density=density, seed=seed, config=config, traffic=traffic)
    _CACHE[key] = env
    return env


def evaluate_policy(act: Policy, intersection: int | str, direction: str = "right", episodes: int = 5,
                    seed: int = 0, density: str = "mixed", env: LocalDrivingEnv | None = None,
                    config: EnvConfig | None = None, route: str | None = None,
                    traffic: str = DEFAULT_EVAL_TRAFFIC) -> dict[str, Any]:
    """Run ``episodes`` episodes (episode seeds 0..episodes-1) of ``act`` and average their KPIs.

    ``route``: the route's key (``S2C-right``, ``LaneMap.route_named``); without it the route of
    ``direction`` from the intersection's default approach (``testbed.rl.lanes.resolve_route``).
    ``traffic``: ``replay`` (default, the paper's HiL: the cached recording of world ``seed``
    replayed around the ego, non-reactive) or ``reactive`` (SUMO's drivers). Training evaluates
    an agent on the traffic the HiL matrix will judge it on, with another world seed (< 1000).

    The TD3+BC evaluation callback: ``normalized_reward`` (mean over episodes of the mean per-step
    reward) and ``normalized_reward_sd`` (population sd over episodes), the means of the other
    KPIs, the traffic that made them (``traffic``) and the per-episode results (``episodes_detail``).
    Without ``env`` the environment is kept between calls (one per process, replaced when the
    arguments change); with ``env`` its intersection, route, density, seed and traffic are used and
    the other arguments ignored.
    """
    if episodes < 1:
        raise EnvError(f"episodes {episodes!r}: allowed: >= 1")
    if env is None:
        env = _cached_env(intersection, direction if route is None else None, density, seed, config or EnvConfig(),
                          route, traffic)
    env.prepare(range(episodes))
    results = [env.run_episode(act, k) for k in range(episodes)]
    rewards = np.array([r.normalized_reward for r in results])
    completed = [r for r in results if r.completed]
    out = {
        "normalized_reward": float(rewards.mean()),
        "normalized_reward_sd": float(rewards.std()),
        "safety": float(np.mean([r.mean_safety for r in results])),
        "effi": float(np.mean([r.mean_effi for r in results])),
        "dev": float(np.mean([r.mean_dev for r in results])),
        "travel_time_s": float(np.mean([r.travel_time_s for r in completed])) if completed else math.nan,
        "completed_rate": len(completed) / len(results),
        "timed_out_rate": float(np.mean([r.timed_out for r in results])),
        "collisions": float(np.mean([r.collisions for r in results])),
        "near_misses": float(np.mean([r.near_misses for r in results])),
        "min_ttc_s": float(min(r.min_ttc_s for r in results)),
        "steps": int(sum(r.steps for r in results)),
        "inference_ms_mean": float(np.mean([r.inference_ms_mean for r in results])),
        "episodes": len(results),
        "route": env.route.key,
        "traffic": env.traffic,
        "episodes_detail": [r.to_dict() for r in results],
    }
    return out
