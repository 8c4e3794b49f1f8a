"""Demand calibrated from a log (``testbed.twin.calibrate``): tracks to movements, counts through SUMO's
routeSampler, the demand file, and the densities beside the log's.

The logs are written here: vehicles and cyclists driven along the twin's own routes (their
centrelines, 10 Hz), so each track's true movement is known, plus a track that never reaches a
movement's exit (it must be counted apart, not forced into one) and a pedestrian cut in two by
an occlusion (one walker, not two).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from testbed.rl.lanes import LaneMap
from testbed.twin.calibrate import calibrate, density_table, route_sampler_path, stitched_tracks, write_demand
from testbed.twin.traffic import load_counts

SPAN_S = 60.0


def _track(route, track_id: int, category: str, t0: float, speed: float = 6.0, upto_m: float | None = None):
    s_end = route.length_m if upto_m is None else upto_m
    s = np.arange(0.0, s_end, speed * 0.1)
    t = t0 + 0.1 * np.arange(len(s))
    keep = t < SPAN_S
    x, y, yaw = route.point_at(s[keep])
    return pd.DataFrame({"t": t[keep], "frame": np.round(t[keep] * 10).astype(int), "track_id": track_id,
                         "category": category, "length": 4.5, "width": 1.8, "x": x, "y": y, "yaw": yaw,
                         "v": speed, "v_lon": speed, "v_lat": 0.0, "direction": route.direction})


def _log() -> pd.DataFrame:
    lanes = LaneMap.for_intersection(1)
    parts, k = [], 0
    plan = [("S2C-right", "car", 3), ("W2C-straight", "car", 2), ("N2C-left", "bicycle", 1)]
    for key, cat, n in plan:
        for i in range(n):
            k += 1
            parts.append(_track(lanes.route_named(key), k, cat, t0=1.0 + 12.0 * i))
    k += 1  # a car that stops short of the junction's exit: no movement
    parts.append(_track(lanes.route_named("E2C-left"), k, "car", t0=5.0, upto_m=20.0))
    # one pedestrian walking east along y = -8, lost for 1.5 s behind a car
    t = np.arange(0.0, 12.0, 0.1)
    gone = (t > 5.0) & (t < 6.5)
    ped = pd.DataFrame({"t": t + 2.0, "x": -15.0 + 1.3 * t, "y": -8.0})
    ped = ped[~gone].assign(track_id=np.where(t[~gone] < 5.0, 100, 101), category="pedestrian", length=0.3,
                            width=0.5, yaw=0.0, v=1.3, v_lon=1.3, v_lat=0.0, direction="unknown")
    ped["frame"] = np.round(ped["t"] * 10).astype(int)
    parts.append(ped)
    frames = pd.DataFrame({"t": [0.0, SPAN_S - 0.1]})  # the log's span: 0 .. 60 s
    df = pd.concat(parts, ignore_index=True)
    edge = df.iloc[[0, 0]].copy()
    edge["t"], edge["frame"], edge["track_id"], edge["category"] = frames["t"].to_numpy(), [0, 599], [900, 901], \
        "pedestrian"
    edge["x"], edge["y"] = [-40.0, -40.0], [-40.0, 40.0]
    df = pd.concat([df, edge], ignore_index=True)
    df["t"] = df["frame"] / 10.0  # one time per frame, as a log has it
    return df.sort_values(["frame", "track_id"]).reset_index(drop=True)


def test_routesampler_is_sumos_own():
    assert route_sampler_path().name == "routeSampler.py" and "sumo" in str(route_sampler_path())


def test_tracks_become_movement_counts_and_routesampler_reproduces_them(tmp_path):
    cal = calibrate(_log(), 1, tmp_path / "work", seed=1, check=True)
    t = cal.tracks.tracks.set_index("track")
    matched = cal.tracks.matched
    assert sorted(matched["route"]) == ["N2C-left"] + ["S2C-right"] * 3 + ["W2C-straight"] * 2
    short = t[(t["approach"] == "E2C")]
    assert len(short) == 1 and not short["matched"].iat[0] and short["why"].iat[0]  # counted apart, with a reason
    per_h = 3600.0 / SPAN_S
    assert cal.demand["counts"] == {"N2C-left": {"bicycle": pytest.approx(1 * per_h, rel=1e-3)},
                                    "S2C-right": {"car": pytest.approx(3 * per_h, rel=1e-3)},
                                    "W2C-straight": {"car": pytest.approx(2 * per_h, rel=1e-3)}}
    assert cal.summary()["geh_max"] == 0.0  # routeSampler matched every count exactly
    # the pedestrian cut by the occlusion is one walker; the two still ones at the corners two more
    assert cal.tracks.pedestrians == 3
    assert cal.demand["pedestrians_per_h"] == pytest.approx(3 * per_h, rel=1e-3)
    rows = {r["class"]: r for r in cal.densities}
    assert rows["car"]["log"] > 0 and rows["car"]["recorded"] > 0  # SUMO drove the sampled cars through the area
    routes = (tmp_path / "work" / "sampled.rou.xml").read_text()
    assert routes.count("<vehicle ") == 6 and 'edges="S2C C2E"' in routes
    out = write_demand(cal, tmp_path / "demand.yaml", "test log")
    again = load_counts(out)  # the counts file a twin's traffic.demand reads, validated
    assert again.movements[("S2C", "right")]["car"] == pytest.approx(180.0, rel=1e-3)
    assert again.pedestrians_per_h == pytest.approx(3 * per_h, rel=1e-3)
    assert out.read_text().startswith("# ldt twin calibrate: test log; 6 of 7")


def test_a_log_of_another_junction_matches_nothing_and_says_so(tmp_path):
    df = _log()
    df = df[df["category"] != "pedestrian"].copy()
    df["x"] += 300.0  # far from every lane of the twin: no movement's exit is near
    with pytest.raises(Exception, match="no track of the log matched a movement"):
        calibrate(df, 1, tmp_path, check=False)


def test_stitching_joins_a_track_cut_by_an_occlusion_only():
    t = np.r_[np.arange(0, 5, 0.1), np.arange(6.5, 10, 0.1)]
    x = 1.3 * t
    one = stitched_tracks(np.where(t < 5.5, 1, 2), t, x, np.zeros_like(t))
    assert one == 1
    far = stitched_tracks(np.where(t < 5.5, 1, 2), t, np.where(t < 5.5, x, x + 40.0), np.zeros_like(t))
    assert far == 2  # a new track 40 m away is another walker


def test_density_table_puts_each_class_beside_the_logs():
    rows = density_table({"car": 2.0, "bicycle": 0.0, "pedestrian": 1.0}, {"car": 1.0, "bicycle": 0.0})
    assert rows == [{"class": "car", "log": 2.0, "recorded": 1.0, "ratio": 0.5},
                    {"class": "pedestrian", "log": 1.0, "recorded": None, "ratio": None}]


def test_the_command_writes_the_counts_and_routes_and_refuses_a_bad_out_first(tmp_path, capsys):
    import json

    from testbed.cli import main
    from testbed.twin.schema import write_log

    log = tmp_path / "log.parquet"
    write_log(_log(), log)
    assert main(["twin", "calibrate", str(tmp_path / "missing.parquet"), "--intersection", "1",
                 "--out", str(tmp_path / "demand.txt")]) != 0
    assert "a demand file ends in .yaml" in capsys.readouterr().err  # before the (missing) log is read
    out = tmp_path / "demand.yaml"
    assert main(["twin", "calibrate", str(log), "--intersection", "1", "--out", str(out), "--no-check",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["summary"]["matched"] == 6 and res["densities"] == []
    assert load_counts(out).movements[("W2C", "straight")]["car"] == pytest.approx(120.0, rel=1e-3)
    assert (tmp_path / "demand.rou.xml").read_text().count("<vehicle ") == 6


def test_the_like_with_like_check_records_a_copy_of_the_twin_with_the_counts(tmp_path):
    """``--record``: the twin recorded with the written counts is a copy whose profile names them; the
    shipped twin itself is not touched (recording it is the slow part, left to the command)."""
    from testbed.twin.calibrate import twin_with_counts
    from testbed.twin.folder import shipped_twin_folder
    from testbed.twin.traffic import load_twin_profile

    counts = tmp_path / "demand.yaml"
    counts.write_text("counts:\n  S2C-right: {car: 60}\n")
    before = (shipped_twin_folder(1) / "twin.yaml").read_text()
    copy = twin_with_counts("intersection-1", counts, tmp_path / "work")
    p = load_twin_profile(copy)
    assert p.name == "intersection-1" and p.traffic.counts.movements == {("S2C", "right"): {"car": 60.0}}
    assert load_twin_profile("intersection-1").traffic.counts is None
    assert (shipped_twin_folder(1) / "twin.yaml").read_text() == before
