"""A dataset of one route (``build_dataset(..., approach=)``, ``ldt agents dataset --route``): only the
tracks whose best-fit route comes from that approach are egos; every other track stays in the
observations as surrounding traffic; the route goes into the metadata and from there into the bundle."""

from __future__ import annotations

import json

import numpy as np
import pytest

from testbed.cli import main
from testbed.errors import UserError
from testbed.rl.dataset import build_dataset, load_dataset
from testbed.rl.observation import empty_slots, slot
from testbed.rl.reward import RewardConfig

from .test_dataset import _turning_log


def _routes():
    from testbed.rl.lanes import LaneMap

    return LaneMap.for_intersection(1).routes("right")[:2]  # the two tracks of _turning_log, in order


def test_an_approach_keeps_only_its_tracks_transitions_and_records_the_route():
    first, second = _routes()
    log = _turning_log(0.3)
    both = build_dataset([log], 1, "right", RewardConfig())
    one = build_dataset([log], 1, "right", RewardConfig(), approach=first.approach)
    other = build_dataset([log], 1, "right", RewardConfig(), approach=second.approach)
    assert both.n_episodes == 2 and one.n_episodes == 1 and other.n_episodes == 1
    assert len(one) + len(other) == len(both)
    # the kept transitions are exactly the first track's: its ego x/y are those of the first route
    ego = slot(one.observations, "ego")[:, 3:5].astype(np.float64)

    def nearest(tid: int) -> np.ndarray:
        pts = log[log["track_id"] == tid][["x", "y"]].to_numpy()
        return np.min(np.hypot(*(ego[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)), axis=1)

    assert nearest(1).max() < 1e-3 and nearest(2).min() > 0.1  # every ego row is a row of track 1
    np.testing.assert_allclose(one.lateral_offset, 0.3, atol=5e-3)  # against its own route
    assert (one.meta["approach"], one.meta["route"]) == (first.approach, first.key)
    assert one.meta["v_max"]["tracks_per_route"] == {first.name: 1}
    assert one.meta["counts"]["tracks"] == 1
    assert one.meta["counts"]["tracks_per_approach"] == {first.approach: 1, second.approach: 1}
    assert one.summary()["route"] == first.key
    assert (both.meta["approach"], both.meta["route"], both.summary()["route"]) == (None, None, "every approach")
    assert one.meta["twin"] is None  # a shipped twin is named, not a folder


def test_the_other_tracks_stay_as_surrounding_traffic():
    """Filtering the log beforehand would empty the observations: the other car must still be seen."""
    first, second = _routes()
    log = _turning_log(0.0)
    one = build_dataset([log], 1, "right", RewardConfig(), approach=first.approach)
    alone = build_dataset([log[log["track_id"] == 1]], 1, "right", RewardConfig())
    assert len(one) == len(alone)
    # same egos, but with the other track around some slot is occupied where alone it is empty
    seen_with = ~empty_slots(one.observations)
    seen_alone = ~empty_slots(alone.observations)
    assert not seen_alone.any() and seen_with.any()


def test_an_approach_without_that_movement_or_without_tracks_is_refused():
    first, _ = _routes()
    log = _turning_log(0.0)
    with pytest.raises(UserError, match="no right route from it; allowed: .*-right"):
        build_dataset([log], 1, "right", RewardConfig(), approach="nowhere")
    with pytest.raises(UserError, match="lateral_offset"):
        build_dataset([log], 1, "right", RewardConfig(), approach=first.approach,
                      lateral_offset=lambda x, y, yaw: np.zeros_like(x))
    lonely = log[log["track_id"] == 2]
    with pytest.raises(UserError, match=f"no right vehicle track from approach {first.approach}.*per approach"):
        build_dataset([lonely], 1, "right", RewardConfig(), approach=first.approach)


def test_agents_dataset_route_builds_that_routes_dataset(tmp_path, capsys):
    first, second = _routes()
    log = tmp_path / "turns.parquet"
    _turning_log(0.0).to_parquet(log)
    out = tmp_path / "one.npz"
    assert main(["agents", "dataset", str(log), "--intersection", "1", "--route", first.key, "--out", str(out),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["route"] == first.key
    meta = load_dataset(out).meta
    assert (meta["direction"], meta["approach"], meta["route"]) == ("right", first.approach, first.key)
    # a route and a direction that disagree, or neither, are refused before the log is read
    assert main(["agents", "dataset", str(log), "--intersection", "1", "--route", first.key, "--direction",
                 "left", "--out", str(tmp_path / "x.npz")]) != 0
    assert "--direction says left" in capsys.readouterr().err
    assert main(["agents", "dataset", str(log), "--intersection", "1", "--out", str(tmp_path / "y.npz")]) != 0
    assert "--direction" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "y.npz").exists()


def test_training_takes_the_datasets_route_and_refuses_another_approach(tmp_path, capsys):
    """eval_target: a one-route dataset's agent evaluates, selects and is bundled on that route with no
    --route; a --route of another approach is refused before any runs folder is made."""
    import argparse

    from testbed.rl.commands import eval_target

    first, second = _routes()
    ds = tmp_path / "one.npz"
    build_dataset([_turning_log(0.0)], 1, "right", RewardConfig(), approach=first.approach).save(ds)
    every = tmp_path / "every.npz"
    build_dataset([_turning_log(0.0)], 1, "right", RewardConfig()).save(every)
    ns = argparse.Namespace(intersection=None, twin=None, route=None)
    assert eval_target(str(ds), ns) == (None, first.key)
    assert eval_target(str(every), ns) == (None, None)  # every approach: the twin's default route, as before
    assert eval_target(str(every), argparse.Namespace(intersection=None, twin=None, route=second.key)) == \
        (None, second.key)
    runs = tmp_path / "runs"
    assert main(["agents", "train", str(ds), "--route", second.key, "--steps", "2", "--out", str(tmp_path / "a"),
                 "--runs", str(runs)]) != 0
    assert f"holds only route {first.key}" in capsys.readouterr().err
    assert not runs.exists()
