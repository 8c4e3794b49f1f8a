"""The fast-mode environment on replayed traffic: a recorded object log around the ego, non-reactive."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from testbed.rl.baseline import ConventionalPlanner
from testbed.rl.env import EnvConfig, EnvError, LocalDrivingEnv, range_crossings, route_stop_line_m, start_s
from testbed.rl.lanes import default_route
from testbed.twin.frame import wrap_angle
from testbed.twin.replay import file_sha256
from testbed.twin.schema import load_log, write_log

ROUTE = default_route(1)
#: short episodes, so that a 2-minute log has room for them
SHORT = EnvConfig(settle_s=5.0, max_approach_s=10.0, max_episode_s=20.0)


def follow_route(v_mps: float):
    """A policy that follows the route's centreline at v_mps, blind to objects."""
    def act(obs: np.ndarray) -> np.ndarray:
        x, y, yaw = float(obs[3]), float(obs[4]), float(obs[5])
        s, lat = ROUTE.project(x, y)
        _, _, heading = ROUTE.point_at(s + 3.0)
        yaw_rate = 1.5 * (float(wrap_angle(heading - yaw)) - 0.3 * lat)
        return np.array([v_mps * math.cos(yaw), v_mps * math.sin(yaw), yaw_rate])
    return act


def rows_of(frame: int, tid: int, cat: str, x: float, y: float, yaw: float = 0.0) -> dict:
    small = cat == "pedestrian"
    return {"t": 0.1 * frame, "frame": frame, "track_id": tid, "category": cat, "length": 0.5 if small else 4.5,
            "width": 0.5 if small else 1.8, "x": x, "y": y, "yaw": yaw, "v": 0.0, "v_lon": 0.0, "v_lat": 0.0,
            "direction": "unknown"}


def away_from_route(n: int, radius: float) -> list[tuple[float, float]]:
    """n points on a circle around intersection 1's centre (-9, -9) at least 4 m from the route."""
    pts = []
    for a in np.linspace(0, 2 * math.pi, 72, endpoint=False):
        x, y = -9.0 + radius * math.cos(a), -9.0 + radius * math.sin(a)
        if abs(ROUTE.project(x, y)[1]) > 4.0 and all(math.hypot(x - p, y - q) > 1.0 for p, q in pts):
            pts.append((x, y))
    assert len(pts) >= n
    return pts[:n]


def block_log(path, on_spot: range = range(0), on_route_s: float | None = None, stream: bool = False):
    """150 s at intersection 1: frames 0-499 low (no one in the area; a car parked outside it), 500-999
    high (8 pedestrians standing in the area, off the route), 1000-1499 middle (4); a car on the ego's
    start spot (inside the area) in ``on_spot``'s frames; a car standing on the route ``on_route_s`` m
    into the range, throughout; with ``stream``, a car every 8 s driving the route at 6 m/s."""
    s_in, _ = range_crossings(ROUTE, (0.0, 0.0), 15.0)
    x0, y0, h0 = ROUTE.point_at(start_s(ROUTE, (0.0, 0.0), SHORT, route_stop_line_m(ROUTE)))  # the ego's start
    peds = away_from_route(8, 12.0)
    on_route = ROUTE.point_at(s_in + on_route_s) if on_route_s is not None else None
    rows = []
    if stream:
        for j in range(1500 // 80):
            f = np.arange(80 * j, 1500)
            s = 0.6 * (f - 80 * j)
            f, s = f[s < ROUTE.s_m[-1] - 1.0], s[s < ROUTE.s_m[-1] - 1.0]
            x, y = (np.interp(s, ROUTE.s_m, ROUTE.centreline[:, i]) for i in (0, 1))
            yaw = np.arctan2(np.interp(s + 0.5, ROUTE.s_m, ROUTE.centreline[:, 1]) - y,
                             np.interp(s + 0.5, ROUTE.s_m, ROUTE.centreline[:, 0]) - x)
            rows += [rows_of(int(a), 200 + j, "car", float(b), float(c), float(d)) | {"v": 6.0, "v_lon": 6.0}
                     for a, b, c, d in zip(f, x, y, yaw) if math.hypot(b, c) < 48.0]  # inside the sensor range
    for f in range(1500):
        n = 0 if f < 500 else 8 if f < 1000 else 4
        rows.append(rows_of(f, 90, "car", 30.0, 30.0))  # outside the area, so that every frame has a row
        rows += [rows_of(f, 100 + i, "pedestrian", x, y) for i, (x, y) in enumerate(peds[:n])]
        if f in on_spot:
            rows.append(rows_of(f, 50, "car", x0, y0, h0))
        if on_route is not None:
            rows.append(rows_of(f, 60, "car", *on_route))
    return write_log(pd.DataFrame(rows), path, metadata={"intersection": "intersection-1", "seed": 1000})


def test_the_env_presents_the_logs_objects_whatever_the_ego_does(short_log):
    log = load_log(short_log)  # sorted by (frame, track_id)
    frame, ids, xyyaw = log["frame"].to_numpy(), log["track_id"].to_numpy(), log[["x", "y", "yaw"]].to_numpy()
    cuts = np.flatnonzero(np.diff(frame)) + 1
    by_frame = {int(f[0]): ([str(v) for v in i], a) for f, i, a in
                zip(np.split(frame, cuts), np.split(ids, cuts), np.split(xyyaw, cuts))}
    first = int(frame[0])
    none = ([], np.zeros((0, 3)))
    seen = []
    with LocalDrivingEnv(1, density="middle", seed=1000, config=SHORT, traffic="replay", log=str(short_log)) as env:
        assert env.traffic_info()["log_sha256"] == file_sha256(short_log)
        for policy in (ConventionalPlanner(env.route), follow_route(2.5), follow_route(8.0)):
            frames = {}
            env.reset(3)
            done = False
            while not done:
                if isinstance(policy, ConventionalPlanner):
                    _, _, done, info = env.step_control(*policy.control(env.state, env.objects, env.dt))
                else:
                    _, _, done, info = env.step(policy(env._obs))
                gt = env.frame
                ids, xyyaw = by_frame.get(first + gt.frame, none)
                assert gt.sumo_id == ids
                np.testing.assert_allclose(np.column_stack([gt.x, gt.y, gt.yaw]), xyyaw, atol=1e-9)
                near = np.hypot(xyyaw[:, 0], xyyaw[:, 1]) <= env.intersection.sensor_range_m
                np.testing.assert_allclose(env.objects[:, 3:6], xyyaw[near], atol=1e-9)
                frames[gt.frame] = (gt.sumo_id, gt.x.copy())
            seen.append(frames)
            assert env.result().traffic == "replay"
    # non-reactive: wherever the three drivers were at a frame, the objects were the same
    common = set(seen[0]) & set(seen[1]) & set(seen[2])
    assert len(common) > 30
    for f in common:
        assert seen[0][f][0] == seen[1][f][0] == seen[2][f][0]
        assert np.array_equal(seen[0][f][1], seen[1][f][1]) and np.array_equal(seen[0][f][1], seen[2][f][1])


def test_the_start_rule_picks_a_frame_of_the_class_with_a_free_spot(tmp_path):
    path = block_log(tmp_path / "blocks.parquet", on_spot=range(500, 750))
    with LocalDrivingEnv(1, density="high", seed=1000, config=SHORT, traffic="replay", log=str(path)) as env:
        infos = [env.start_info(k) for k in range(6)]
        for info in infos:
            assert info["matched"] and info["density_class"] == "high" and info["objects_in_area"] == 8
            assert 750 <= info["log_frame"] < 1000  # the car stands on the spot before 750
        frames = sorted(i["log_frame"] for i in infos)
        assert min(np.diff(frames)) >= 10  # distinct and apart: the seeds spread over the 250 eligible frames
        assert {i["eligible_frames"] for i in infos} == {250}
        r = env.run_episode(ConventionalPlanner(env.route), 0)
        assert r.start_density_class == "high" and r.collisions == 0
    with LocalDrivingEnv(1, density="mixed", seed=1000, config=SHORT, traffic="replay", log=str(path)) as env:
        assert [env.start_info(k)["density_class"] for k in range(3)] == ["low", "middle", "high"]


def test_a_collision_with_a_replayed_object_is_counted(tmp_path):
    path = block_log(tmp_path / "car.parquet", on_route_s=6.0)
    with LocalDrivingEnv(1, density="low", seed=1000, config=SHORT, traffic="replay", log=str(path)) as env:
        r = env.run_episode(follow_route(5.0), 0)
    assert r.collided_with == ("60",) and r.collisions == 1 and r.sumo_collisions == 0
    assert r.min_ttc_s < 1.0 and r.near_misses >= 1
    assert r.passive_collisions == 0  # the ego drove into the standing car


def test_replayed_cars_driving_into_a_standing_ego_are_passive_collisions(tmp_path):
    path = block_log(tmp_path / "stream.parquet", stream=True)
    with LocalDrivingEnv(1, density="low", seed=1000, config=SHORT, traffic="replay", log=str(path)) as env:
        r = env.run_episode(lambda obs: np.zeros(3), 0)  # stands still once inside the range
    assert r.collisions >= 1 and r.passive_collisions == r.collisions and r.timed_out


def test_the_recordings_car_on_the_start_spot_is_left_out(tmp_path):
    path = block_log(tmp_path / "spot.parquet", on_spot=range(1500))
    with LocalDrivingEnv(1, density="low", seed=1000, config=SHORT, traffic="replay", log=str(path)) as env:
        info = env.start_info(0)
        assert not info["matched"] and info["excluded_tracks"] == ["50"]
        env.reset(0)
        assert "50" not in env.frame.sumo_id
        r = env.run_episode(follow_route(5.0), 0)
        assert r.collisions == 0


def test_drove_into_ego_separates_who_ran_into_whom():
    from testbed.rl.env import drove_into_ego
    from testbed.rl.kinematics import BicycleState
    from testbed.twin.frame import GroundTruthFrame

    def one(x, y, yaw, v):
        a = lambda val: np.array([val], dtype=float)  # noqa: E731
        return GroundTruthFrame(t=0.0, frame=0, sumo_id=["o"], category=np.array([0], np.int8), length=a(4.5),
                                width=a(1.8), x=a(x), y=a(y), yaw=a(yaw), v=a(v), v_lon=a(v), v_lat=a(0.0))

    moving, standing = BicycleState(0.0, 0.0, 0.0, 5.0), BicycleState(0.0, 0.0, 0.0, 0.1)
    assert drove_into_ego(standing, one(3.0, 0.0, math.pi, 4.0), 0)  # anything hitting a standing ego
    assert drove_into_ego(moving, one(-3.0, 0.0, 0.0, 8.0), 0)  # a faster follower from behind
    assert not drove_into_ego(moving, one(3.0, 0.0, 0.0, 2.0), 0)  # the ego rear-ends a slower car
    assert not drove_into_ego(moving, one(-3.0, 0.0, 0.0, 3.0), 0)  # a slower car behind: the ego reversed?
    assert not drove_into_ego(moving, one(1.0, 2.0, -math.pi / 2, 6.0), 0)  # crossing, beside the ego's front


def test_replay_arguments_are_checked(tmp_path, short_log):
    path = block_log(tmp_path / "b.parquet")
    with pytest.raises(EnvError, match="perception 'rsu' with traffic 'replay'"):
        LocalDrivingEnv(1, config=EnvConfig(perception="rsu"), traffic="replay", log=str(path))
    with pytest.raises(EnvError, match="given with traffic 'reactive'"):
        LocalDrivingEnv(1, log=str(path))
    with pytest.raises(EnvError, match="traffic 'recorded' is not allowed; allowed: reactive, replay"):
        LocalDrivingEnv(1, traffic="recorded")
    with LocalDrivingEnv(1, traffic="replay", log=str(short_log), config=EnvConfig(max_episode_s=120.0)) as env:
        with pytest.raises(EnvError, match=r"s of log; a replay episode needs"):
            env.prepare([0])


def test_the_networked_start_on_a_replay_is_the_fast_modes_frame(tmp_path):
    """find_start (the networked world's) judges the rule at the fast mode's spot: the same log frame."""
    from testbed.rl.env import find_start
    from testbed.twin.replay import ReplayWorld

    path = block_log(tmp_path / "b.parquet", on_spot=range(500, 750))
    with LocalDrivingEnv(1, density="high", seed=1000, config=SHORT, traffic="replay", log=str(path)) as env:
        fast = [env.start_info(k) for k in range(3)]
        fast_pose = env.start_pose
    s_in, _ = range_crossings(ROUTE, (0.0, 0.0), 15.0)
    with ReplayWorld(1, path) as w:
        for k in range(3):
            info = find_start(w, 1000, k, "high", ROUTE.point_at(s_in - 20.0), SHORT, rule_pose=fast_pose)
            assert info == fast[k] and w.frame_index == info["log_frame"] + 1  # this log's frames start at 0
        w.add_stopped_vehicle("stopped", None, -10.75, -30.0, math.pi / 2)  # a scenario's obstacle, in every step
        gt = w.step()
        assert gt.sumo_id[-1] == "stopped" and gt.parked[-1] and not gt.parked[:-1].any()
