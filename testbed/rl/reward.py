"""The paper's reward, r = alpha_safety r_safety + alpha_effi r_effi + alpha_dev r_dev (eq. 6).

Terms (Sec. III "Reward"; every function is vectorised over leading axes):

- :func:`ttc` (eq. 7): tau = |d| / (|v| cos theta) for theta in [0, pi/2), +inf for theta in
  [pi/2, pi], with ``d = p_obj - p_ego`` (m) and ``v = v_ego - v_obj`` (m/s, the closing velocity),
  theta the angle between them; computed as the equal ``|d|^2 / (d . v)`` when ``d . v > 0``. Zero
  relative speed and an exactly abeam object (d . v = 0) give +inf; coincident centres (|d| = 0) give 0.
  Distances are between centre points, as in the paper (``distance: centre``).
- :func:`safety_reward` (eq. 8): ``sum_i beta_i min(tau_i, tau_thr) / tau_thr`` over LF, MF, RF, with
  the betas of the ego's movement (straight / left / right) and tau_thr = 3 s (Japanese rule).
- :func:`efficiency_reward`: ``v / v_max`` up to the limit, ``-(v - v_max) / v_max`` past it. v_max
  is "the speed limit" (the paper): ``v_max_kmh: route`` (the default) takes it from the SUMO
  network, the speed limit of the movement's route (the lower of its approach and exit lanes':
  20 km/h everywhere at #1, the paper's test field; 30 km/h on #2's turns, 40 km/h on its main-road
  straights); a number fixes one v_max for every route. Note the paper's step from +1 to 0 at v = v_max.
- :func:`deviation_reward`: ``1 - 2 Delta / w`` (Delta: lateral distance from the lane centreline, m;
  w: lane width, m). 1 on the centreline, 0 at the lane edge, negative beyond; not clipped (paper).

When: the reward of a transition (o_t, a_t, o_{t+1}) is computed on o_{t+1}, the state the action led
to (the paper writes r(o_t, a_t, o_{t+1}); all three terms are properties of a state, and the one the
action is responsible for is the next one). :func:`reward_from_observation` therefore takes o_{t+1}
and Delta at t+1.

Profile (``profiles/rl/reward.yaml``, :func:`load_reward_config`)::

    alpha: {safety: 0.5, effi: 0.3, dev: 0.2}
    beta:                                  # per area LF, MF, RF, by the ego's movement
      straight: {LF: 0.2, MF: 0.6, RF: 0.2}   # MF > LF = RF
      left:     {LF: 0.5, MF: 0.3, RF: 0.2}   # LF > MF > RF
      right:    {LF: 0.2, MF: 0.3, RF: 0.5}   # RF > MF > LF (mirror of left)
    tau_thr_s: 3.0
    v_max_kmh: route                       # or a number (km/h)
    distance: centre

Unknown keys are errors (testbed.config.Reader). The weights' values are this testbed's: the paper
fixes only the beta orderings, checked on load (:func:`beta_orderings`):

- The paper (Japan, left-hand traffic) states two: a left turn ``LF > MF > RF`` ("its expected
  trajectory is in the LF region") and straight ``MF > LF = RF``.
- A right turn: its expected trajectory is in the RF region, so by the paper's own reason
  ``RF > MF > LF``, the mirror image of the left turn. In left-hand traffic the right turn is the
  one that crosses the oncoming lanes, and those lie to the ego's right front too: the oncoming
  traffic it must yield to is in RF, which only strengthens RF first. In right-hand traffic the
  left turn is the crossing one (oncoming lanes to the left front: LF first, the same ordering).
- So the traffic side decides which turn crosses oncoming traffic (:func:`crossing_turn`), not
  the orderings: they come out the same on both sides, and ``beta_orderings(side)`` says why per
  movement. A profile whose right-turn betas copy the left turn's is refused on either side.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from testbed.config import Reader, read_yaml, resolve_profile
from testbed.errors import ProfileError, UserError
from testbed.rl.observation import AREAS, EMPTY_CATEGORY, OBS_DIM, SLOTS, STATE_DIM, V_LAT, V_LON, YAW, C, V, X, Y

REWARD_DIRECTIONS = ("straight", "left", "right")
DISTANCE_MEASURES = ("centre",)
TRAFFIC_SIDES = ("left", "right")
#: ``v_max_kmh: route``: r_effi's v_max is the speed limit of the movement's route (SUMO network)
V_MAX_FROM_ROUTE = "route"
KMH = 1.0 / 3.6  # m/s per km/h
_TURN_SIDE_FIRST = {"left": "LF > MF > RF", "right": "RF > MF > LF"}


def crossing_turn(traffic_side: str) -> str:
    """The turn that crosses the oncoming lanes: ``right`` in left-hand traffic (the paper's Japan),
    ``left`` in right-hand traffic."""
    if traffic_side not in TRAFFIC_SIDES:
        raise UserError(f"traffic side {traffic_side!r} is not allowed; allowed: {', '.join(TRAFFIC_SIDES)}")
    return "right" if traffic_side == "left" else "left"


def beta_orderings(traffic_side: str = "left") -> dict[str, tuple[str, str]]:
    """``{direction: (ordering of beta LF, MF, RF, why)}`` for ``traffic_side`` (see the module doc).

    Straight and the kerb-side turn are the paper's statements (its left turn is Japan's kerb-side
    turn); the crossing turn is derived: its path and the oncoming lanes it crosses both lie on
    the side it turns to, so that side's front area comes first, as for the kerb-side turn."""
    crossing = crossing_turn(traffic_side)
    kerb = "left" if crossing == "right" else "right"
    return {
        "straight": ("MF > LF = RF", "the paper: a straight-moving vehicle's path is in MF"),
        kerb: (_TURN_SIDE_FIRST[kerb], f"kerb-side turn in {traffic_side}-hand traffic: the path is in "
               f"{kerb[0].upper()}F (the paper's left turn in Japan, mirrored when the turn is to the right)"),
        crossing: (_TURN_SIDE_FIRST[crossing], f"crossing turn in {traffic_side}-hand traffic: the path and the "
                   f"oncoming lanes it crosses are both in {crossing[0].upper()}F (derived, mirror of the paper's "
                   "left turn)"),
    }


#: how each direction's betas must be ordered (LF, MF, RF); the same on both traffic sides (see beta_orderings)
BETA_ORDERING = {d: beta_orderings("left")[d][0] for d in REWARD_DIRECTIONS}


def _ordering_ok(ordering: str, lf: float, mf: float, rf: float) -> bool:
    if ordering == "MF > LF = RF":
        return mf > lf and math.isclose(lf, rf, rel_tol=1e-9, abs_tol=1e-12)
    if ordering == "LF > MF > RF":
        return lf > mf > rf
    if ordering == "RF > MF > LF":
        return rf > mf > lf
    return False


def _v_max_ok(v: Any) -> bool:
    return v == V_MAX_FROM_ROUTE or (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
                                     and math.isfinite(v))


def reward_problem(values: Mapping[str, Any], traffic_side: str | None = None) -> tuple[str, str] | None:
    """The first problem of a reward configuration as (key path, message), or None when it is valid.

    ``values``: the fields of :class:`RewardConfig`. Shared by the dataclass and the profile loader.
    ``traffic_side``: check the beta orderings of that side (:func:`beta_orderings`); None: of both.
    """
    for key in ("alpha_safety", "alpha_effi", "alpha_dev"):
        v = values[key]
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            return f"alpha.{key.split('_', 1)[1]}", f"{v!r} is not allowed; allowed: a finite number >= 0"
    for d in REWARD_DIRECTIONS:
        b = values[f"beta_{d}"]
        if len(b) != 3:
            return f"beta.{d}", f"expected three weights (LF, MF, RF), got {len(b)}"
        for area, v in zip(AREAS, b):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                return f"beta.{d}.{area}", f"{v!r} is not allowed; allowed: a finite number >= 0"
        for side in (TRAFFIC_SIDES if traffic_side is None else (traffic_side,)):
            ordering, why = beta_orderings(side)[d]
            if not _ordering_ok(ordering, *b):
                return (f"beta.{d}", f"the ordering {ordering} ({why}) does not hold for LF={b[0]:g}, "
                                     f"MF={b[1]:g}, RF={b[2]:g}")
    if not (isinstance(values["tau_thr_s"], (int, float)) and values["tau_thr_s"] > 0
            and math.isfinite(values["tau_thr_s"])):
        return "tau_thr_s", f"{values['tau_thr_s']!r} is not allowed; allowed: > 0 (seconds)"
    if not _v_max_ok(values["v_max_kmh"]):
        return "v_max_kmh", (f"{values['v_max_kmh']!r} is not allowed; allowed: {V_MAX_FROM_ROUTE!r} (the route's "
                             "speed limit from the network) or a number > 0 (km/h)")
    if values["distance"] not in DISTANCE_MEASURES:
        return "distance", f"{values['distance']!r} is not allowed; allowed: {', '.join(DISTANCE_MEASURES)}"
    return None


@dataclass(frozen=True)
class RewardConfig:
    """The reward's weights and limits (defaults: ``profiles/rl/reward.yaml``'s, but v_max, which the
    profile takes from the route; the paper gives no numbers for alpha and beta, only the beta orderings)."""

    #: weight of r_safety (safety first: half of the total weight)
    alpha_safety: float = 0.5
    #: weight of r_effi
    alpha_effi: float = 0.3
    #: weight of r_dev
    alpha_dev: float = 0.2
    #: betas (LF, MF, RF) for a straight-moving ego: MF > LF = RF
    beta_straight: tuple[float, float, float] = (0.2, 0.6, 0.2)
    #: betas (LF, MF, RF) for a left-turning ego: LF > MF > RF
    beta_left: tuple[float, float, float] = (0.5, 0.3, 0.2)
    #: betas (LF, MF, RF) for a right-turning ego: RF > MF > LF
    beta_right: tuple[float, float, float] = (0.2, 0.3, 0.5)
    #: TTC threshold, s (the paper: 3 s, Japanese traffic rule)
    tau_thr_s: float = 3.0
    #: speed limit for r_effi, km/h, or "route" (the default profile's): the speed limit of the movement's
    #: route in the SUMO network (20 km/h at #1, the paper's test field; 30 / 40 km/h at #2), set by
    #: ``for_route``; the dataclass's default is #1's 20 km/h, for a config used without a network
    v_max_kmh: float | str = 20.0
    #: how the relative distance is measured: between centre points (the paper's Fig. 4)
    distance: str = "centre"

    def __post_init__(self) -> None:
        for d in REWARD_DIRECTIONS:
            object.__setattr__(self, f"beta_{d}", tuple(float(x) for x in getattr(self, f"beta_{d}")))
        problem = reward_problem(asdict(self))
        if problem:
            raise ValueError(f"RewardConfig: {problem[0]}: {problem[1]}")

    @property
    def v_max_from_route(self) -> bool:
        """True when v_max is the route's speed limit (``v_max_kmh: route``), still to be resolved."""
        return self.v_max_kmh == V_MAX_FROM_ROUTE

    @property
    def v_max_mps(self) -> float:
        """The speed limit in m/s; a UserError while it is still "route" (resolve with ``for_route``)."""
        if self.v_max_from_route:
            raise UserError("reward: v_max_kmh is 'route' (the route's speed limit): resolve it with "
                            "RewardConfig.for_route(route), or pass v_max_mps to reward_from_observation")
        return float(self.v_max_kmh) * KMH

    def for_route(self, route: Any) -> RewardConfig:
        """This config with v_max the speed limit of ``route`` (a ``testbed.rl.lanes.Route``: its
        ``speed_limit_mps``) when ``v_max_kmh`` is "route"; unchanged when it is a number."""
        if not self.v_max_from_route:
            return self
        return dataclasses.replace(self, v_max_kmh=route_v_max_kmh(route))

    def check_traffic_side(self, traffic_side: str, source: str = "reward profile") -> None:
        """Refuse betas whose orderings do not hold for ``traffic_side`` (:func:`beta_orderings`)."""
        problem = reward_problem(asdict(self), traffic_side)
        if problem:
            raise ProfileError(source, problem[0], problem[1])

    @property
    def beta(self) -> dict[str, tuple[float, float, float]]:
        """``{direction: (beta_LF, beta_MF, beta_RF)}``."""
        return {d: getattr(self, f"beta_{d}") for d in REWARD_DIRECTIONS}

    def beta_for(self, direction: str) -> np.ndarray:
        """(3,) float64 betas (LF, MF, RF) of ``direction`` (straight / left / right)."""
        if direction not in REWARD_DIRECTIONS:
            raise UserError(f"direction {direction!r} has no reward; allowed: {', '.join(REWARD_DIRECTIONS)}")
        return np.array(getattr(self, f"beta_{direction}"), dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """The profile form (JSON/YAML-ready): alpha, beta, tau_thr_s, v_max_kmh, distance."""
        return {"alpha": {"safety": self.alpha_safety, "effi": self.alpha_effi, "dev": self.alpha_dev},
                "beta": {d: dict(zip(AREAS, b)) for d, b in self.beta.items()},
                "tau_thr_s": self.tau_thr_s, "v_max_kmh": self.v_max_kmh, "distance": self.distance}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> RewardConfig:
        """From the profile form (see :meth:`to_dict`), validated like a profile file."""
        return _parse(data, source)


# ----------------------------------------------------------------------------- profile

_TOP_KEYS = ("description", "alpha", "beta", "tau_thr_s", "v_max_kmh", "distance")


def _reject_unknown(r: Reader, allowed: tuple[str, ...]) -> None:
    for key in r.data:
        if key not in allowed:
            r.fail(str(key), f"unknown key; allowed here: {', '.join(allowed)}")


def _require(r: Reader, key: str, what: str) -> None:
    if not r.has(key):
        r.fail(key, f"is required ({what})")


def _parse(data: Any, source: str) -> RewardConfig:
    r = Reader(source, "", data)
    _reject_unknown(r, _TOP_KEYS)
    r.text("description")
    _require(r, "alpha", "a mapping with safety, effi, dev")
    a = r.sub("alpha")
    _reject_unknown(a, ("safety", "effi", "dev"))
    alphas = {k: a.number(k, required=True, minimum=0.0) for k in ("safety", "effi", "dev")}
    _require(r, "beta", "a mapping with straight, left, right")
    b = r.sub("beta")
    _reject_unknown(b, REWARD_DIRECTIONS)
    betas = {}
    for d in REWARD_DIRECTIONS:
        _require(b, d, "a mapping with LF, MF, RF")
        bd = b.sub(d)
        _reject_unknown(bd, AREAS)
        betas[d] = tuple(bd.number(area, required=True, minimum=0.0) for area in AREAS)
    tau = r.number("tau_thr_s", required=True, minimum=0.0, min_exclusive=True)
    _require(r, "v_max_kmh", f"{V_MAX_FROM_ROUTE!r} or a number > 0, km/h")
    vmax = (V_MAX_FROM_ROUTE if r.raw("v_max_kmh") == V_MAX_FROM_ROUTE
            else r.number("v_max_kmh", required=True, minimum=0.0, min_exclusive=True))
    _require(r, "distance", f"one of {', '.join(DISTANCE_MEASURES)}")
    distance = r.choice("distance", "centre", DISTANCE_MEASURES)
    values = dict(alpha_safety=alphas["safety"], alpha_effi=alphas["effi"], alpha_dev=alphas["dev"],
                  beta_straight=betas["straight"], beta_left=betas["left"], beta_right=betas["right"],
                  tau_thr_s=tau, v_max_kmh=vmax, distance=distance)
    problem = reward_problem(values)
    if problem:
        raise ProfileError(source, problem[0], problem[1])
    return RewardConfig(**values)


def reward_profile_path(name_or_path: str | Path = "default") -> Path:
    """``default`` -> ``profiles/rl/reward.yaml``; another bare name -> ``profiles/rl/NAME.yaml``; a path."""
    name = "reward" if str(name_or_path) == "default" else name_or_path
    return resolve_profile(name, "rl", "reward profile")


def load_reward_config(name_or_path: str | Path = "default") -> RewardConfig:
    """Read and validate a reward profile (see the module docstring); :class:`ProfileError` names the key."""
    path = reward_profile_path(name_or_path)
    return _parse(read_yaml(path), str(path))


def route_v_max_kmh(route: Any) -> float:
    """The speed limit of ``route`` in km/h (its ``speed_limit_mps``: the lower of its approach and
    exit lanes' in the SUMO network), checked to be a positive number, to 0.1 km/h: a network
    stores m/s to 2 decimals (20 km/h is written 5.56 m/s, 20.016 km/h)."""
    v = getattr(route, "speed_limit_mps", None)
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise UserError(f"route {getattr(route, 'name', route)!r}: speed limit {v!r} m/s is not a positive number")
    return round(float(v) / KMH, 1)


@functools.lru_cache(maxsize=1)
def _default_config() -> RewardConfig:
    return load_reward_config("default")


# ----------------------------------------------------------------------------- terms

def ttc(d_xy: np.ndarray, v_rel_xy: np.ndarray) -> float | np.ndarray:
    """Time to collision, eq. (7), seconds; +inf when not closing.

    ``d_xy``: (..., 2) relative distance p_obj - p_ego, m; ``v_rel_xy``: (..., 2) relative velocity
    v_ego - v_obj, m/s. Returns a float for one pair, else an (...) float64 array.
    """
    d = np.asarray(d_xy, dtype=np.float64)
    v = np.asarray(v_rel_xy, dtype=np.float64)
    dd = np.sum(d * d, axis=-1)
    dv = np.sum(d * v, axis=-1)  # |d| |v| cos(theta): > 0 exactly when theta in [0, pi/2)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(dv > 0.0, dd / np.where(dv > 0.0, dv, 1.0), np.inf)
    tau = np.where(dd == 0.0, 0.0, tau)
    return float(tau) if np.ndim(tau) == 0 else tau


def safety_reward(taus: np.ndarray, direction: str, cfg: RewardConfig | None = None) -> float | np.ndarray:
    """Eq. (8): ``sum_i beta_i min(tau_i, tau_thr) / tau_thr``; ``taus``: (..., 3) seconds (LF, MF, RF)."""
    cfg = cfg or _default_config()
    t = np.asarray(taus, dtype=np.float64)
    if t.shape[-1:] != (3,):
        raise ValueError(f"taus must have a last axis of 3 (LF, MF, RF), got shape {t.shape}")
    thr = cfg.tau_thr_s
    r = np.sum(cfg.beta_for(direction) * np.minimum(t, thr) / thr, axis=-1)
    return float(r) if np.ndim(r) == 0 else r


def efficiency_reward(v: float | np.ndarray, v_max: float) -> float | np.ndarray:
    """``v / v_max`` for v <= v_max, ``-(v - v_max) / v_max`` past it; ``v``, ``v_max`` in m/s (same unit)."""
    if not v_max > 0:
        raise ValueError(f"v_max must be > 0, got {v_max!r}")
    s = np.asarray(v, dtype=np.float64)
    r = np.where(s <= v_max, s / v_max, -(s - v_max) / v_max)
    return float(r) if np.ndim(r) == 0 else r


def _efficiency(v: np.ndarray, v_max: float | np.ndarray) -> np.ndarray:
    s = np.asarray(v, dtype=np.float64)
    return np.where(s <= v_max, s / v_max, -(s - v_max) / v_max)


def deviation_reward(delta_m: float | np.ndarray, lane_width_m: float) -> float | np.ndarray:
    """``1 - 2 |Delta| / w``; ``delta_m``: distance from the lane centreline, m; ``lane_width_m``: w, m."""
    if not lane_width_m > 0:
        raise ValueError(f"lane_width_m must be > 0, got {lane_width_m!r}")
    r = 1.0 - 2.0 * np.abs(np.asarray(delta_m, dtype=np.float64)) / lane_width_m
    return float(r) if np.ndim(r) == 0 else r


@dataclass(frozen=True)
class RewardTerms:
    """The reward of one state (floats) or of N states ((N,) float64 arrays)."""

    total: float | np.ndarray
    safety: float | np.ndarray
    effi: float | np.ndarray
    dev: float | np.ndarray
    #: TTC to the nearest object in LF, MF, RF, s (+inf: not closing or empty)
    tau_lf: float | np.ndarray
    tau_mf: float | np.ndarray
    tau_rf: float | np.ndarray

    @property
    def taus(self) -> np.ndarray:
        """(..., 3) TTCs (LF, MF, RF), s."""
        return np.stack([np.asarray(self.tau_lf), np.asarray(self.tau_mf), np.asarray(self.tau_rf)], axis=-1)

    def terms(self) -> np.ndarray:
        """(..., 3) (safety, effi, dev), the dataset's ``reward_terms`` layout."""
        return np.stack([np.asarray(self.safety), np.asarray(self.effi), np.asarray(self.dev)], axis=-1)


def velocity_xy(states: np.ndarray) -> np.ndarray:
    """(..., 2) velocity in the RSU frame, m/s, from a state's yaw, v_lon and v_lat ((..., 9))."""
    s = np.asarray(states, dtype=np.float64)
    c, sn = np.cos(s[..., YAW]), np.sin(s[..., YAW])
    return np.stack([s[..., V_LON] * c - s[..., V_LAT] * sn, s[..., V_LON] * sn + s[..., V_LAT] * c], axis=-1)


def slot_ttc(obs: np.ndarray) -> np.ndarray:
    """(..., 3) TTC (s) between the ego and its LF, MF, RF slots of observation(s) (..., 36); inf when empty."""
    o = np.asarray(obs, dtype=np.float64)
    if o.shape[-1] != OBS_DIM:
        raise ValueError(f"observations must have a last axis of {OBS_DIM}, got shape {o.shape}")
    o = o.reshape(o.shape[:-1] + (len(SLOTS), STATE_DIM))
    ego, nb = o[..., :1, :], o[..., 1:, :]
    d = nb[..., [X, Y]] - ego[..., [X, Y]]
    v = velocity_xy(ego) - velocity_xy(nb)
    tau = np.asarray(ttc(d, v))
    return np.where(nb[..., C] == EMPTY_CATEGORY, np.inf, tau)


def reward_from_observation(obs: np.ndarray, direction: str, lateral_offset_m: float | np.ndarray,
                            lane_width_m: float, cfg: RewardConfig | None = None,
                            v_max_mps: float | np.ndarray | None = None) -> RewardTerms:
    """The reward of state(s) ``obs`` ((36,) or (N, 36); for a transition: o_{t+1}).

    ``direction``: the ego's movement (straight / left / right, picks the betas); ``lateral_offset_m``:
    Delta, m, scalar or (N,); ``lane_width_m``: w, m; ``cfg``: default ``load_reward_config()``;
    ``v_max_mps``: r_effi's v_max, m/s, scalar or (N,) (each state's route's limit); default
    ``cfg.v_max_mps`` (refused while the config says "route": resolve it with ``cfg.for_route``).
    """
    cfg = cfg or _default_config()
    o = np.asarray(obs, dtype=np.float64)
    taus = slot_ttc(o)
    safety = np.asarray(safety_reward(taus, direction, cfg))
    vmax = cfg.v_max_mps if v_max_mps is None else np.asarray(v_max_mps, dtype=np.float64)
    if not np.all(vmax > 0):
        raise ValueError(f"v_max_mps must be > 0, got {v_max_mps!r}")
    effi = np.asarray(_efficiency(o[..., V], vmax))
    dev = np.broadcast_to(np.asarray(deviation_reward(lateral_offset_m, lane_width_m)), safety.shape)
    total = cfg.alpha_safety * safety + cfg.alpha_effi * effi + cfg.alpha_dev * dev
    if o.ndim == 1:
        return RewardTerms(float(total), float(safety), float(effi), float(dev),
                           float(taus[0]), float(taus[1]), float(taus[2]))
    return RewardTerms(total, safety, effi, np.array(dev), taus[..., 0], taus[..., 1], taus[..., 2])
