"""The local driving range is centred on the junction centre by default (issue 18): the paper's 15 m
range "is sufficient to cover the entire intersection", so it must hold each route's turn."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.rl.env import (
    DEFAULT_RANGE_REFERENCE,
    EnvConfig,
    EnvError,
    local_range_facts,
    range_centre,
    range_crossings,
)
from testbed.rl.lanes import default_route


def turn_span(route) -> tuple[float, float]:
    """Arc lengths of the route's turn: where its heading differs from both its entry and its exit
    heading by more than 10 degrees (docs/agents.md measured the turn so)."""
    h = np.unwrap(np.array([route.point_at(s)[2] for s in route.s_m]))
    turn = (np.abs(h - h[0]) > np.radians(10.0)) & (np.abs(h - h[-1]) > np.radians(10.0))
    return float(route.s_m[turn].min()), float(route.s_m[turn].max())


def test_the_default_range_is_around_the_junction_centre():
    assert DEFAULT_RANGE_REFERENCE == "centre" and EnvConfig().range_reference == "centre"


@pytest.mark.parametrize("intersection", [1, 2])
def test_the_default_range_holds_the_routes_turn(intersection):
    route = default_route(intersection)
    s_in, s_out = range_crossings(route, range_centre(intersection, EnvConfig().range_reference),
                                  EnvConfig().local_range_m)
    t0, t1 = turn_span(route)
    assert s_in < t0 and t1 < s_out, (route.key, (s_in, s_out), (t0, t1))


@pytest.mark.parametrize(("intersection", "crossings"), [(1, (67.5, 92.4)), (2, (100.9, 123.9))])
def test_rsu_still_gives_the_old_crossings(intersection, crossings):
    """The setting before 2026-12-21 (docs/agents.md): at #2 the RSU-centred range ends before the turn."""
    assert range_centre(intersection, "rsu") == (0.0, 0.0)
    route = default_route(intersection)
    got = range_crossings(route, range_centre(intersection, "rsu"), 15.0)
    assert got == pytest.approx(crossings, abs=0.05)
    if intersection == 2:
        assert got[1] < turn_span(route)[0]


def test_one_rule_for_a_world_and_a_name():
    class Info:  # what a world's IntersectionInfo gives
        centre_rsu = (-14.0, -14.0)

    assert range_centre(Info()) == (-14.0, -14.0)
    assert range_centre(2) == range_centre("intersection-2") == pytest.approx((-14.0, -14.0))
    assert range_centre(Info(), "rsu") == (0.0, 0.0)
    with pytest.raises(EnvError, match="range_reference"):
        range_centre(1, "junction")
    facts = local_range_facts(2)
    assert facts == {"reference": "centre", "radius_m": 15.0, "centre_rsu_m": [-14.0, -14.0]}
    assert local_range_facts(2, EnvConfig(range_reference="rsu"))["centre_rsu_m"] == [0.0, 0.0]


def test_a_training_run_begun_in_another_range_is_refused_on_resume(straight_dataset, tmp_path):
    """run.json holds the range the evaluation drives: a run folder of the RSU-centred range (every run
    before 2026-12-21) is not resumed into the junction-centred one, which would mix two ranges in one
    learning curve. (The sweep's run_one passes ``local_range_facts`` so; a run without it is refused too.)"""
    from testbed.errors import UserError
    from testbed.rl.train import train

    folder = tmp_path / "run"
    old = local_range_facts(1, EnvConfig(range_reference="rsu"))
    train(straight_dataset, folder, steps=2, eval_every=2, progress=False, chunk_steps=2,
          run_fields={"local_range": old})
    with pytest.raises(UserError, match="local_range"):
        train(straight_dataset, folder, steps=4, eval_every=2, progress=False, chunk_steps=2,
              run_fields={"local_range": local_range_facts(1)})
    train(straight_dataset, folder, steps=4, eval_every=2, progress=False, chunk_steps=2,
          run_fields={"local_range": old})  # the same range resumes


def test_the_sweep_records_its_range_for_the_resume_check(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import testbed.rl.env as env_mod
    from testbed.rl import sweep as sweep_mod

    recorded = {}

    def fake_train(dataset, folder, evaluate=None, run_fields=None, manifest_fields=None, **kw):
        recorded.update(run=run_fields, manifest=manifest_fields)
        return SimpleNamespace(final={})

    monkeypatch.setattr(env_mod, "evaluate_policy", lambda *a, **k: {})
    monkeypatch.setattr("testbed.rl.train.train", fake_train)
    spec = sweep_mod.SweepSpec("d.npz", str(tmp_path), lambdas=(0.05,), seeds=(0,), eval_traffic="reactive")
    sweep_mod.run_one(spec, sweep_mod.plan_sweep(spec)[0], "intersection-2", "right")
    assert recorded["run"]["local_range"] == local_range_facts("intersection-2")
    assert recorded["run"]["local_range"]["reference"] == "centre"
    assert recorded["manifest"]["evaluation"]["local_range"] == recorded["run"]["local_range"]


def parked_rear_s(profile_name: str) -> float:
    """Route #1's arc length at the rear of the profile's parked car (its lane, pos_m less its length)."""
    import sumolib

    from testbed.twin.traffic import CLASS_PARAMS, load_twin_profile
    from testbed.twin.world import intersection_geometry

    parked = load_twin_profile(profile_name).traffic.parked
    net_path, rsu, _ = intersection_geometry(profile_name)
    lane = sumolib.net.readNet(str(net_path)).getLane(f"{parked.edge}_1")
    shape = np.array(lane.getShape()) - np.array(rsu)
    along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(shape, axis=0).T))]
    rear = parked.pos_m - CLASS_PARAMS[parked.vehicle_class]["length"]
    s, _ = default_route(1).project(np.interp(rear, along, shape[:, 0]), np.interp(rear, along, shape[:, 1]))
    return float(s)


def test_the_long_parked_car_is_waited_for_inside_the_range():
    """The labelled parked-long scenario is there for a driver that waits behind the car: that wait
    must fall inside the pass. Its car stood where the standard drop-off stands, 5.2 m past the exit of
    the junction-centred range, so a waiting driver had already ended its pass (2026-12-21)."""
    route = default_route(1)
    _, s_out = range_crossings(route, range_centre(1), EnvConfig().local_range_m)
    ego_half_length = 4.5 / 2
    stopped_behind = parked_rear_s("intersection-1.parked-long") - 1.0 - ego_half_length  # 1 m gap
    assert stopped_behind < s_out - 1.0, (stopped_behind, s_out)
    # the standard drop-off (10-40 s) stands past the range: the standard passes do not wait for it
    assert parked_rear_s("intersection-1") > s_out
