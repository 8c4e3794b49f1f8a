"""The observation encoder: front areas, nearest object, empty slots, batch == single, speed."""

from __future__ import annotations

import math
import timeit

import numpy as np
import pytest

from testbed.rl.observation import (
    AREAS,
    EMPTY_BEARING_RAD,
    MIN_OBJECT_SIZE_M,
    OBS_DIM,
    OBS_FIELDS,
    STATE_DIM,
    empty_slots,
    empty_state,
    encode_frames,
    encode_observation,
    front_areas,
    front_areas_frames,
    slot,
)
from testbed.rl.reward import slot_ttc

LF, MF, RF = 0, 1, 2
EGO_L, EGO_W = 4.0, 2.0  # ego: front bumper 2 m ahead of its centre, sides 1 m either way


def state(x, y, yaw=0.0, v=0.0, c=0, l=4.0, w=1.8, v_lat=0.0):
    return np.array([c, l, w, x, y, yaw, math.hypot(v, v_lat), v, v_lat], dtype=np.float64)


def ego_at(x=0.0, y=0.0, yaw=0.0, v=5.0):
    return state(x, y, yaw, v, c=0, l=EGO_L, w=EGO_W)


def body_to_rsu(ego, lon, lat):
    """A point given in the ego's body frame (ahead, to the left), in the RSU frame."""
    c, s = math.cos(ego[5]), math.sin(ego[5])
    return ego[3] + lon * c - lat * s, ego[4] + lon * s + lat * c


def placed(ego, points, **kw):
    return np.array([state(*body_to_rsu(ego, lon, lat), **kw) for lon, lat in points]).reshape(-1, STATE_DIM)


def test_layout_constants():
    assert OBS_DIM == 36 and STATE_DIM == 9 and AREAS == ("LF", "MF", "RF")
    assert len(OBS_FIELDS) == 36 and OBS_FIELDS[0] == "ego.c" and OBS_FIELDS[-1] == "RF.v_lat"


def test_areas_with_hand_placed_objects():
    ego = ego_at()
    objs = placed(ego, [(5.0, 0.0), (5.0, 3.0), (5.0, -3.0)])
    assert front_areas(ego, objs, 30.0).tolist() == [1, 0, 2]


@pytest.mark.parametrize("lon, lat, area", [
    (2.0, 0.0, None),     # centre exactly on the front bumper line: BK (lon <= l/2)
    (1.9, 0.0, None),     # behind the bumper
    (-6.0, 0.0, None),    # behind the ego
    (0.0, 5.0, None),     # abeam on the left: not front
    (2.01, 0.0, MF),      # just past the bumper
    (8.0, 1.0, MF),       # exactly on the extended left side: MF (|lat| <= w/2)
    (8.0, -1.0, MF),      # exactly on the extended right side
    (8.0, 1.01, LF),
    (8.0, -1.01, RF),
    (2.5, 20.0, LF),      # far to the left but ahead of the bumper
    (30.0, 0.0, MF),      # exactly at the range: kept
    (30.01, 0.0, None),   # beyond the range: ignored
    (21.0, 21.0, LF),     # 29.7 m from the centre: within the range
    (22.0, 22.0, None),   # 31.1 m from the centre: beyond it, though 22 m along each axis
])
def test_area_boundaries(lon, lat, area):
    ego = ego_at()
    got = front_areas(ego, placed(ego, [(lon, lat)]), 30.0)
    expected = [-1, -1, -1]
    if area is not None:
        expected[area] = 0
    assert got.tolist() == expected


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, 2.5, math.pi, -math.pi / 2, -2.2, -0.3])
def test_areas_follow_the_egos_heading(yaw):
    ego = ego_at(12.0, -7.0, yaw)
    pts = [(6.0, 0.3), (4.0, 2.5), (9.0, -4.0), (1.5, 0.0), (-5.0, 3.0), (10.0, 40.0)]
    objs = placed(ego, pts)
    assert front_areas(ego, objs, 30.0).tolist() == [1, 0, 2]
    # the same picture seen by a batch of egos
    states = np.vstack([ego, objs])
    idx = front_areas_frames(states, np.zeros(len(states), dtype=int), [0], 30.0)
    assert idx.tolist() == [[2, 1, 3]]


def test_nearest_object_wins_and_ties_go_to_the_first():
    ego = ego_at()
    objs = placed(ego, [(12.0, 0.0), (6.0, 0.5), (9.0, -0.2), (7.0, 4.0), (7.0, -4.0), (7.0, 4.0)])
    assert front_areas(ego, objs, 30.0).tolist() == [3, 1, 4]
    tie = placed(ego, [(6.0, 0.0), (6.0, 0.0)])
    assert front_areas(ego, tie, 30.0).tolist() == [-1, 0, -1]


def test_the_ego_itself_lands_behind_the_bumper():
    ego = ego_at(3.0, 4.0, 1.0)
    assert front_areas(ego, ego[None, :], 30.0).tolist() == [-1, -1, -1]
    assert front_areas(ego, np.zeros((0, STATE_DIM)), 30.0).tolist() == [-1, -1, -1]


def test_encoding_keeps_neighbours_in_the_rsu_frame():
    ego = ego_at(10.0, 5.0, 0.4)
    objs = placed(ego, [(7.0, 3.0), (6.0, 0.0), (8.0, -2.5)], v=3.0, c=4, l=1.8, w=0.6)
    o = encode_observation(ego, objs, 30.0)
    assert o.shape == (36,) and o.dtype == np.float32
    np.testing.assert_array_equal(slot(o, "ego"), ego.astype(np.float32))
    for name, i in zip(AREAS, (0, 1, 2)):
        np.testing.assert_array_equal(slot(o, name), objs[i].astype(np.float32))
    assert not empty_slots(o).any()


def test_empty_area_encoding():
    ego = ego_at(-4.0, 2.0, 0.9, v=6.0)
    ego[8] = 0.4  # some lateral speed too
    o = encode_observation(ego, np.zeros((0, STATE_DIM)), 25.0)
    assert empty_slots(o).all()
    for k, name in enumerate(AREAS):
        s = slot(o, name).astype(np.float64)
        b = ego[5] + EMPTY_BEARING_RAD[k]
        assert s[0] == -1 and s[1] == 0 and s[2] == 0
        assert s[3] == pytest.approx(ego[3] + 25.0 * math.cos(b), abs=1e-5)
        assert s[4] == pytest.approx(ego[4] + 25.0 * math.sin(b), abs=1e-5)
        np.testing.assert_array_equal(s[5:], ego[5:].astype(np.float32))  # moves with the ego
        np.testing.assert_array_equal(s, empty_state(ego, name, 25.0).astype(np.float32))
    # the phantom lies inside its own area, at the range
    phantoms = np.array([empty_state(ego, k, 25.0) for k in range(3)])
    assert front_areas(ego, phantoms, 25.0 + 1e-6).tolist() == [0, 1, 2]
    # and it never threatens: TTC infinite
    assert np.isinf(slot_ttc(o)).all()


def test_an_empty_slot_is_never_a_real_object():
    rng = np.random.default_rng(1)
    ego = ego_at()
    # real objects that look as "empty" as they can: zero size, category 0, at the origin, static
    real = np.zeros((40, STATE_DIM))
    real[:, 3] = rng.uniform(3, 25, 40)
    real[:, 4] = rng.uniform(-15, 15, 40)
    real[:, 0] = rng.integers(0, 7, 40)
    for o in (encode_observation(ego, real, 30.0),
              encode_frames(np.vstack([ego, real]), np.zeros(41, dtype=int), [0], 30.0)[0]):
        assert not empty_slots(o).any()
        s = o.reshape(4, 9)
        assert (s[:, 0] >= 0).all() and (s[:, 1:3] >= np.float32(MIN_OBJECT_SIZE_M)).all()
    # an all-zero state at the RSU (what zero-filling would have produced) is a real car there
    zero_obj = np.zeros((1, STATE_DIM))
    o = encode_observation(ego_at(-8.0, 0.0), zero_obj, 30.0)
    assert empty_slots(o).tolist() == [True, False, True]


def test_batch_matches_single_ego():
    rng = np.random.default_rng(7)
    rows, groups = [], []
    for g in range(30):
        n = int(rng.integers(1, 25))
        s = np.column_stack([rng.integers(0, 7, n), rng.uniform(0.3, 8, n), rng.uniform(0.3, 2.5, n),
                             rng.uniform(-40, 40, (n, 2)), rng.uniform(-math.pi, math.pi, n),
                             rng.uniform(0, 10, n), rng.uniform(-10, 10, n), rng.uniform(-1, 1, n)])
        rows.append(s)
        groups.append(np.full(n, 100 - 3 * g))  # group ids need not be sorted or dense
    states = np.vstack(rows)
    group = np.concatenate(groups)
    perm = rng.permutation(len(states))  # rows of a frame need not be together
    states, group = states[perm], group[perm]
    egos = rng.choice(len(states), size=len(states) // 2, replace=False)
    got = encode_frames(states, group, egos, 20.0)
    idx = front_areas_frames(states, group, egos, 20.0)
    for m, e in enumerate(egos):
        others = np.flatnonzero((group == group[e]) & (np.arange(len(states)) != e))
        single = front_areas(states[e], states[others], 20.0)
        assert [others[i] if i >= 0 else -1 for i in single] == idx[m].tolist()
        np.testing.assert_array_equal(got[m], encode_observation(states[e], states[others], 20.0))


def test_batch_chunks_agree(monkeypatch):
    import testbed.rl.observation as obs_mod

    rng = np.random.default_rng(3)
    n = 400
    states = np.column_stack([rng.integers(0, 7, n), rng.uniform(1, 5, n), rng.uniform(1, 2, n),
                              rng.uniform(-30, 30, (n, 2)), rng.uniform(-3, 3, n), rng.uniform(0, 8, (n, 3))])
    group = rng.integers(0, 8, n)
    whole = encode_frames(states, group, None, 30.0)
    monkeypatch.setattr(obs_mod, "_PAIR_CHUNK", 97)
    np.testing.assert_array_equal(encode_frames(states, group, None, 30.0), whole)


def test_bad_range_is_refused():
    with pytest.raises(ValueError):
        encode_observation(ego_at(), np.zeros((0, STATE_DIM)), 0.0)


def test_single_ego_encode_is_fast():
    rng = np.random.default_rng(0)
    ego = ego_at(0.0, 0.0, 0.3)
    objs = np.column_stack([rng.integers(0, 7, 20), rng.uniform(0.5, 5, 20), rng.uniform(0.5, 2, 20),
                            rng.uniform(-30, 30, (20, 2)), rng.uniform(-3, 3, 20), rng.uniform(0, 8, (20, 3))])
    n = 2000
    best = min(timeit.repeat(lambda: encode_observation(ego, objs, 30.0), number=n, repeat=3)) / n
    # measured ~30 us on one core of the dev machine; 1 ms is the whole encode+policy+decode budget,
    # so the bar is a quarter of it (generous for a shared CI core)
    assert best < 250e-6, f"encode_observation took {best * 1e6:.0f} us for 20 objects"
