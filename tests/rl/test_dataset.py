"""Transitions from recorded logs: a hand-written log with known answers, a short SUMO recording, the file."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from testbed.errors import UserError
from testbed.rl.dataset import ARRAYS, Dataset, build_dataset, dataset_sha256, load_dataset
from testbed.rl.observation import EMPTY_BEARING_RAD, empty_slots, slot
from testbed.rl.reward import RewardConfig, reward_from_observation
from testbed.twin.frame import FRAME_PERIOD_S, wrap_angle
from testbed.twin.schema import load_log

V_MAX = 20.0 / 3.6


# ----------------------------------------------------------------------------- a hand-written log

def _row(frame, tid, cat, x, y, yaw, v, direction, l=4.5, w=1.8):
    return {"t": 100.0 + 0.1 * frame, "frame": frame, "track_id": tid, "category": cat, "length": l, "width": w,
            "x": x, "y": y, "yaw": yaw, "v": v, "v_lon": v, "v_lat": 0.0, "direction": direction,
            "weather": "clear" if frame <= 2 else "rain"}


def tiny_log() -> pd.DataFrame:
    """Frames 0..5 at intersection 1 (sensor range 50 m).

    - track 1, car, straight: frames 0-3, east along y = 0 from x = 40 at 20 m/s (2 m a frame); it
      ends 46 m from the RSU, 6 m farther out than it started, before the log ends: it drove out.
    - track 2, car, straight: frames 0, 1, 2, 4, 5 (gap at 3), west along y = -20 at 10 m/s, yaw
      jumping across +-pi (3.1, -3.1, 3.0, 3.1, 3.1).
    - track 3, pedestrian standing at (50, 0.5): in track 1's MF all along.
    - track 4, car, left, standing at (45, 5) facing south: in track 1's LF at frames 0-1, BK after.
    - track 5, car, straight, a single frame: no transition.
    """
    rows = []
    yaw2 = {0: 3.1, 1: -3.1, 2: 3.0, 4: 3.1, 5: 3.1}
    for f in range(6):
        if f <= 3:
            rows.append(_row(f, 1, "car", 40.0 + 2.0 * f, 0.0, 0.0, 20.0, "straight"))
        if f in yaw2:
            rows.append(_row(f, 2, "car", -10.0 - 1.0 * f, -20.0, yaw2[f], 10.0, "straight"))
        rows.append(_row(f, 3, "pedestrian", 50.0, 0.5, math.pi / 2, 0.0, "unknown", l=0.5, w=0.5))
        rows.append(_row(f, 4, "car", 45.0, 5.0, -math.pi / 2, 0.0, "left"))
        if f == 2:
            rows.append(_row(f, 5, "car", 0.0, 30.0, -math.pi / 2, 5.0, "straight"))
    return pd.DataFrame(rows)


def offset_abs_y_plus(x, y, yaw):
    return np.abs(np.asarray(y)) + 0.3


def tiny(**kw) -> Dataset:
    args = dict(lateral_offset=offset_abs_y_plus, lane_width_m=3.0)
    args.update(kw)
    return build_dataset([tiny_log()], 1, "straight", RewardConfig(), **args)


def test_tiny_log_gives_exactly_the_expected_transitions():
    ds = tiny()
    assert len(ds) == 6
    assert ds.episode.tolist() == [0, 0, 0, 1, 1, 2]
    np.testing.assert_allclose(ds.t, [100.0, 100.1, 100.2, 100.0, 100.1, 100.4])
    assert ds.terminals.tolist() == [0, 0, 1, 0, 0, 0]   # track 1 drove out
    assert ds.timeouts.tolist() == [0, 0, 0, 0, 1, 1]    # track 2: cut by the gap, then by the log's end
    # actions: finite differences over dt = 0.1 s, yaw wrapped
    expected = np.array([[20, 0, 0], [20, 0, 0], [20, 0, 0],
                         [-10, 0, (2 * math.pi - 6.2) / 0.1], [-10, 0, (6.1 - 2 * math.pi) / 0.1], [-10, 0, 0]])
    np.testing.assert_allclose(ds.actions, expected, rtol=1e-5, atol=1e-4)
    # observations: ego rows; track 1 sees the pedestrian in MF, track 4 in LF (frames 0-1), nothing on the right
    log = tiny_log()
    ped = log[(log.track_id == 3)].iloc[0]
    car4 = log[(log.track_id == 4)].iloc[0]
    for i, f in enumerate(range(3)):
        o = ds.observations[i]
        assert slot(o, "ego")[3] == pytest.approx(40.0 + 2 * f)
        np.testing.assert_allclose(slot(o, "MF"), [5, 0.5, 0.5, 50.0, 0.5, ped.yaw, 0, 0, 0], rtol=1e-6)
        if f <= 1:
            np.testing.assert_allclose(slot(o, "LF"), [0, 4.5, 1.8, 45.0, 5.0, car4.yaw, 0, 0, 0], rtol=1e-6)
        assert empty_slots(o).tolist() == [f > 1, False, True]
        rf = slot(o, "RF")
        assert rf[3] == pytest.approx(40.0 + 2 * f + 30.0 * math.cos(EMPTY_BEARING_RAD[2]), abs=1e-4)
    assert empty_slots(ds.observations[3:]).all()  # track 2 has everything behind it
    # next observations are the following rows
    np.testing.assert_array_equal(ds.next_observations[:2], ds.observations[1:3])
    assert slot(ds.next_observations[2], "ego")[3] == pytest.approx(46.0)
    np.testing.assert_array_equal(ds.next_observations[3], ds.observations[4])


def test_tiny_log_rewards_by_hand():
    ds = tiny()
    # transition 0 is rewarded on frame 1: ego at (42, 0) at 20 m/s; pedestrian (MF) d = (8, 0.5),
    # car 4 (LF) d = (3, 5), both standing, so v_rel = (20, 0); RF empty
    tau_mf = (8.0**2 + 0.5**2) / (8.0 * 20.0)
    tau_lf = (3.0**2 + 5.0**2) / (3.0 * 20.0)
    safety = 0.2 * tau_lf / 3 + 0.6 * tau_mf / 3 + 0.2 * 1.0
    effi = -(20.0 - V_MAX) / V_MAX                     # overspeed
    dev = 1 - 2 * 0.3 / 3.0                            # Delta = |y| + 0.3 = 0.3 at t+1
    np.testing.assert_allclose(ds.reward_terms[0], [safety, effi, dev], rtol=1e-6)
    assert ds.rewards[0] == pytest.approx(0.5 * safety + 0.3 * effi + 0.2 * dev, rel=1e-6)
    np.testing.assert_allclose(ds.lateral_offset, [0.3, 0.3, 0.3, 20.3, 20.3, 20.3], rtol=1e-6)
    # track 2: nothing in front, 10 m/s, 20.3 m off "the lane"
    np.testing.assert_allclose(ds.reward_terms[5], [1.0, -(10 - V_MAX) / V_MAX, 1 - 2 * 20.3 / 3.0], rtol=1e-6)


def test_tiny_log_conditions():
    ds = tiny()
    assert ds.conditions["weather"].tolist() == ["clear"] * 5 + ["rain"]
    rain = tiny(conditions={"weather": "rain"})
    assert len(rain) == 1 and rain.episode.tolist() == [0] and rain.timeouts.tolist() == [1]
    assert rain.t[0] == pytest.approx(100.4) and rain.meta["conditions"] == {"weather": ["rain"]}
    clear = tiny(conditions={"weather": ["clear"]})
    assert clear.episode.tolist() == [0, 0, 1, 1]
    assert clear.terminals.sum() == 0 and clear.timeouts.tolist() == [0, 1, 0, 1]  # cut by the filter
    assert clear.summary()["conditions"] == {"weather": {"clear": 4}}
    with pytest.raises(UserError, match="time_of_day.*weather"):
        tiny(conditions={"time_of_day": "night"})
    with pytest.raises(UserError, match="two consecutive frames"):
        tiny(conditions={"weather": "fog"})


def test_terminal_rule_uses_the_sensor_range():
    assert tiny(sensor_range_m=100.0).terminals.sum() == 0     # 46 m is far from a 100 m edge
    assert tiny(exit_margin_m=7.0).terminals.sum() == 0         # moved out 6 m only
    assert tiny(sensor_range_m=50.0).terminals.tolist() == [0, 0, 1, 0, 0, 0]


def test_no_track_of_that_direction_says_what_there_is():
    with pytest.raises(UserError) as e:
        build_dataset([tiny_log()], 1, "right", RewardConfig(), lateral_offset=offset_abs_y_plus,
                      lane_width_m=3.0)
    assert "straight 3" in str(e.value) and "left 1" in str(e.value) and "right 0" in str(e.value)
    with pytest.raises(UserError, match="direction 'unknown'"):
        build_dataset([tiny_log()], 1, "unknown", RewardConfig(), lateral_offset=offset_abs_y_plus,
                      lane_width_m=3.0)


def test_bad_lateral_offset_is_refused():
    with pytest.raises(UserError, match="non-finite"):
        tiny(lateral_offset=lambda x, y, yaw: np.full(np.shape(x), np.nan))


def test_two_logs_number_episodes_on():
    ds = build_dataset([tiny_log(), tiny_log()], 1, "straight", RewardConfig(), lateral_offset=offset_abs_y_plus,
                       lane_width_m=3.0)
    assert ds.episode.tolist() == [0, 0, 0, 1, 1, 2, 3, 3, 3, 4, 4, 5]
    assert len(ds.meta["sources"]) == 2 and ds.meta["sources"][0]["kind"] == "dataframe"


# ----------------------------------------------------------------------------- a short recording

@pytest.fixture(scope="session")
def recorded(tmp_path_factory):
    from testbed.twin.record import record

    out = tmp_path_factory.mktemp("rl-rec") / "i1.parquet"
    record(1, "middle", minutes=3.0, seed=3, out=out, progress=False)
    return out


@pytest.fixture(scope="session")
def straight(recorded):
    return build_dataset([recorded], 1, "straight")


def test_recorded_dataset_shapes_and_meta(straight, recorded):
    ds = straight
    assert len(ds) > 500 and ds.n_episodes >= 5
    for key, (dtype, tail) in ARRAYS.items():
        a = getattr(ds, key)
        assert a.dtype == dtype and a.shape == (len(ds),) + tail, key
    m = ds.meta
    assert m["intersection"] == "intersection-1" and m["direction"] == "straight"
    assert m["sources"][0]["path"] == str(recorded.resolve()) and len(m["sources"][0]["sha256"]) == 64
    assert m["lateral_offset"].endswith("LaneMap.movement_offset") and m["lane_width_m"] > 2
    assert m["observation"]["max_range_m"] == 30.0 and len(m["observation"]["fields"]) == 36
    assert m["action"]["fields"] == ["v_x", "v_y", "yaw_rate"]
    assert m["counts"]["transitions"] == len(ds) and m["reward"] == RewardConfig(v_max_kmh="route").to_dict()
    assert m["v_max"]["from"] == "route speed limit (network)" and set(m["v_max"]["kmh_per_route"].values()) == {20.0}
    s = ds.summary()
    assert s["transitions"] == len(ds) and s["episodes"] == ds.n_episodes
    assert s["terminals"] + s["timeouts"] == ds.n_episodes
    assert set(s["terms"]) == {"safety", "effi", "dev"} and set(s["actions"]) == {"v_x", "v_y", "yaw_rate"}
    json.dumps(s)


def test_recorded_actions_are_finite_differences_of_the_log(straight, recorded):
    ds = straight
    df = load_log(recorded)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(ds), size=60, replace=False):
        ego = slot(ds.observations[i], "ego").astype(np.float64)
        rows = df[(np.abs(df.t - ds.t[i]) < 1e-9) & (np.abs(df.x - ego[3]) < 1e-4) & (np.abs(df.y - ego[4]) < 1e-4)]
        assert len(rows) == 1, "the ego state is one row of the log"
        r0 = rows.iloc[0]
        nxt = df[(df.track_id == r0.track_id) & (df.frame == r0.frame + 1)]
        assert len(nxt) == 1
        r1 = nxt.iloc[0]
        dt = r1.t - r0.t
        expected = [(r1.x - r0.x) / dt, (r1.y - r0.y) / dt, wrap_angle(r1.yaw - r0.yaw) / dt]
        np.testing.assert_allclose(ds.actions[i], expected, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(slot(ds.next_observations[i], "ego")[3:5], [r1.x, r1.y], atol=1e-4)


def test_recorded_episode_boundaries(straight, recorded):
    ds = straight
    ep = ds.episode
    same = ep[1:] == ep[:-1]
    # inside an episode: consecutive frames, and o_{t+1} of one transition is o_t of the next
    np.testing.assert_allclose(np.diff(ds.t)[same], FRAME_PERIOD_S, atol=1e-6)
    np.testing.assert_array_equal(ds.next_observations[:-1][same], ds.observations[1:][same])
    # exactly one end flag per episode, on its last transition
    last = np.r_[~same, True]
    done = ds.terminals + ds.timeouts
    assert done.max() == 1 and (done == last).all()
    assert ds.terminals.sum() >= 1
    # terminals drove out: their last position is near the 50 m edge of the sensor range
    end_xy = slot(ds.next_observations[ds.terminals == 1], "ego")[:, 3:5]
    assert (np.hypot(end_xy[:, 0], end_xy[:, 1]) >= 45.0).all()
    # episodes still running when the log ends are timeouts, never terminals
    t_end = load_log(recorded)["t"].max()
    at_end = np.abs(ds.t + FRAME_PERIOD_S - t_end) < 1e-6
    assert (ds.terminals[at_end] == 0).all()


def test_recorded_rewards_recompute_from_the_file(straight):
    ds = straight
    cfg = RewardConfig()
    r = reward_from_observation(ds.next_observations, "straight", ds.lateral_offset.astype(np.float64),
                                ds.meta["lane_width_m"], cfg)
    np.testing.assert_array_equal(np.asarray(r.total, dtype=np.float32), ds.rewards)
    np.testing.assert_array_equal(r.terms().astype(np.float32), ds.reward_terms)
    terms = ds.reward_terms.astype(np.float64)
    np.testing.assert_allclose(ds.rewards, terms @ [0.5, 0.3, 0.2], rtol=1e-5, atol=1e-6)
    # Delta at t+1 is the distance to one straight route's centreline, the same all along an episode
    from testbed.rl.lanes import LaneMap

    routes = LaneMap.for_intersection(1).routes("straight")
    for ep in np.unique(ds.episode)[:8]:
        rows = ds.episode == ep
        e = slot(ds.next_observations[rows], "ego").astype(np.float64)
        per_route = [np.abs(r.offset(e[:, 3], e[:, 4]) - ds.lateral_offset[rows]).max() for r in routes]
        assert min(per_route) < 1e-3, ep


def test_recorded_log_must_be_of_the_intersection(recorded):
    with pytest.raises(UserError, match="recorded at intersection-1"):
        build_dataset([recorded], 2, "straight")


# ----------------------------------------------------------------------------- the file

def test_save_load_round_trip(tmp_path, straight):
    ds = straight
    path = ds.save(tmp_path / "straight.data")  # the exact name, no ".npz" appended
    assert path.exists() and path.name == "straight.data"
    back = load_dataset(path)
    for key in ARRAYS:
        a, b = getattr(ds, key), getattr(back, key)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), key
    assert back.meta == json.loads(json.dumps(ds.meta))
    assert dataset_sha256(path) == ds.sha256()
    again = ds.save(tmp_path / "again.npz")
    assert dataset_sha256(again) == dataset_sha256(path)
    with np.load(path, allow_pickle=False) as z:  # what another loader does
        assert set(z.files) == set(ARRAYS) | {"meta_json"}
        assert json.loads(str(z["meta_json"]))["direction"] == "straight"


def test_round_trip_keeps_condition_tags(tmp_path):
    ds = tiny()
    back = load_dataset(ds.save(tmp_path / "tiny.npz"))
    assert back.conditions["weather"].tolist() == ds.conditions["weather"].tolist()
    assert back.sha256() == ds.sha256()


def _good_arrays():
    ds = tiny()
    arrays = dict(ds.arrays())
    arrays.pop("condition_weather")
    arrays["meta_json"] = np.array(json.dumps(ds.meta))
    return arrays


def _mutations():
    def drop(key):
        return lambda a: a.pop(key)

    def setkey(key, value):
        return lambda a: a.__setitem__(key, value(a))

    def nan_reward(a):
        a["rewards"] = a["rewards"].copy()
        a["rewards"][1] = np.nan

    return {
        "missing rewards": (drop("rewards"), "missing key"),
        "missing meta": (drop("meta_json"), "meta_json"),
        "float64 observations": (setkey("observations", lambda a: a["observations"].astype(np.float64)), "dtype"),
        "wrong obs width": (setkey("observations", lambda a: a["observations"][:, :35].copy()), "shape"),
        "short actions": (setkey("actions", lambda a: a["actions"][:-1].copy()), "rows"),
        "nan reward": (nan_reward, "NaN"),
        "object array": (setkey("meta_json", lambda a: np.array([{"x": 1}], dtype=object)), "not a transition"),
        "terminal 2": (setkey("terminals", lambda a: np.full_like(a["terminals"], 2.0)), "only 0 and 1"),
        "episodes out of order": (setkey("episode", lambda a: a["episode"][::-1].copy()), "episode"),
        "meta not json": (setkey("meta_json", lambda a: np.array("{not json")), "JSON"),
        "stray key": (setkey("weights", lambda a: np.zeros(3)), "unknown key"),
    }


@pytest.mark.parametrize("name", list(_mutations()))
def test_bad_files_are_refused(tmp_path, name):
    mutate, message = _mutations()[name]
    arrays = _good_arrays()
    mutate(arrays)
    path = tmp_path / "bad.npz"
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(UserError, match=message):
        load_dataset(path)


def test_files_that_are_not_datasets(tmp_path):
    with pytest.raises(UserError, match="no such"):
        load_dataset(tmp_path / "absent.npz")
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(UserError, match="not a transition dataset"):
        load_dataset(text)
    npy = tmp_path / "array.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(UserError, match="not a transition dataset"):
        load_dataset(npy)
    with pytest.raises(UserError, match="directory"):
        load_dataset(tmp_path)


# ----------------------------------------------------------------------------- one lane reference for r_dev

def _turning_log(shift_m: float) -> pd.DataFrame:
    """Two right-turning cars at intersection 1, each on its own approach's right-turn centreline shifted
    ``shift_m`` to its left, 0.5 m a frame (5 m/s), from 25 m before the junction to 25 m after it."""
    from testbed.rl.lanes import LaneMap

    rows = []
    for tid, route in enumerate(LaneMap.for_intersection(1).routes("right")[:2], start=1):
        s_mid = float(np.argmin(np.hypot(*route.centreline.T)) * (route.s_m[1] - route.s_m[0]))
        for f, s in enumerate(np.arange(s_mid - 25.0, s_mid + 25.0, 0.5)):
            x, y, h = route.point_at(s)
            rows.append(_row(f, tid, "car", x - shift_m * math.sin(h), y + shift_m * math.cos(h), h, 5.0, "right"))
    return pd.DataFrame(rows).drop(columns="weather")


def test_delta_is_measured_against_the_tracks_own_movement_as_in_the_evaluation():
    """Training and evaluation score lane keeping against one reference: the centreline of the
    movement (approach lane, junction-internal lane, exit lane), as PassMeter's route.project; not the
    nearest lane of any movement, which inside the junction is often another movement's lane."""
    from testbed.rl.lanes import LaneMap

    lm = LaneMap.for_intersection(1)
    shift = 0.8
    log = _turning_log(shift)
    ds = build_dataset([log], 1, "right", RewardConfig())
    assert ds.meta["lateral_offset"].endswith("LaneMap.movement_offset")
    assert ds.meta["traffic_side"] in ("left", "right") and ds.meta["crossing_turn"] in ("left", "right")
    assert sum(ds.meta["v_max"]["tracks_per_route"].values()) == 2
    np.testing.assert_allclose(ds.lateral_offset, shift, atol=5e-3)  # every point (0.5 m polyline), junction too
    # the nearest-lane reference the datasets used before disagrees inside the junction
    e = slot(ds.next_observations, "ego").astype(np.float64)
    nearest = lm.lateral_offset(e[:, 3], e[:, 4], e[:, 5])
    assert np.max(np.abs(nearest - shift)) > 0.3
    # r_dev of the dataset is the evaluation's: 1 - 2 |route.project| / w
    np.testing.assert_allclose(ds.reward_terms[:, 2], 1 - 2 * shift / lm.lane_width_m, atol=5e-3)


def test_movement_offset_gives_each_track_its_own_route():
    from testbed.rl.lanes import LaneMap

    lm = LaneMap.for_intersection(1)
    routes = lm.routes("right")
    pts = [r.point_at(np.linspace(0, r.length_m, 40)) for r in routes[:3]]
    x = np.concatenate([p[0] for p in pts]) + 0.25
    y = np.concatenate([p[1] for p in pts])
    track = np.repeat([7, 3, 11], 40)
    off, idx, cand = lm.movement_offset(x, y, "right", track)
    assert [r.name for r in cand] == [r.name for r in routes]
    np.testing.assert_array_equal(idx, np.repeat([0, 1, 2], 40))
    for k in range(3):
        np.testing.assert_allclose(off[idx == k], routes[k].offset(x[idx == k], y[idx == k]))
    assert off.max() <= 0.25 + 1e-9


def test_v_max_from_the_route_per_intersection():
    """v_max_kmh: route gives r_effi the speed limit of the track's route from the network: 20 km/h on #1's
    right turns, 30 km/h on #2's (whose roads are 40 / 30 km/h); a number stays one v_max for all."""
    from testbed.rl.lanes import LaneMap

    route_cfg = RewardConfig(v_max_kmh="route")
    assert {route_cfg.for_route(r).v_max_kmh for r in LaneMap.for_intersection(1).routes("right")} == {20.0}
    two = LaneMap.for_intersection(2)
    assert {route_cfg.for_route(r).v_max_kmh for r in two.routes("right")} == {30.0}
    assert {route_cfg.for_route(r).v_max_kmh for r in two.routes("straight")} >= {40.0}
    assert RewardConfig(v_max_kmh=25.0).for_route(two.routes("right")[0]).v_max_kmh == 25.0
    with pytest.raises(UserError, match="for_route"):
        route_cfg.v_max_mps  # noqa: B018
    # the dataset: 5 m/s is 0.9 of 20 km/h at #1
    ds = build_dataset([_turning_log(0.0)], 1, "right", route_cfg)
    np.testing.assert_allclose(ds.reward_terms[:, 1], 5.0 / (20.0 / 3.6), rtol=1e-5)
    assert set(ds.meta["v_max"]["kmh_per_route"].values()) == {20.0}
    with pytest.raises(UserError, match="lateral_offset"):
        build_dataset([_turning_log(0.0)], 1, "right", route_cfg, lateral_offset=offset_abs_y_plus)


def test_hil_traffic_is_never_training_data():
    """A simulated log recorded with a world seed >= 1000 (the HiL matrix's traffic) is refused; the
    seeds of the logs used are in the dataset's meta (and from there in the bundle's manifest)."""
    log = tiny_log()
    log.attrs["metadata"] = {"seed": 1000}
    with pytest.raises(UserError, match="world seed 1000; training data uses world seeds 0..999"):
        build_dataset([log], 1, "straight", RewardConfig(), lateral_offset=offset_abs_y_plus, lane_width_m=3.0)
    log.attrs["metadata"] = {"seed": 21}
    ds = build_dataset([log, tiny_log()], 1, "straight", RewardConfig(), lateral_offset=offset_abs_y_plus,
                       lane_width_m=3.0)
    assert ds.meta["world_seeds"] == [21]
