"""The replay world: a recorded object log presented frame by frame, non-reactive, refused when it does not fit."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from testbed.errors import UserError
from testbed.twin import replay as replay_mod
from testbed.twin.replay import ReplayError, ReplayWorld, ensure_replay_log, file_sha256, replay_log_path
from testbed.twin.schema import sidecar_path, write_log


def make_log(rows: list[tuple], t0: float = 0.0) -> pd.DataFrame:
    """rows: (frame, track_id, category, x, y, yaw, v) -> a log frame (4.5 x 1.8 m vehicles)."""
    out = []
    for frame, tid, cat, x, y, yaw, v in rows:
        small = cat == "pedestrian"
        out.append({"t": t0 + 0.1 * frame, "frame": frame, "track_id": tid, "category": cat,
                    "length": 0.5 if small else 4.5, "width": 0.5 if small else 1.8, "x": x, "y": y, "yaw": yaw,
                    "v": v, "v_lon": v, "v_lat": 0.0, "direction": "unknown" if small else "straight"})
    return pd.DataFrame(out)


def moving_log(frames: int = 50) -> pd.DataFrame:
    """Two cars driving east and north at 5 and 3 m/s, a pedestrian from frame 10, nothing in frame 20."""
    rows = []
    for f in range(frames):
        if f == 20:
            continue
        rows.append((f, 7, "car", -30.0 + 0.5 * f, -6.4, 0.0, 5.0))
        rows.append((f, 3, "car", -10.75, -40.0 + 0.3 * f, math.pi / 2, 3.0))
        if f >= 10:
            rows.append((f, 12, "pedestrian", -20.0, -20.0 + 0.1 * (f - 10), math.pi / 2, 1.0))
    return make_log(rows)


@pytest.fixture
def log_file(tmp_path):
    return write_log(moving_log(), tmp_path / "i1.parquet",
                     metadata={"intersection": "intersection-1", "seed": 1000, "density": "mixed", "source": "test"})


def test_frames_are_the_logs_rows_frame_by_frame(log_file):
    df = moving_log()
    with ReplayWorld(1, log_file) as w:
        assert w.n_frames == 50 and w.seed == 1000 and w.sha256 == file_sha256(log_file)
        assert w.info()["log_sha256"] == w.sha256 and w.info()["traffic"] == "replay"
        for f in range(50):
            gt = w.step()
            want = df[df["frame"] == f].sort_values("track_id")
            assert gt.frame == f and gt.t == pytest.approx(0.1 * f, abs=1e-9)
            assert gt.sumo_id == [str(v) for v in want["track_id"]]
            np.testing.assert_allclose(gt.x, want["x"], atol=1e-12)
            np.testing.assert_allclose(gt.y, want["y"], atol=1e-12)
            np.testing.assert_allclose(gt.yaw, want["yaw"], atol=1e-12)
            np.testing.assert_allclose(gt.v, want["v"], atol=1e-12)
            assert not gt.parked.any()
        assert len(w.frame_at(20)) == 0  # a frame the log lacks replays empty
        with pytest.raises(ReplayError, match="the log ends"):
            w.step()


def test_the_ego_changes_nothing_in_the_frames(log_file):
    """Non-reactive: whatever the ego does (even standing on a car), the frames are the log's."""
    with ReplayWorld(1, log_file) as a, ReplayWorld(1, log_file) as b:
        b.add_ego(length_m=4.5, width_m=1.8)
        for f in range(30):
            b.move_ego(-30.0 + 0.5 * f, -6.4, 0.0)  # on top of track 7
            ga, gb = a.step(), b.step()
            assert ga.sumo_id == gb.sumo_id and np.array_equal(ga.x, gb.x) and np.array_equal(ga.y, gb.y)
        x, y, yaw, v = b.ego_pose()
        assert (x, y, yaw) == (pytest.approx(-15.5), pytest.approx(-6.4), 0.0) and v == pytest.approx(5.0)
        assert b.ego_collisions() == []  # no simulator: the env's box overlap counts collisions


def test_seek_and_excluded_tracks(log_file):
    with ReplayWorld(1, log_file) as w:
        w.seek(15)
        w.add_ego()
        w.exclude_tracks(["7"])
        assert w.step().sumo_id == ["3", "12"]
        assert w.objects_in_area(w.frame_at(15)) == w.area_counts[15] == 1  # track 7, 13.7 m from the centre
        w.seek(0)  # a new episode: nothing excluded, no ego
        assert w.ego_id is None and w.step().sumo_id == ["3", "7"]


def test_area_counts_are_the_density_count(tmp_path):
    # intersection 1: the area is 15 m around the junction centre, (-9, -9) in the RSU frame
    rows = [(f, i, "pedestrian", -9.0 + i, -9.0, 0.0, 0.0) for f in range(30) for i in range(f // 10 * 3)]
    rows += [(f, 99, "car", 30.0, 30.0, 0.0, 0.0) for f in range(30)]  # outside the area
    path = write_log(make_log(rows), tmp_path / "a.parquet", metadata={"intersection": "intersection-1"})
    with ReplayWorld(1, path) as w:
        assert w.area_counts.tolist() == [0] * 10 + [3] * 10 + [6] * 10
        assert [w.objects_in_area(w.frame_at(f)) for f in (0, 10, 29)] == [0, 3, 6]


def test_epoch_times_of_a_real_rsu_are_replayed_from_zero(tmp_path):
    path = tmp_path / "rsu.csv"
    moving_log().assign(t=lambda d: d["t"] + 1.7e9).to_csv(path, index=False)  # no sidecar, epoch seconds
    with ReplayWorld(1, path) as w:
        assert w.step().t == 0.0 and w.log_time(10) == pytest.approx(1.7e9 + 1.0)
        assert w.seed is None and w.metadata == {}


@pytest.mark.parametrize("change, match", [
    (lambda d: d.drop(columns=["yaw"]), r"i1\.csv: missing required column\(s\) yaw"),
    (lambda d: d.assign(yaw=np.degrees(d["yaw"]) + 100.0), r"i1\.csv: column 'yaw'.*degrees"),
    (lambda d: d.assign(x=d["x"] + 80.0), r"i1\.csv: columns 'x', 'y'.*not a log of intersection-1"),
    (lambda d: d.assign(t=d["frame"] * 0.2), r"i1\.csv: columns 't', 'frame': 0\.2 s per frame"),
    (lambda d: d.assign(rsu_id="rsu-2"), r"i1\.csv: column 'rsu_id' is 'rsu-2'.*intersection 2"),
    (lambda d: d.assign(rsu_id=np.where(d["frame"] % 2 == 0, "rsu-1", "rsu-9")), r"column 'rsu_id' holds 2 RSUs"),
    (lambda d: d.iloc[0:0], r"i1\.csv: the log has no rows"),
])
def test_a_malformed_or_foreign_log_is_refused_naming_file_and_column(tmp_path, change, match):
    path = tmp_path / "i1.csv"
    change(moving_log()).to_csv(path, index=False)
    with pytest.raises(UserError, match=match):
        ReplayWorld(1, path)


def test_a_log_of_the_other_intersection_is_refused_by_its_metadata(tmp_path):
    path = write_log(moving_log(), tmp_path / "i2.csv", metadata={"intersection": "intersection-2"})
    assert sidecar_path(path).is_file()
    with pytest.raises(ReplayError, match=r"i2\.csv: metadata key 'intersection' is 'intersection-2'"):
        ReplayWorld(1, path)
    ReplayWorld(2, path).close()  # the same rows are a fine log of intersection 2 (70 m range)


def test_cached_log_is_recorded_once_per_seed_and_keyed_by_it(tmp_path, monkeypatch):
    monkeypatch.setenv("LDT_CACHE_DIR", str(tmp_path / "cache"))
    calls = []

    def fake_record(intersection, density, minutes, seed, out, progress):
        calls.append((intersection, density, minutes, seed))
        write_log(moving_log(), out, metadata={"intersection": "intersection-1", "seed": seed})

    monkeypatch.setattr("testbed.twin.record.record", fake_record)
    a = ensure_replay_log(1, 1000)
    assert a == replay_log_path(1, 1000) and a.is_file() and a.parent == tmp_path / "cache" / "replay"
    assert ensure_replay_log(1, 1000) == a and calls == [(1, "mixed", 30.0, 1000)]  # reused, not recorded again
    b = ensure_replay_log(1, 1001)
    assert b != a and calls[-1][3] == 1001 and not list(a.parent.glob(".*.parquet"))  # no partial files left
    with pytest.raises(ReplayError, match="replay seed"):
        ensure_replay_log(1, -1)
    assert replay_mod.HIL_SEED_MIN == 1000


def test_the_cache_key_is_the_profiles_content_not_where_the_checkout_lies(tmp_path, monkeypatch):
    """A fresh clone (CI's /tmp/fresh) keyed the same profile, network and code anew, because the
    profile's file path was part of the key, and recorded world seed 1000 again; SUMO's striping
    model does not repeat a long recording (docs/twin.md, Determinism), so that clone replayed other
    traffic than the checkout beside it (143,867 against 144,193 rows at #1)."""
    import shutil

    from testbed.config import resolve_profile

    shipped = resolve_profile("intersection-1", "twin", "twin profile")
    elsewhere = tmp_path / "another-checkout" / "profiles" / "twin"
    elsewhere.mkdir(parents=True)
    copy = shutil.copy(shipped, elsewhere / "intersection-1.yaml")
    monkeypatch.setenv("LDT_CACHE_DIR", str(tmp_path / "cache"))
    assert replay_log_path(copy, 1000).name == replay_log_path(1, 1000).name
    edited = elsewhere / "intersection-1.yaml"
    edited.write_text(edited.read_text().replace("warmup_s: 60.0", "warmup_s: 61.0"))
    assert replay_log_path(edited, 1000).name != replay_log_path(1, 1000).name  # its content still counts


def _scenario(**rsu):
    import copy

    from testbed.config import read_yaml, resolve_profile

    data = copy.deepcopy(read_yaml(resolve_profile("experiment-pass", "scenarios", "scenario")))
    data["rsus"][0].update(rsu)
    return data


def test_a_scenario_replays_a_log_named_and_hashed_in_the_plan(log_file, tmp_path):
    from testbed.nodes.orchestrator import make_plan
    from testbed.runs.scenario import parse_scenario

    scn = parse_scenario(_scenario(traffic="replay", traffic_log=str(log_file), world_seed=1000), "s.yaml")
    rsu = make_plan(scn, tmp_path / "run").rsus["rsu-1"]
    assert (rsu.traffic, rsu.traffic_log, rsu.traffic_log_sha256) == ("replay", str(log_file), file_sha256(log_file))
    assert make_plan(parse_scenario(_scenario(), "s.yaml"), tmp_path / "run2").rsus["rsu-1"].traffic == "reactive"
    other = write_log(moving_log(), tmp_path / "i2.parquet", metadata={"intersection": "intersection-2"})
    with pytest.raises(ReplayError, match="metadata key 'intersection' is 'intersection-2'"):
        make_plan(parse_scenario(_scenario(traffic="replay", traffic_log=str(other)), "s.yaml"), tmp_path / "run3")


@pytest.mark.parametrize("rsu, match", [
    ({"traffic": "recorded"}, r"s\.yaml: rsus\[0\]\.traffic: 'recorded' is not allowed; allowed: reactive, replay"),
    ({"traffic_log": "x.parquet"}, r"rsus\[0\]\.traffic_log: is a replayed log: only with traffic: replay"),
    ({"traffic": "replay", "traffic_log": "/no/such.parquet"}, r"rsus\[0\]\.traffic_log: '/no/such.parquet': no such"),
])
def test_the_scenarios_traffic_keys_are_validated(rsu, match):
    from testbed.runs.scenario import parse_scenario

    with pytest.raises(UserError, match=match):
        parse_scenario(_scenario(**rsu), "s.yaml")


def test_the_rsus_perception_of_a_replay_passes_the_log_through(log_file):
    from testbed.twin.replay import ReplayPerception

    with ReplayWorld(1, log_file) as w:
        w.seek(12)
        w.add_stopped_vehicle("cav-1.stopped-car", None, 5.0, 5.0, 0.0)
        gt = w.step()
        pf = ReplayPerception("rsu-1", 30.0).perceive(gt)
    # track 3 (38 m away at frame 12) is beyond 30 m; 7, 12 and the stopped car are kept as they are
    assert pf.sumo_id == ["7", "12", "cav-1.stopped-car"] and pf.track_id[:2].tolist() == [7, 12]
    assert pf.track_id[2] >= 2**62 and pf.rsu_id == "rsu-1"
    np.testing.assert_array_equal(pf.x, gt.x[[1, 2, 3]])
    np.testing.assert_array_equal(pf.yaw, gt.yaw[[1, 2, 3]])
