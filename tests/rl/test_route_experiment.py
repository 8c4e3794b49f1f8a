"""``ldt experiment hil|poc --route N=APPROACH-MOVEMENT``: the matrix on any approach and movement.

Before, the matrix drove each route number's right turn only (#1 S2C-right, #2 E2C-right). Now a
route's key replaces it, a bad key is refused before anything is written, a local agent of another
movement is refused before any test (``protocol.check_agent_routes``), and both modes drive the
named route: the fast cell's environment, the networked test's CAV (approach and movement).
"""

from __future__ import annotations

import pytest

from testbed.cli import main
from testbed.drive import protocol as P
from testbed.drive.experiment import MatrixSpec, run_cell
from testbed.drive.networked import pass_scenario


def test_a_bad_route_key_is_refused_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "hil"
    assert main(["experiment", "hil", "--mode", "fast", "--routes", "1", "--agents", "conventional", "--runs", "1",
                 "--route", "1=X2C-left", "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "X2C-left" in err and "W2C-left" in err and not out.exists()
    assert main(["experiment", "hil", "--mode", "fast", "--routes", "1", "--route", "2=S2C-left",
                 "--out", str(out)]) != 0
    assert "one key per route of the matrix" in capsys.readouterr().err and not out.exists()


def test_a_right_turn_agent_is_refused_on_a_left_turn_before_any_test(tmp_path, capsys):
    out = tmp_path / "hil"
    assert main(["experiment", "hil", "--mode", "fast", "--routes", "1", "--densities", "low", "--agents",
                 "local1,conventional", "--runs", "1", "--route", "1=W2C-left", "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "agent local1" in err and "was trained for the right movement" in err and "W2C-left" in err
    assert not (out / "cells").exists()


def test_the_spec_keeps_its_routes_and_reads_as_before_without_them():
    spec = MatrixSpec(routes=(1, 2), mode="fast", agents=("conventional",), route_keys=((2, "N2C-straight"),))
    assert spec.route_of(1).key == "S2C-right" and spec.route_of(2).key == "N2C-straight"
    assert MatrixSpec.from_dict(spec.to_dict()) == spec
    assert "route_keys" not in MatrixSpec(mode="fast").to_dict()  # the paper's matrix.json is unchanged
    # the paper's cross-check stays allowed: local #1 (S2C-right at #1) on #2's E2C-right
    paper = MatrixSpec(routes=(1, 2), mode="fast")
    P.check_agent_routes(paper.bundles(), paper.routes_driven())


def test_the_networked_ego_drives_the_routes_approach_and_movement():
    base = {"rsus": [{"id": "rsu1"}], "cavs": [{"id": "cav1", "approach": "S2C"}]}
    data = pass_scenario(base, 1, "low", "conventional", 0, 1000, route_key="W2C-left")
    assert (data["cavs"][0]["approach"], data["cavs"][0]["direction"]) == ("W2C", "left")
    plain = pass_scenario(base, 1, "low", "conventional", 0, 1000)
    assert "approach" not in plain["cavs"][0] and plain["cavs"][0]["direction"] == "right"


def test_the_fast_cell_drives_the_named_route(tmp_path, monkeypatch):
    import testbed.rl.env as env_mod

    seen = {}

    class Stop(Exception):
        pass

    def fake_env(twin, route=None, **kw):
        seen["twin"], seen["route"] = twin, route.key
        raise Stop

    monkeypatch.setattr(env_mod, "LocalDrivingEnv", fake_env)
    spec = MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=1, mode="fast",
                      route_keys=((1, "E2C-left"),))
    (tmp_path / "cells").mkdir()
    with pytest.raises(Stop):
        run_cell(1, "low", spec.to_dict(), str(tmp_path), init=False)
    assert seen == {"twin": 1, "route": "E2C-left"}


class _FakeEnv:
    """The fast cell's environment, minus SUMO: distinct starts, one result per episode."""

    def __init__(self, twin, route=None, **kw):
        from types import SimpleNamespace

        self.route = route
        self.config = SimpleNamespace(l_base_m=5.0, ego_length_m=4.5, ego_width_m=1.8)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def prepare(self, seeds):
        pass

    def start_info(self, k):
        return {"start_time_s": float(k)}

    def run_episode(self, policy, episode):
        from types import SimpleNamespace

        from testbed.drive.experiment import KPI_COLUMNS

        return SimpleNamespace(**{c: 0.0 for c in KPI_COLUMNS}, start_density_class="low", start_objects_in_area=0,
                               steps=1, wall_s=0.0)


def test_a_fast_rows_names_the_route_key_it_drove(tmp_path, monkeypatch):
    """Result rows carry the route's key (``route_key``), not only the route number: with ``--route`` a
    route number no longer says which approach and movement the row drove."""
    import json

    import testbed.rl.env as env_mod

    monkeypatch.setattr(env_mod, "LocalDrivingEnv", _FakeEnv)
    (tmp_path / "cells").mkdir()
    for keys, want in ((((1, "E2C-left"),), "E2C-left"), ((), "S2C-right")):
        spec = MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=1, mode="fast",
                          route_keys=keys)
        cell = tmp_path / "cells" / "route-1-low.jsonl"
        for p in (cell, tmp_path / "cells" / "route-1-low.starts.json"):
            p.unlink(missing_ok=True)
        run_cell(1, "low", spec.to_dict(), str(tmp_path), init=False)
        (row,) = [json.loads(line) for line in cell.read_text().splitlines()]
        assert (row["route"], row["route_key"]) == (1, want)
