"""The closed-loop evaluation environment: an ego driven by a policy or the planner through the SUMO twin."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from testbed.rl import env as env_mod
from testbed.rl.baseline import ConventionalPlanner
from testbed.rl.env import EnvConfig, EnvError, EpisodeResult, LocalDrivingEnv, boxes_overlap, evaluate_policy
from testbed.rl.kinematics import state_vector
from testbed.rl.lanes import default_route
from testbed.rl.reward import load_reward_config, reward_from_observation
from testbed.twin.frame import CATEGORY_CODE, wrap_angle
from testbed.twin.network import build_network
from testbed.twin.traffic import generate_demand, load_twin_profile, read_layout
from testbed.twin.world import SumoWorld

ROUTE = default_route(1)  # S2C -> C2E, the right turn past the parked car


def follow_route(obs: np.ndarray, v_mps: float = 5.0) -> np.ndarray:
    """A deterministic 'policy' that follows the default route's centreline at v_mps, blind to objects."""
    x, y, yaw = float(obs[3]), float(obs[4]), float(obs[5])
    s, lat = ROUTE.project(x, y)
    _, _, heading = ROUTE.point_at(s + 3.0)
    yaw_rate = 1.5 * (float(wrap_angle(heading - yaw)) - 0.3 * lat)
    return np.array([v_mps * math.cos(yaw), v_mps * math.sin(yaw), yaw_rate])


def parked_intervals(density: str, seed: int) -> list[tuple[float, float]]:
    """Frame times (s) during which the scenario's car stands on C2E, from the world's own demand."""
    profile = load_twin_profile("intersection-1")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        demand = generate_demand(profile.traffic, read_layout(build_network(profile.network)), density, seed,
                                 Path(d), source="test")
        text = demand.path.read_text()
    warm = profile.traffic.warmup_s
    return [(float(t) - warm, float(t) - warm + float(dur)) for t, dur in
            re.findall(r'id="parked\.\d+"[^>]*depart="([\d.]+)".*?duration="([\d.]+)"', text)]


@pytest.fixture(scope="module")
def parked_low_0():
    return parked_intervals("low", 0)


def free_start(intervals, after_s: float = 20.0, free_s: float = 25.0) -> float:
    """A frame time after which the parked car is away for at least free_s."""
    for (_, end), (nxt, _) in zip(intervals, intervals[1:]):
        if end >= after_s and nxt - end >= free_s:
            return end + 1.0
    raise AssertionError("no parked-free window")


def parked_start(intervals, after_s: float = 20.0, stays_s: float = 12.0) -> float:
    """A frame time at which the parked car stands for at least stays_s more (the approach and the
    ~16 m to the car take ~8 s at 20 km/h)."""
    for start, end in intervals:
        t = max(start + 1.0, after_s)
        if end - t >= stays_s:
            return t
    raise AssertionError("no window with the car parked")


# -- geometry -------------------------------------------------------------------------------------


def test_boxes_overlap():
    car = (0.0, 0.0, 0.0, 4.5, 1.8)
    x = np.array([4.4, 4.6, 0.0, 0.0, 3.6, 4.2])
    y = np.array([0.0, 0.0, 1.7, 1.9, 2.2, 2.2])
    yaw = np.array([0.0, 0.0, 0.0, 0.0, math.pi / 4, math.pi / 4])
    got = boxes_overlap(car, x, y, yaw, np.full(6, 4.5), np.full(6, 1.8))
    # end to end and side by side, just in and just out; a box turned 45 deg whose edge reaches in,
    # and one whose bounding box still overlaps the car but whose edge does not (only the SAT tells)
    assert got.tolist() == [True, False, True, False, True, False]
    assert boxes_overlap(car, [], [], [], [], []).shape == (0,)


# -- the environment ------------------------------------------------------------------------------


def test_config_is_validated():
    with pytest.raises(EnvError, match="range_reference"):
        EnvConfig(range_reference="junction")
    with pytest.raises(EnvError, match="perception"):
        EnvConfig(perception="lidar")
    with pytest.raises(EnvError, match="local_range_m"):
        EnvConfig(local_range_m=0.0)
    with pytest.raises(TypeError):
        EnvConfig(local_range=15.0)  # a misspelt key is an error
    with pytest.raises(EnvError, match="density"):
        LocalDrivingEnv(1, density="rush-hour")


def test_step_moves_the_ego_in_sumo_and_rewards_the_new_observation():
    with LocalDrivingEnv(1, density="low", seed=0) as env:
        obs = env.reset(3)
        assert obs.shape == (36,) and obs.dtype == np.float32
        st = env.state
        # the episode starts where the route enters the local range (15 m around the junction centre)
        cx, cy = env.range_centre
        assert env.range_centre == env.intersection.centre_rsu
        assert math.hypot(st.x - cx, st.y - cy) <= 15.0 and env.start_info(3)["matched"]
        assert env.s_start_m == pytest.approx(min(env.s_enter_m - 10.0, env.planner.s_stop_line_m - 20.0))
        cfg = load_reward_config().for_route(env.route)
        for _ in range(5):
            before = env.state
            action = np.array([4.0 * math.cos(before.yaw), 4.0 * math.sin(before.yaw), 0.0])
            obs, terms, done, info = env.step(action)
            after = env.state
            # the bicycle went straight on at the commanded speed (within its acceleration limit)
            moved = math.hypot(after.x - before.x, after.y - before.y)
            assert moved == pytest.approx(abs(after.v) * 0.1, abs=1e-9)
            assert after.yaw == pytest.approx(before.yaw, abs=1e-12)
            # SUMO has the ego where the bicycle is
            x, y, yaw, _ = env.world.ego_pose()
            assert (x, y) == pytest.approx((after.x, after.y), abs=1e-6)
            assert math.cos(yaw - after.yaw) == pytest.approx(1.0, abs=1e-9)
            assert "ego" not in env._gt.sumo_id
            # the observation starts with the ego's state; the reward is the reward of it
            ego = state_vector(after, 4.5, 1.8, CATEGORY_CODE["car"], 2.7)
            assert np.allclose(obs[:9], ego.astype(np.float32))
            _, lat = ROUTE.project(after.x, after.y)
            again = reward_from_observation(obs, "right", abs(lat), env.lane_width_m, cfg)
            assert terms.total == pytest.approx(again.total) and info["lateral_m"] == pytest.approx(lat)
            assert not done
        with pytest.raises(EnvError, match="3 values"):
            env.step(np.zeros(2))


def test_planner_completes_the_default_route_at_low_density(parked_low_0):
    t0 = free_start(parked_low_0)
    with LocalDrivingEnv(1, density="low", seed=0, config=EnvConfig(start_times_s=(t0,))) as env:
        r = env.run_episode(ConventionalPlanner(env.route), 0)
    assert r.completed and not r.timed_out and r.collisions == 0
    # at least the drive to the range at full speed (from 20 m before the stop line: it may stop there)
    assert r.approach_steps * 0.1 >= (env.s_enter_m - env.s_start_m) / env.initial_speed_mps - 0.5
    # the route's 16 m inside the range at up to 20 km/h, slower in the turn
    assert 16.0 / (20 / 3.6) - 0.2 <= r.travel_time_s <= 15.0 and r.steps == round(r.travel_time_s / 0.1)
    assert 0.5 < r.normalized_reward <= 1.0
    assert r.mean_dev > 0.8 and 0.2 < r.mean_effi <= 1.0 and r.mean_safety > 0.8
    assert r.inference_ms_mean > 0
    assert r.traffic == "reactive" and env.traffic_info() == {"traffic": "reactive", "world_seed": 0}


def test_the_pass_meter_takes_v_max_from_the_route_when_the_profile_says_route():
    import dataclasses

    from testbed.rl.env import PassMeter

    cfg = dataclasses.replace(load_reward_config(), v_max_kmh="route")
    for number, kmh in ((1, 20.0), (2, 30.0)):
        route = default_route(number)
        meter = PassMeter(route, (0.0, 0.0), 50.0, 3.2, cfg, EnvConfig())
        assert meter.reward_cfg.v_max_kmh == pytest.approx(kmh, abs=0.05)  # the network's limit (5.56 m/s at #1)
    fixed = dataclasses.replace(cfg, v_max_kmh=25.0)
    assert PassMeter(default_route(2), (0.0, 0.0), 50.0, 3.2, fixed, EnvConfig()).reward_cfg.v_max_kmh == 25.0


def test_the_start_is_before_the_stop_line_where_the_range_begins_in_the_junction():
    from testbed.rl.env import range_crossings, route_stop_line_m, start_s

    for number in (1, 2):
        route = default_route(number)
        s_enter, _ = range_crossings(route, (0.0, 0.0), 15.0)
        line = route_stop_line_m(route)
        s0 = start_s(route, (0.0, 0.0), EnvConfig(), line)
        assert s0 == pytest.approx(min(s_enter - 10.0, line - 20.0))
        assert line - s0 >= 20.0 - 1e-9 and s_enter - s0 >= 10.0 - 1e-9
        assert start_s(route, (0.0, 0.0), EnvConfig(start_before_stop_line_m=None), line) == pytest.approx(s_enter - 10)
    # route #1's range begins past its stop line: 10 m before it would put the ego on the line
    route = default_route(1)
    assert range_crossings(route, (0.0, 0.0), 15.0)[0] - 10.0 > route_stop_line_m(route) - 20.0
    with pytest.raises(EnvError, match="start_before_stop_line_m"):
        EnvConfig(start_before_stop_line_m=-1.0)


def test_driving_blindly_into_the_parked_car_is_a_collision(parked_low_0):
    t0 = parked_start(parked_low_0)
    # the car stands at route s 89.8-94.3: inside the RSU-centred range (s 67.5-92.4), past the exit of
    # the junction-centred one (s 84.6), so this test of the collision count keeps the old range
    cfg = EnvConfig(start_times_s=(t0,), range_reference="rsu")
    with LocalDrivingEnv(1, density="low", seed=0, config=cfg) as env:
        r = env.run_episode(follow_route, 0)
    assert any(sid.startswith("parked.") for sid in r.collided_with)
    assert r.collisions == len(r.collided_with) >= 1
    assert r.min_ttc_s < 1.0 and r.near_misses >= 1
    assert r.completed  # it drove through the car (the episode does not stop at a collision by default)


def test_same_seed_same_result_whatever_was_prepared_or_run_before():
    with LocalDrivingEnv(1, density="mixed", seed=2) as env:
        env.prepare(range(3))
        classes = [env.start_info(k)["density_class"] for k in range(3)]
        first = [env.run_episode(follow_route, k) for k in range(3)]
        again = env.run_episode(follow_route, 1)
    assert classes == ["low", "middle", "high"]  # "mixed" cycles the classes over the episode seeds
    assert again == first[1] and isinstance(again, EpisodeResult)
    assert again.wall_s > 0 and again.steps > 10
    with LocalDrivingEnv(1, density="mixed", seed=2) as fresh:  # another env, only seed 1 prepared
        assert fresh.run_episode(follow_route, 1) == first[1]


def test_evaluate_policy_is_repeatable_and_keeps_its_env():
    try:
        # reactive: SUMO's drivers (the default, replay, is tests/rl/test_eval_traffic.py's)
        a = evaluate_policy(follow_route, 1, episodes=2, seed=1, density="low", traffic="reactive")
        cached = list(env_mod._CACHE.values())
        b = evaluate_policy(follow_route, 1, episodes=2, seed=1, density="low", traffic="reactive")
        assert list(env_mod._CACHE.values()) == cached and len(cached) == 1
    finally:
        env_mod.close_cached_envs()
    assert a["normalized_reward"] == b["normalized_reward"]
    assert a["episodes"] == 2 and len(a["episodes_detail"]) == 2
    assert a["normalized_reward_sd"] >= 0 and 0 < a["normalized_reward"] <= 1
    for key in ("safety", "effi", "dev", "travel_time_s", "completed_rate", "collisions", "near_misses"):
        assert key in a
    assert not env_mod._CACHE and cached[0].closed


def test_centre_reference_and_rsu_perception():
    cfg = EnvConfig(range_reference="centre", perception="rsu", max_episode_s=3.0)
    with LocalDrivingEnv(1, density="middle", seed=0, config=cfg) as env:
        cx, cy = env.intersection.centre_rsu
        obs = env.reset(0)
        assert math.hypot(env.state.x - cx, env.state.y - cy) <= 15.0
        # the junction centre lies south-west of the RSU: the route enters its circle earlier
        assert env.s_enter_m < 60.0
        done = False
        while not done:
            obs, terms, done, info = env.step(follow_route(obs))
            # the RSU's track of the ego itself is not among the objects
            d = np.hypot(env.objects[:, 3] - env.state.x, env.objects[:, 4] - env.state.y)
            assert not np.any(d < 1.0)
        assert info["timed_out"] or info["completed"] or not info["inside"]
        with pytest.raises(EnvError, match="episode is over"):
            env.step(np.zeros(3))


def test_close_twice_and_after_an_exception():
    def broken(obs):
        raise RuntimeError("policy failed")

    with pytest.raises(RuntimeError, match="policy failed"):
        with LocalDrivingEnv(1, density="low", seed=0) as env:
            run_dir = env.world.run_dir
            env.run_episode(broken, 0)
    assert env.closed and not run_dir.exists()
    env.close()
    with pytest.raises(EnvError, match="closed"):
        env.reset(0)
    # a configuration found wrong once SUMO runs closes it too
    with pytest.raises(EnvError, match="never enters the local range"):
        LocalDrivingEnv(1, density="low", config=EnvConfig(local_range_m=1.0))
    # libsumo is free again: a new world starts
    with SumoWorld(1, "low", seed=0, end_s=1.0) as w:
        w.step()


def test_traci_backend_runs_an_episode_and_leaves_no_process():
    from tests.twin.test_world_ego import sumo_children

    with LocalDrivingEnv(1, density="low", seed=0, backend="traci", config=EnvConfig(max_episode_s=2.0)) as env:
        r = env.run_episode(follow_route, 0)
        assert sumo_children()
    assert r.steps > 0 and not sumo_children()
