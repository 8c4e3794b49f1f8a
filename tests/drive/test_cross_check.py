"""The paper's cross-check in the networked matrix: local N driven on the other route.

The CAV takes only an agent signed for its own intersection (issue 17's binding), so a networked
test of local #1 on route #2 had its download refused and drove the planner, and its row carried the
planner's KPIs under local #1's name: 30 of the 90 tests of a networked matrix measured the planner
twice. The operator's scenario now names the intersection such an agent is for
(``cavs[].agent_intersection``), the matrix sets it for the cross tests, and the CAV takes that
agent and nothing else.
"""

from __future__ import annotations

import copy

import pytest

from testbed.drive.experiment import MatrixSpec, on_other_route
from testbed.drive.networked import load_base, pass_scenario
from testbed.errors import UserError
from testbed.nodes.cav_node import agent_route
from testbed.nodes.orchestrator import make_plan
from testbed.runs.scenario import parse_scenario
from tests.security.test_agent_distribution import NAME, OTHER, _chunks_asked, _refused, env  # noqa: F401

SCENARIO = {"name": "t", "seed": 4, "rsus": [{"id": "rsu-1", "intersection": 2}],
            "cavs": [{"id": "ego", "rsu": "rsu-1", "drive": "closed", "agent": "intersection-1-right",
                      "agent_intersection": 1}]}


def _scenario(**cav):
    data = copy.deepcopy(SCENARIO)
    data["cavs"][0].update(cav)
    return data


def test_the_scenario_names_the_intersection_of_a_named_agent(tmp_path):
    scn = parse_scenario(_scenario(), source="t.yaml")
    assert scn.cavs[0].agent_intersection == "intersection-1"
    plan = make_plan(scn, tmp_path)
    cav = plan.cavs["ego"]
    assert cav.agent_intersection == "intersection-1"
    assert agent_route("intersection-2", cav, "E2C") == ("intersection-1", "right", None)
    assert parse_scenario(_scenario(agent_intersection=None), source="t.yaml").cavs[0].agent_intersection is None
    own = make_plan(parse_scenario(_scenario(agent_intersection=None), source="t.yaml"), tmp_path / "own")
    assert agent_route("intersection-2", own.cavs["ego"], "E2C") == ("intersection-2", "right", "E2C")
    # the RSU's own choice is always for the CAV's intersection: the key is refused beside it
    for agent in ("auto", "none"):
        with pytest.raises(UserError, match=r"cavs\[0\]\.agent_intersection.*named by its bundle"):
            parse_scenario(_scenario(agent=agent), source="t.yaml")
    with pytest.raises(UserError, match="agent_intersection"):
        parse_scenario(_scenario(agent_intersection="../x"), source="t.yaml")


def test_the_matrix_names_the_agents_intersection_only_on_the_other_route():
    spec = MatrixSpec(routes=(1, 2), densities=("low",), agents=("local1", "local2", "conventional"), runs=1)
    base, _ = load_base(None)
    for route, agent, want in ((1, "local2", "intersection-2"), (2, "local1", "intersection-1"),
                               (1, "local1", None), (2, "local2", None), (1, "conventional", None)):
        data = on_other_route(pass_scenario(base, route, "low", agent, 0, 1000), spec, route, agent)
        assert data["cavs"][0].get("agent_intersection") == want, (route, agent)
        parse_scenario(data, source="t.yaml")  # a valid scenario either way


def test_the_cav_takes_the_named_intersections_agent_and_still_refuses_another(env):  # noqa: F811
    # a CAV at intersection 2 told by its plan to drive intersection 1's agent (the cross-check)
    res = env.downloader(route=("intersection-1", "right", None)).download(NAME)
    assert res.ok, res.detail
    # what it was not told to take is refused as before, before any chunk
    env.link.requests.clear()
    res = env.downloader(route=("intersection-1", "right", None)).download(OTHER)
    assert not res.ok and res.reason == "wrong_target", (res.reason, res.detail)
    assert _chunks_asked(env.link) == []
    # without the plan's word, intersection 1's agent at intersection 2 is refused (issue 17)
    _refused(env, env.downloader(route=("intersection-2", "right", "E2C")).download(NAME), "wrong_target",
             installed=True)
