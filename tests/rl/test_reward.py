"""The reward against hand-computed cases, and the reward profile's validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.errors import ProfileError, UserError
from testbed.rl.observation import encode_observation
from testbed.rl.reward import (
    RewardConfig,
    beta_orderings,
    crossing_turn,
    deviation_reward,
    efficiency_reward,
    load_reward_config,
    reward_from_observation,
    safety_reward,
    slot_ttc,
    ttc,
    velocity_xy,
)

V_MAX = 20.0 / 3.6  # m/s


# ----------------------------------------------------------------------------- TTC, eq. (7)

@pytest.mark.parametrize("d, v, expected", [
    ((10.0, 0.0), (10.0, 0.0), 1.0),             # head-on: 5 m/s each way, 10 m apart
    ((10.0, 0.0), (2.0, 0.0), 5.0),              # catching up at 2 m/s
    ((3.0, 4.0), (1.0, 0.0), 5.0 / 0.6),         # oblique: |d| = 5, cos(theta) = 0.6, |v| = 1
    ((-6.0, 8.0), (0.0, 4.0), 100.0 / 32.0),     # |d| = 10, |v| = 4, cos(theta) = 0.8
    ((10.0, 0.0), (-1.0, 0.0), math.inf),        # moving apart (theta = pi)
    ((10.0, 0.0), (-1.0, 5.0), math.inf),        # moving apart (theta in (pi/2, pi))
    ((10.0, 0.0), (0.0, 0.0), math.inf),         # zero relative speed
    ((0.0, 5.0), (3.0, 0.0), math.inf),          # exactly abeam (theta = pi/2)
    ((0.0, 0.0), (3.0, 1.0), 0.0),               # coincident centres
    ((0.0, 0.0), (0.0, 0.0), 0.0),               # coincident and static
])
def test_ttc_hand_cases(d, v, expected):
    got = ttc(d, v)
    assert isinstance(got, float)
    assert got == pytest.approx(expected, rel=1e-12) if math.isfinite(expected) else got == expected


def test_ttc_is_eq7_vectorised():
    rng = np.random.default_rng(0)
    d = rng.normal(0, 10, (500, 2))
    v = rng.normal(0, 5, (500, 2))
    got = ttc(d, v)
    assert got.shape == (500,)
    nd, nv = np.linalg.norm(d, axis=1), np.linalg.norm(v, axis=1)
    theta = np.arccos(np.clip(np.sum(d * v, axis=1) / (nd * nv), -1, 1))
    with np.errstate(divide="ignore"):
        expected = np.where(theta < math.pi / 2, nd / (nv * np.cos(theta)), np.inf)
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    assert ttc(d.reshape(5, 100, 2), v.reshape(5, 100, 2)).shape == (5, 100)


# ----------------------------------------------------------------------------- the terms

def test_safety_reward_hand_case():
    cfg = RewardConfig()
    # straight: beta (0.2, 0.6, 0.2); LF 1.5 s -> 0.5, MF inf -> 1, RF 6 s -> 1 (capped at 3 s)
    assert safety_reward([1.5, math.inf, 6.0], "straight", cfg) == pytest.approx(0.2 * 0.5 + 0.6 + 0.2)
    # left: beta (0.5, 0.3, 0.2); everything colliding now
    assert safety_reward([0.0, 0.0, 0.0], "left", cfg) == 0.0
    assert safety_reward([math.inf] * 3, "right", cfg) == pytest.approx(1.0)
    batch = safety_reward(np.array([[1.5, math.inf, 6.0], [3.0, 0.75, 0.0]]), "right", cfg)
    np.testing.assert_allclose(batch, [0.2 * 0.5 + 0.3 + 0.5, 0.2 + 0.3 * 0.25])


def test_efficiency_reward():
    assert efficiency_reward(V_MAX, V_MAX) == pytest.approx(1.0)
    assert efficiency_reward(V_MAX / 2, V_MAX) == pytest.approx(0.5)
    assert efficiency_reward(0.0, V_MAX) == 0.0
    assert efficiency_reward(1.5 * V_MAX, V_MAX) == pytest.approx(-0.5)  # overspeed: negative
    np.testing.assert_allclose(efficiency_reward(np.array([0.0, V_MAX, 2 * V_MAX]), V_MAX), [0.0, 1.0, -1.0])


def test_deviation_reward():
    assert deviation_reward(0.0, 3.5) == 1.0
    assert deviation_reward(1.75, 3.5) == 0.0        # Delta = w/2: on the lane edge
    assert deviation_reward(3.5, 3.5) == -1.0        # not clipped
    assert deviation_reward(-0.875, 3.5) == 0.5      # |Delta|
    with pytest.raises(ValueError):
        deviation_reward(0.1, 0.0)


def test_velocity_from_yaw_and_body_speeds():
    s = np.array([0, 4, 2, 0, 0, math.pi / 2, 3.0, 3.0, 0.0])
    np.testing.assert_allclose(velocity_xy(s), [0.0, 3.0], atol=1e-12)
    s = np.array([0, 4, 2, 0, 0, 0.0, math.hypot(3, 1), 3.0, 1.0])  # sliding to the left
    np.testing.assert_allclose(velocity_xy(s), [3.0, 1.0])


def _obs_hand():
    """Ego at the origin heading east at 4 m/s; a parked car 6 m ahead (MF); a car 10 m ahead-left
    driving south at 2 m/s towards the ego's path (LF); nothing on the right."""
    ego = np.array([0, 4.5, 1.8, 0.0, 0.0, 0.0, 4.0, 4.0, 0.0])
    parked = np.array([0, 4.5, 1.8, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    crossing = np.array([0, 4.5, 1.8, 8.0, 6.0, -math.pi / 2, 2.0, 2.0, 0.0])
    return encode_observation(ego, np.array([parked, crossing]), 30.0)


def test_reward_from_observation_hand_case():
    cfg = RewardConfig()
    o = _obs_hand()
    r = reward_from_observation(o, "straight", 0.5, 3.5, cfg)
    tau_mf = 6.0 / 4.0                                  # 1.5 s
    tau_lf = (8.0**2 + 6.0**2) / (8.0 * 4.0 + 6.0 * 2.0)  # d = (8, 6), v = (4, 0) - (0, -2) = (4, 2)
    assert r.tau_mf == pytest.approx(tau_mf)
    assert r.tau_lf == pytest.approx(tau_lf)
    assert r.tau_rf == math.inf
    safety = 0.2 * min(tau_lf, 3) / 3 + 0.6 * tau_mf / 3 + 0.2 * 1.0
    effi = 4.0 / V_MAX
    dev = 1 - 2 * 0.5 / 3.5
    assert r.safety == pytest.approx(safety, rel=1e-6)
    assert r.effi == pytest.approx(effi, rel=1e-6)
    assert r.dev == pytest.approx(dev)
    assert r.total == pytest.approx(0.5 * safety + 0.3 * effi + 0.2 * dev, rel=1e-6)
    # the betas follow the direction: the same state is worth less to a left-turner (LF weighs 0.5)
    left = reward_from_observation(o, "left", 0.5, 3.5, cfg)
    assert left.safety == pytest.approx(0.5 * min(tau_lf, 3) / 3 + 0.3 * tau_mf / 3 + 0.2, rel=1e-6)


def test_reward_is_vectorised():
    cfg = RewardConfig()
    o = _obs_hand()
    empty = encode_observation(np.array([0, 4.5, 1.8, 1.0, 2.0, 0.3, 8.0, 8.0, 0.0]), np.zeros((0, 9)), 30.0)
    batch = np.stack([o, empty, o])
    delta = np.array([0.5, 0.0, 1.75])
    r = reward_from_observation(batch, "right", delta, 3.5, cfg)
    assert r.total.shape == (3,) and r.taus.shape == (3, 3) and r.terms().shape == (3, 3)
    for i in range(3):
        one = reward_from_observation(batch[i], "right", delta[i], 3.5, cfg)
        assert r.total[i] == pytest.approx(one.total) and r.dev[i] == pytest.approx(one.dev)
    # the empty observation: every TTC infinite, full safety reward; 8 m/s is over the limit
    assert np.isinf(r.taus[1]).all() and r.safety[1] == pytest.approx(1.0)
    assert r.effi[1] == pytest.approx(-(8.0 - V_MAX) / V_MAX) and r.effi[1] < 0
    assert r.dev[2] == 0.0


def test_empty_slots_are_infinite_whatever_their_geometry():
    o = _obs_hand().copy()
    o[27 + 3:27 + 5] = o[3:5]  # move the RF phantom onto the ego
    assert np.isinf(slot_ttc(o)[2])


# ----------------------------------------------------------------------------- the profile

def test_default_profile_is_the_dataclass_default():
    """Weights and limits as the dataclass's; v_max from the route (the dataclass: #1's 20 km/h)."""
    cfg = load_reward_config()
    assert cfg == RewardConfig(v_max_kmh="route")
    assert cfg.tau_thr_s == 3.0 and cfg.v_max_kmh == "route" and cfg.distance == "centre"
    assert RewardConfig().v_max_mps == pytest.approx(V_MAX)
    assert RewardConfig.from_dict(cfg.to_dict()) == cfg
    b = cfg.beta
    assert b["left"][0] > b["left"][1] > b["left"][2]
    assert b["straight"][1] > b["straight"][0] == b["straight"][2]
    assert b["right"][2] > b["right"][1] > b["right"][0]


GOOD = """\
alpha: {safety: 0.6, effi: 0.2, dev: 0.2}
beta:
  straight: {LF: 0.25, MF: 0.5, RF: 0.25}
  left: {LF: 0.6, MF: 0.3, RF: 0.1}
  right: {LF: 0.1, MF: 0.3, RF: 0.6}
tau_thr_s: 2.5
v_max_kmh: 30
distance: centre
"""


def _write(tmp_path, text):
    p = tmp_path / "reward-x.yaml"
    p.write_text(text)
    return p


def test_profile_by_path(tmp_path):
    cfg = load_reward_config(_write(tmp_path, GOOD))
    assert cfg.alpha_safety == 0.6 and cfg.beta_left == (0.6, 0.3, 0.1) and cfg.tau_thr_s == 2.5


@pytest.mark.parametrize("old, new, key", [
    ("alpha:", "alpah:", "alpah"),                                     # typo at the top
    ("effi: 0.2", "efi: 0.2", "alpha.efi"),                            # typo in a mapping
    ("left: {LF: 0.6", "left: {LFF: 0.6", "beta.left.LFF"),
    ("distance: centre", "distance: bumper", "distance"),
    ("tau_thr_s: 2.5", "tau_thr_s: 0", "tau_thr_s"),
    ("safety: 0.6", "safety: -1", "alpha.safety"),
    ("v_max_kmh: 30\n", "", "v_max_kmh"),                              # required
    ("left: {LF: 0.6, MF: 0.3, RF: 0.1}", "left: {LF: 0.3, MF: 0.6, RF: 0.1}", "beta.left"),
    ("right: {LF: 0.1, MF: 0.3, RF: 0.6}", "right: {LF: 0.6, MF: 0.3, RF: 0.1}", "beta.right"),
    ("straight: {LF: 0.25, MF: 0.5, RF: 0.25}", "straight: {LF: 0.2, MF: 0.5, RF: 0.3}", "beta.straight"),
    ("straight: {LF: 0.25, MF: 0.5, RF: 0.25}", "straight: {LF: 0.5, MF: 0.5, RF: 0.5}", "beta.straight"),
    ("right: {LF: 0.1, MF: 0.3, RF: 0.6}", "right: oops", "beta.right"),
])
def test_profile_errors_name_the_key(tmp_path, old, new, key):
    assert old in GOOD
    with pytest.raises(ProfileError) as e:
        load_reward_config(_write(tmp_path, GOOD.replace(old, new)))
    assert e.value.key_path == key, str(e.value)
    assert key in str(e.value)


def test_missing_profile_is_a_profile_error(tmp_path):
    with pytest.raises(ProfileError):
        load_reward_config(tmp_path / "nope.yaml")
    with pytest.raises(ProfileError):
        load_reward_config("no-such-reward-profile")


def test_dataclass_checks_the_orderings_too():
    with pytest.raises(ValueError, match="beta.left"):
        RewardConfig(beta_left=(0.2, 0.3, 0.5))
    with pytest.raises(ValueError, match="alpha.dev"):
        RewardConfig(alpha_dev=math.nan)
    with pytest.raises(UserError, match="direction 'unknown' has no reward"):
        reward_from_observation(_obs_hand(), "unknown", 0.0, 3.5, RewardConfig())


# ----------------------------------------------------------------------------- traffic side, v_max from the route

def test_beta_orderings_by_traffic_side():
    """The paper states the left turn (Japan's kerb-side turn) and straight; the crossing turn is derived
    (its path and the oncoming lanes are both on the side it turns to): the orderings come out the same
    on both sides, what changes is which turn crosses."""
    assert crossing_turn("left") == "right" and crossing_turn("right") == "left"
    left, right = beta_orderings("left"), beta_orderings("right")
    assert left["right"][0] == right["right"][0] == "RF > MF > LF"
    assert left["left"][0] == right["left"][0] == "LF > MF > RF"
    assert left["straight"][0] == right["straight"][0] == "MF > LF = RF"
    assert "crossing" in left["right"][1] and "kerb-side" in left["left"][1]
    assert "crossing" in right["left"][1] and "kerb-side" in right["right"][1]
    with pytest.raises(UserError, match="traffic side 'middle'"):
        crossing_turn("middle")
    cfg = RewardConfig()
    for side in ("left", "right"):
        cfg.check_traffic_side(side)


def test_a_right_turn_weighted_as_a_left_turn_is_refused_on_either_side(tmp_path):
    """Copying the left turn's betas onto the (left-hand traffic) crossing right turn is refused, naming
    the key and the ordering that fails."""
    bad = GOOD.replace("right: {LF: 0.1, MF: 0.3, RF: 0.6}", "right: {LF: 0.6, MF: 0.3, RF: 0.1}")
    with pytest.raises(ProfileError) as e:
        load_reward_config(_write(tmp_path, bad))
    assert e.value.key_path == "beta.right" and "RF > MF > LF" in str(e.value)


def test_v_max_route_in_a_profile(tmp_path):
    cfg = load_reward_config(_write(tmp_path, GOOD.replace("v_max_kmh: 30", "v_max_kmh: route")))
    assert cfg.v_max_kmh == "route" and cfg.v_max_from_route
    assert RewardConfig.from_dict(cfg.to_dict()) == cfg

    class R:
        name, speed_limit_mps = "E2C-right-C2N", 30 / 3.6

    assert cfg.for_route(R()).v_max_kmh == 30.0 and cfg.for_route(R()).v_max_mps == pytest.approx(30 / 3.6)
    with pytest.raises(UserError, match="for_route"):
        reward_from_observation(_obs_hand(), "right", 0.0, 3.5, cfg)
    # an explicit v_max per state: (N,) values, one per state
    obs = np.stack([_obs_hand(), _obs_hand()])
    r = reward_from_observation(obs, "right", 0.0, 3.5, cfg, v_max_mps=np.array([10 / 3.6, 20 / 3.6]))
    v = float(obs[0, 6])
    np.testing.assert_allclose(r.effi, [efficiency_reward(v, 10 / 3.6), efficiency_reward(v, 20 / 3.6)])
    for bad in ("routes", "-5", "0"):
        with pytest.raises(ProfileError) as e:
            load_reward_config(_write(tmp_path, GOOD.replace("v_max_kmh: 30", f"v_max_kmh: {bad}")))
        assert e.value.key_path == "v_max_kmh"
