"""The CAV's mode switch and the world's pass use one local range: around the junction centre by
default (issue 18), the RSU when the scenario's ``drive.range_reference`` says ``rsu``."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from testbed.errors import ProfileError
from testbed.nodes.cav_logic import CavConfig, CavLogic
from testbed.nodes.cav_node import cav_range_centre
from testbed.nodes.orchestrator import make_plan
from testbed.runs.scenario import parse_scenario
from testbed.twin.frame import GroundTruthFrame
from tests.nodes.test_cav_logic import NoSensor

BASE = {"name": "t", "rsus": [{"id": "rsu-1", "intersection": 2}],
        "cavs": [{"id": "cav", "rsu": "rsu-1", "drive": "closed"}]}


def plan_of(tmp_path, **drive):
    data = copy.deepcopy(BASE)
    if drive:
        data["drive"] = drive
    return make_plan(parse_scenario(data), tmp_path)


class FakeWorld:
    """What ``ClosedLoopCav`` asks of the world before the drive (no SUMO)."""

    def __init__(self) -> None:
        from testbed.twin.traffic import load_twin_profile
        from testbed.twin.world import intersection_info, profile_network, resolve_intersection

        profile = load_twin_profile(resolve_intersection(2))
        self.intersection = intersection_info(profile, profile_network(profile))
        self.time_s = 0.0

    def add_ego(self, *a, **k) -> None:
        pass

    def move_ego(self, *a) -> None:
        pass


def empty_gt() -> GroundTruthFrame:
    z = np.zeros(0)
    return GroundTruthFrame(t=0.0, frame=0, sumo_id=[], category=np.zeros(0, np.int8), length=z, width=z, x=z,
                            y=z, yaw=z, v=z, v_lon=z, v_lat=z)


def world_cav(plan):
    from testbed.nodes.world_node import ClosedLoopCav

    spec = next(iter(plan.cavs.values()))
    world = FakeWorld()
    return ClosedLoopCav(spec, world, world.intersection.centre_rsu, plan.drive, 0, "low", table=None)


def in_local(centre, x, y) -> bool:
    cfg = CavConfig(cav_id="cav-1", rsu="rsu-1", ranges={"wifi": 30.0, "mmwave": 30.0}, max_age_s=0.15,
                    frame_origin_xy=(0.0, 0.0), range_centre=centre)
    logic = CavLogic(cfg, clock_ns=lambda: 0, timer_ns=lambda: 0, perception=NoSensor())
    return dict(logic.step((x, y, 0.0, 5.0, True), empty_gt(), 0.0, 0).rows)["cav_state"]["in_local_range"]


@pytest.mark.parametrize("reference", [None, "centre", "rsu"])
def test_the_cavs_mode_switch_and_the_worlds_pass_use_one_centre(tmp_path, reference):
    plan = plan_of(tmp_path, **({} if reference is None else {"range_reference": reference}))
    assert plan.drive.range_reference == (reference or "centre")
    cav_id = next(iter(plan.cavs))
    centre = cav_range_centre(plan, cav_id)
    ego = world_cav(plan)
    assert ego.range_centre == pytest.approx(centre)
    expected = (0.0, 0.0) if reference == "rsu" else (-14.0, -14.0)  # #2's junction centre, RSU frame
    assert centre == pytest.approx(expected)
    # along the route, the CAV is in its local range exactly where the world's pass counts the ego inside
    for s in np.arange(ego.route.s_m[0], ego.route.s_m[-1], 1.0):
        x, y, _ = ego.route.point_at(s)
        world_inside = math.hypot(x - ego.range_centre[0], y - ego.range_centre[1]) <= ego.config.local_range_m
        assert in_local(centre, x, y) == world_inside, s


def test_at_2_the_junction_centred_range_reaches_where_the_rsu_one_does_not():
    """14 m past the junction centre on the far side from the RSU: 33.8 m from the RSU."""
    assert in_local((-14.0, -14.0), -14.0 - 9.9, -14.0 - 9.9)
    assert not in_local((0.0, 0.0), -14.0 - 9.9, -14.0 - 9.9)
    assert in_local((0.0, 0.0), 10.0, 0.0) and not in_local((-14.0, -14.0), 10.0, 0.0)


def test_a_bad_range_reference_is_refused_on_load():
    data = copy.deepcopy(BASE)
    data["drive"] = {"range_reference": "junction"}
    with pytest.raises(ProfileError, match="range_reference"):
        parse_scenario(data, source="s.yaml")
