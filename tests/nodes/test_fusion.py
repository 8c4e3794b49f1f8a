"""The CAV's onboard perception and its late fusion with CP, on hand-built frames (no SUMO)."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.nodes.cp_message import CpMessage, decode, encode, from_perceived
from testbed.nodes.fusion import (
    SOURCE_BOTH,
    SOURCE_CP,
    SOURCE_ONBOARD,
    FusedObjects,
    OnboardPerception,
    fuse,
    onboard_spec,
)
from testbed.twin.frame import CATEGORY_CODE, GroundTruthFrame, PerceivedFrame

EGO = "cav-1"
EGO_XY = (20.0, 5.0)

#: (id, category, x, y, yaw, length, width) around the ego at (20, 5), RSU frame
SCENE = [
    (EGO, "car", 20.0, 5.0, 0.0, 4.5, 1.8),
    ("ahead", "car", 30.0, 5.0, 0.0, 4.5, 1.8),  # 10 m east: seen
    ("bus", "bus", 20.0, 17.0, 0.0, 12.0, 2.5),  # 12 m north, broadside: seen
    ("hidden", "car", 20.0, 25.0, 0.0, 4.5, 1.8),  # 20 m north, right behind the bus: hidden
    ("far", "car", 80.0, 5.0, 0.0, 4.5, 1.8),  # 60 m east: beyond the 40 m range
    ("walker", "pedestrian", 12.0, -1.0, 1.0, 0.5, 0.5),  # 10 m south-west: seen
    ("south", "car", 20.0, -15.0, np.pi / 2, 4.5, 1.8),  # 20 m south: seen
]
SEEN = {"ahead", "bus", "walker", "south"}


def gt_frame(k: int, rows=SCENE, v: dict[str, tuple[float, float]] | None = None) -> GroundTruthFrame:
    """Frame k of the scene; ``v``: velocity (vx, vy) per id, positions move with it from frame 0."""
    v = v or {}
    ids = [r[0] for r in rows]
    vel = np.array([v.get(i, (0.0, 0.0)) for i in ids])
    t = 0.1 * k
    yaw = np.array([r[4] for r in rows])
    c, s = np.cos(yaw), np.sin(yaw)
    return GroundTruthFrame(
        t=t, frame=k, sumo_id=ids, category=np.array([CATEGORY_CODE[r[1]] for r in rows], dtype=np.int8),
        length=np.array([r[5] for r in rows]), width=np.array([r[6] for r in rows]),
        x=np.array([r[2] for r in rows]) + vel[:, 0] * t, y=np.array([r[3] for r in rows]) + vel[:, 1] * t,
        yaw=yaw, v=np.hypot(vel[:, 0], vel[:, 1]), v_lon=vel[:, 0] * c + vel[:, 1] * s,
        v_lat=vel[:, 1] * c - vel[:, 0] * s)


def exact_sensor(**kw) -> OnboardPerception:
    spec = onboard_spec(detection_probability=1.0, position_sd_m=0.0, heading_sd_rad=0.0, size_sd_m=0.0,
                        false_positives_per_frame=0.0, detection_range_falloff=0.0, **kw)
    return OnboardPerception(spec, EGO, np.random.default_rng(0))


def run_onboard(sensor: OnboardPerception, frames: int = 5, rows=SCENE, v=None,
                ego_xy=None) -> PerceivedFrame:
    out = None
    for k in range(frames):
        out = sensor.perceive(gt_frame(k, rows, v), None if ego_xy is None else ego_xy(k))
    return out


def perfect_rsu(gt: GroundTruthFrame, *, rsu_id: int = 1, origin_xy=(0.0, 0.0), t: float | None = None,
                keep=None) -> CpMessage:
    """What a perfect RSU at the map position origin_xy would send (decoded from the wire)."""
    sel = np.array([keep is None or i in keep for i in gt.sumo_id])
    pf = PerceivedFrame(
        t=gt.t if t is None else t, frame=gt.frame, rsu_id=f"rsu-{rsu_id}", track_id=np.arange(len(gt))[sel] + 100,
        category=gt.category[sel], length=gt.length[sel], width=gt.width[sel], x=gt.x[sel] - origin_xy[0],
        y=gt.y[sel] - origin_xy[1], yaw=gt.yaw[sel], v=gt.v[sel], v_lon=gt.v_lon[sel], v_lat=gt.v_lat[sel],
        sumo_id=[i for i, s in zip(gt.sumo_id, sel) if s])
    return decode(encode(from_perceived(pf, rsu_id=rsu_id, seq=gt.frame, origin_xy=origin_xy)))


def states(rows: list[tuple[str, float, float]], v_lon: float = 0.0) -> np.ndarray:
    """(category, x, y) -> state rows with a car's or pedestrian's size, heading east."""
    out = []
    for cat, x, y in rows:
        size = (0.5, 0.5) if cat == "pedestrian" else (4.5, 1.8)
        out.append([CATEGORY_CODE[cat], *size, x, y, 0.0, abs(v_lon), v_lon, 0.0])
    return np.array(out, dtype=float).reshape(-1, 9)


def cp_msg(rows: list[tuple[str, float, float]], *, t: float = 1.0, rsu_id: int = 1, origin_xy=(0.0, 0.0),
           v_lon: float = 0.0, var: float = 0.15 ** 2) -> CpMessage:
    s = states(rows, v_lon)
    n = len(s)
    pf = PerceivedFrame(t=t, frame=10, rsu_id="rsu", track_id=np.arange(n) + 500, category=s[:, 0].astype(np.int8),
                        length=s[:, 1], width=s[:, 2], x=s[:, 3], y=s[:, 4], yaw=s[:, 5], v=s[:, 6], v_lon=s[:, 7],
                        v_lat=s[:, 8])
    return decode(encode(from_perceived(pf, rsu_id=rsu_id, seq=1, origin_xy=origin_xy, position_sd_m=np.sqrt(var))))


# -- onboard perception ---------------------------------------------------------------------------------

def test_onboard_perception_detects_what_it_should():
    out = run_onboard(exact_sensor())
    assert out.rsu_id == EGO
    assert set(out.sumo_id) == SEEN  # not the ego, not the car behind the bus, not the far car
    gt = gt_frame(4)
    for j, label in enumerate(out.sumo_id):
        i = gt.sumo_id.index(label)
        np.testing.assert_allclose([out.x[j], out.y[j], out.length[j], out.width[j]],
                                   [gt.x[i], gt.y[i], gt.length[i], gt.width[i]], atol=1e-6)
        assert out.category[j] == gt.category[i] and out.v[j] < 1e-9
    # the bus is what hides it: without the bus the car behind is seen
    no_bus = [r for r in SCENE if r[0] != "bus"]
    assert set(run_onboard(exact_sensor(), rows=no_bus).sumo_id) == SEEN - {"bus"} | {"hidden"}
    # and the far car is only out of range: a 70 m sensor sees it
    assert "far" in run_onboard(exact_sensor(range_m=70.0)).sumo_id


def test_onboard_sensor_is_lower_than_the_rsus():
    # a car 8 m ahead hides a car 14 m ahead from a roof sensor, not from a 5 m pole
    rows = [(EGO, "car", 0.0, 0.0, 0.0, 4.5, 1.8), ("near", "car", 8.0, 0.0, 0.0, 4.5, 1.8),
            ("behind", "car", 14.0, 0.0, 0.0, 4.5, 1.8)]
    assert set(run_onboard(exact_sensor(), rows=rows).sumo_id) == {"near"}
    assert set(run_onboard(exact_sensor(sensor_height_m=5.0), rows=rows).sumo_id) == {"near", "behind"}


def test_the_ego_is_never_in_its_own_onboard_output():
    sensor = OnboardPerception(onboard_spec(false_positives_per_frame=0.0), EGO, np.random.default_rng(1))
    for k in range(30):
        out = sensor.perceive(gt_frame(k))
        assert EGO not in out.sumo_id
        assert (np.hypot(out.x - EGO_XY[0], out.y - EGO_XY[1]) > 5.0).all()
    assert len(out) >= 3  # the ego's own box (it contains the sensor) hides nothing
    # the position may come from outside the frame (ego absent from the ground truth)
    rows = [r for r in SCENE if r[0] != EGO]
    assert set(run_onboard(exact_sensor(), rows=rows, ego_xy=lambda k: EGO_XY).sumo_id) == SEEN
    with pytest.raises(ValueError, match=EGO):
        exact_sensor().perceive(gt_frame(0, rows))


def test_onboard_velocities_are_over_the_ground_while_the_cav_moves():
    v = {EGO: (10.0, 0.0), "south": (0.0, 5.0)}  # the CAV drives east at 10 m/s, "south" drives north
    out = run_onboard(exact_sensor(), frames=15, v=v)
    speed = dict(zip(out.sumo_id, out.v.tolist()))
    assert speed["bus"] < 0.2 and speed["walker"] < 0.2
    assert speed["south"] == pytest.approx(5.0, abs=0.2)
    gt = gt_frame(14, v=v)
    j, i = out.sumo_id.index("south"), gt.sumo_id.index("south")
    assert (out.x[j], out.y[j]) == pytest.approx((gt.x[i], gt.y[i]), abs=1e-3)  # RSU frame, not the CAV's


# -- fusion -------------------------------------------------------------------------------------------

def by_label(fused: FusedObjects, gt: GroundTruthFrame) -> dict[str, int]:
    """The source of the fused object at each ground-truth object's position (-1: none there)."""
    out = {}
    for i, label in enumerate(gt.sumo_id):
        d = np.hypot(fused.states[:, 3] - gt.x[i], fused.states[:, 4] - gt.y[i])
        hits = (d < 0.5).nonzero()[0]
        assert len(hits) <= 1, f"{label} is in the fused list {len(hits)} times"
        out[label] = int(fused.source[hits[0]]) if len(hits) else -1
    return out


def test_cp_adds_the_occluded_and_the_far_objects_without_duplicates():
    onboard = run_onboard(exact_sensor())
    gt = gt_frame(4)
    cp = perfect_rsu(gt)  # the RSU sees everything, the ego included
    fused = fuse(onboard, [cp], EGO_XY, now=gt.t, max_age_s=0.3)
    src = by_label(fused, gt)
    assert src[EGO] == -1  # the RSU's copy of the ego is dropped
    assert src["hidden"] == SOURCE_CP  # occluded from the CAV: only CP has it
    assert src["far"] == SOURCE_CP  # beyond the onboard range: only CP has it
    assert all(src[k] == SOURCE_BOTH for k in SEEN)  # seen by both: kept once
    assert (fused.n_onboard, fused.n_cp, fused.n_matched, fused.n_cp_only, fused.n_ego_dropped) == (4, 6, 4, 2, 1)
    assert len(fused) == fused.n_onboard + fused.n_cp_only == 6
    assert fused.rsus_used == [1]
    cp_only = fused.source == SOURCE_CP
    np.testing.assert_array_equal(np.sort(fused.object_id[cp_only]), [103, 104])  # the RSU's track ids
    assert (fused.rsu_id[fused.source == SOURCE_ONBOARD] == -1).all() and (fused.rsu_id[~cp_only] == 1).all()
    assert fused.source_names.count("both") == 4
    # without CP the CAV knows only what it sees
    alone = fuse(onboard, [], EGO_XY, now=gt.t, max_age_s=0.3)
    assert len(alone) == 4 and (alone.source == SOURCE_ONBOARD).all() and alone.n_cp == 0


def test_a_matched_object_is_blended_not_duplicated():
    onboard = states([("car", 10.0, 0.0)])
    cp = cp_msg([("car", 10.6, 0.3)], var=0.0225)
    fused = fuse(onboard, [cp], (0.0, 0.0), now=1.0, max_age_s=0.3, onboard_var_m2=0.01)
    assert len(fused) == 1 and fused.source[0] == SOURCE_BOTH and fused.n_matched == 1 and fused.n_cp_only == 0
    w_on, w_cp = 1 / 0.01, 1 / np.float32(0.0225)
    assert fused.states[0, 3] == pytest.approx((10.0 * w_on + 10.6 * w_cp) / (w_on + w_cp), abs=1e-5)
    assert fused.states[0, 4] == pytest.approx((0.0 * w_on + 0.3 * w_cp) / (w_on + w_cp), abs=1e-5)
    assert fused.var_x[0] == pytest.approx(1 / (w_on + w_cp))
    np.testing.assert_array_equal(fused.states[0, [0, 1, 2, 5, 6, 7, 8]], onboard[0, [0, 1, 2, 5, 6, 7, 8]])
    # beyond the gate it is another object
    far = fuse(onboard, [cp_msg([("car", 12.5, 0.0)])], (0.0, 0.0), now=1.0, max_age_s=0.3)
    assert len(far) == 2 and far.n_matched == 0 and far.n_cp_only == 1


def test_association_is_one_to_one_and_respects_the_coarse_class():
    onboard = states([("car", 0.0, 10.0), ("pedestrian", 20.0, 10.0)])
    cp = cp_msg([("car", 0.6, 10.0), ("car", 0.2, 10.0), ("pedestrian", 0.4, 10.5), ("unknown", 20.3, 10.0),
                 ("car", 20.5, 10.0)])
    fused = fuse(onboard, [cp], (-50.0, 0.0), now=1.0, max_age_s=0.3)
    # the car matches the nearer CP car; the other CP car and the CP pedestrian next to it are added;
    # the pedestrian matches the CP "unknown" (agrees with any class) and not the CP car nearby
    assert fused.n_matched == 2 and fused.n_cp_only == 3 and len(fused) == 5
    assert fused.states[0, 3] == pytest.approx(0.0 + 0.2 * 0.01 / (0.01 + 0.0225), abs=1e-4)
    assert fused.states[1, 3] == pytest.approx(20.0 + 0.3 * 0.01 / (0.01 + 0.0225), abs=1e-4)
    added = fused.states[fused.source == SOURCE_CP]
    assert sorted(added[:, 3].round(3).tolist()) == [0.4, 0.6, 20.5]


def test_a_stale_cp_message_is_ignored():
    onboard = states([("car", 10.0, 0.0)])
    old = cp_msg([("car", 30.0, 0.0)], t=0.5, rsu_id=1)
    fresh = cp_msg([("car", 40.0, 0.0)], t=0.9, rsu_id=2)
    fused = fuse(onboard, [old, fresh], (0.0, 0.0), now=1.0, max_age_s=0.3)
    assert fused.n_stale == 1 and fused.rsus_used == [2] and len(fused) == 2
    assert sorted(fused.states[:, 3].round(6).tolist()) == [10.0, 40.0]
    assert len(fuse(onboard, [old], (0.0, 0.0), now=1.0, max_age_s=0.6)) == 2  # a longer age limit keeps it


def test_cp_is_predicted_to_now_and_moved_into_the_cavs_frame():
    # RSU 2 stands at map (100, 0); the CAV's frame has its origin at map (0, 0)
    cp = cp_msg([("car", -50.0, 3.0)], t=0.8, rsu_id=2, origin_xy=(100.0, 0.0), v_lon=10.0)
    fused = fuse(np.zeros((0, 9)), [cp], (0.0, 0.0), now=1.0, max_age_s=0.3)
    assert (fused.states[0, 3], fused.states[0, 4]) == pytest.approx((52.0, 3.0), abs=1e-4)  # 50 + 10 m/s * 0.2 s
    assert fused.var_x[0] == pytest.approx(np.float32(0.15 ** 2) + 0.2 ** 2, rel=1e-5)
    still = fuse(np.zeros((0, 9)), [cp], (0.0, 0.0), now=1.0, max_age_s=0.3, predict=False)
    assert still.states[0, 3] == pytest.approx(50.0, abs=1e-4)
    # the CAV's frame may itself be offset: origin_xy is its map origin
    shifted = fuse(np.zeros((0, 9)), [cp], (0.0, 0.0), now=1.0, max_age_s=0.3, origin_xy=(40.0, -1.0))
    assert (shifted.states[0, 3], shifted.states[0, 4]) == pytest.approx((12.0, 4.0), abs=1e-4)


def test_two_rsus_seeing_a_hidden_object_add_it_once():
    gt = gt_frame(4)
    onboard = run_onboard(exact_sensor())
    rsu1 = perfect_rsu(gt, rsu_id=1, keep={"hidden", EGO})
    rsu2 = perfect_rsu(gt, rsu_id=2, origin_xy=(60.0, 40.0), keep={"hidden", "bus", "far"})
    fused = fuse(onboard, [rsu1, rsu2], EGO_XY, now=gt.t, max_age_s=0.3)
    src = by_label(fused, gt)
    assert src["hidden"] == SOURCE_CP and src["far"] == SOURCE_CP and src["bus"] == SOURCE_BOTH
    assert fused.n_cp == 4 and fused.n_ego_dropped == 1 and fused.n_cp_only == 2 and len(fused) == 6
    assert fused.rsus_used == [1, 2]


def test_ego_gate_can_be_turned_off_and_empty_inputs():
    cp = cp_msg([("car", 0.5, 0.0)])
    assert fuse(np.zeros((0, 9)), [cp], (0.0, 0.0), now=1.0, max_age_s=0.3).n_ego_dropped == 1
    kept = fuse(np.zeros((0, 9)), [cp], (0.0, 0.0), now=1.0, max_age_s=0.3, ego_gate_m=None)
    assert len(kept) == 1 and kept.n_ego_dropped == 0
    empty = fuse(np.zeros((0, 9)), [], (0.0, 0.0), now=1.0, max_age_s=0.3)
    assert len(empty) == 0 and empty.states.shape == (0, 9)
    none = fuse(np.zeros((0, 9)), [CpMessage(rsu_id=3, frame=0, seq=0, t=1.0)], (0.0, 0.0), now=1.0)
    assert len(none) == 0 and none.rsus_used == [3]


def test_fusion_of_a_hundred_objects_each_side():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-100, 100, (100, 2))
    onboard = states([("car", x, y) for x, y in xy])
    cp = cp_msg([("car", x + 0.3, y) for x, y in xy[:60]] + [("car", x, y + 50) for x, y in xy[60:]])
    fused = fuse(onboard, [cp], (500.0, 500.0), now=1.0, max_age_s=0.3)
    # the 60 shifted copies match their originals unless two cars are close enough to swap
    assert fused.n_matched >= 55 and len(fused) == 100 + fused.n_cp_only
