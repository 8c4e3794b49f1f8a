"""``--route``: any approach and movement, by the route's key (``S2C-right``), and agents bound to theirs.

Before, ``ldt agents eval`` always drove the south approach's right turn (``--direction`` picked the
movement, never the approach), and nothing stopped a right-turn agent from being driven on a left
turn. Now ``--route APPROACH-MOVEMENT`` picks the route, a bad name is refused with the valid ones
before any world starts, and a bundle whose manifest names another movement (or, at its own twin,
another approach) is refused (``testbed.bundles.manifest.route_problem``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from testbed.bundles.manifest import MANIFEST, SIGNATURE, manifest_sha256, route_problem
from testbed.cli import main
from testbed.rl.lanes import LaneMap, RouteError, resolve_route

AGENTS = Path(__file__).resolve().parents[2] / "agents"


def test_every_route_has_a_key_of_approach_and_movement():
    lanes = LaneMap.for_intersection(1)
    keys = lanes.route_keys
    assert len(keys) == len(set(keys)) == 12  # 4 approaches x straight / left / right
    assert {"S2C-right", "S2C-left", "S2C-straight", "E2C-left"} <= set(keys)
    r = lanes.route_named("S2C-right")
    assert (r.approach, r.direction, r.exit) == ("S2C", "right", "C2E")
    assert lanes.route_named("S2C-right-C2E") is r  # the full name too
    assert lanes.route_named("N2C-left").approach == "N2C"


def test_a_bad_route_names_the_valid_ones():
    with pytest.raises(RouteError) as e:
        LaneMap.for_intersection(2).route_named("X2C-right")
    assert "X2C-right" in str(e.value) and "allowed: E2C-straight, E2C-left, E2C-right" in str(e.value)


def test_route_and_direction_agree_or_are_refused():
    assert resolve_route(1).key == "S2C-right"  # neither: the paper's route #1
    assert resolve_route(2, direction="right").key == "E2C-right"  # the default approach of the movement
    assert resolve_route(1, "W2C-left", "left").key == "W2C-left"
    with pytest.raises(RouteError, match="is a left route, --direction says right"):
        resolve_route(1, "W2C-left", "right")


def test_route_problem_binds_the_movement_always_and_the_approach_at_its_own_twin():
    meta = {"intersection": "intersection-1", "direction": "right", "approach": "S2C", "route": "S2C-right"}
    assert route_problem(meta, "right", "S2C", "intersection-1") is None
    assert "right movement" in route_problem(meta, "left", "S2C", "intersection-1")
    assert "trained for route S2C-right" in route_problem(meta, "right", "E2C", 1)
    assert route_problem(meta, "right", "E2C", "intersection-2") is None  # another twin: the paper's cross-check
    general = {"intersection": "intersection-1", "direction": "right"}  # made before bundles named an approach
    assert route_problem(general, "right", "E2C", "intersection-1") is None
    assert route_problem(general, "left", "E2C", "intersection-1") is not None


def _bundle(tmp_path: Path, **fields) -> Path:
    dst = tmp_path / "agent"
    shutil.copytree(AGENTS / "intersection-1-right", dst)
    m = json.loads((dst / MANIFEST).read_text())
    m.update(fields)
    m["manifest_sha256"] = manifest_sha256(m)
    (dst / MANIFEST).write_text(json.dumps(m, indent=2, sort_keys=True))
    (dst / SIGNATURE).unlink(missing_ok=True)
    return dst


@pytest.fixture
def no_world(monkeypatch):
    import testbed.rl.env as env

    def refuse(*a, **k):
        raise AssertionError("a SUMO world was started for a refused request")

    monkeypatch.setattr(env, "LocalDrivingEnv", refuse)


def test_eval_refuses_a_bad_route_before_any_world(no_world, capsys):
    assert main(["agents", "eval", "conventional", "--intersection", "1", "--route", "S2C-uturn",
                 "--episodes", "1"]) != 0
    err = capsys.readouterr().err
    assert "S2C-uturn" in err and "S2C-right" in err and "W2C-left" in err


@pytest.mark.parametrize("route, says", [("S2C-left", "was trained for the right movement"),
                                         ("E2C-right", "was trained for route S2C-right")])
def test_eval_refuses_an_agent_of_another_route_before_driving(tmp_path, no_world, capsys, route, says):
    agent = _bundle(tmp_path, approach="S2C", route="S2C-right")
    assert main(["agents", "eval", str(agent), "--intersection", "1", "--route", route, "--episodes", "1"]) != 0
    err = capsys.readouterr().err
    assert says in err and route in err


def test_a_bundle_records_the_route_it_was_trained_for(tmp_path):
    """``save_bundle`` used to drop the caller's approach and route silently (only the fields it
    named reached the manifest), so every trained agent looked general."""
    import numpy as np

    from testbed.rl.bundle import load_bundle, save_bundle
    from testbed.rl.td3bc import TD3BC, TD3BCConfig

    rng = np.random.default_rng(0)
    agent = TD3BC.from_dataset(TD3BCConfig(hidden_sizes=(8,)), rng.normal(size=(50, 36)).astype(np.float32),
                               rng.normal(size=(50, 3)).astype(np.float32), 0)
    save_bundle(tmp_path / "a", agent, {"intersection": "intersection-1", "direction": "right", "approach": "E2C",
                                        "route": "E2C-right", "traffic_side": "left"})
    m = load_bundle(tmp_path / "a").manifest
    assert (m["approach"], m["route"]) == ("E2C", "E2C-right")
    assert route_problem(m, "right", "S2C", "intersection-1") is not None


def _dataset(tmp_path: Path, direction: str = "right") -> Path:
    import numpy as np

    from testbed.rl.dataset import Dataset

    rng = np.random.default_rng(0)
    n = 20
    obs = rng.normal(size=(n, 36)).astype(np.float32)
    path = tmp_path / "d.npz"
    Dataset(observations=obs, actions=rng.normal(size=(n, 3)).astype(np.float32),
            rewards=np.zeros(n, np.float32), next_observations=obs, terminals=np.zeros(n, np.float32),
            timeouts=(np.arange(n) % 10 == 9).astype(np.float32), episode=np.repeat(np.arange(2), 10),
            t=np.tile(np.arange(10) * 0.1, 2), lateral_offset=np.zeros(n, np.float32),
            reward_terms=np.zeros((n, 3), np.float32),
            meta={"intersection": "intersection-1", "direction": direction, "conditions": {},
                  "traffic_side": "left"}).save(path)
    return path


@pytest.mark.parametrize("extra, says", [(["--route", "S2C-left"], "is a left route; "),
                                         (["--route", "Q-right"], "allowed: E2C-straight"),
                                         (["--intersection", "2"], "was built at intersection-1"),
                                         (["--episodes", "0"], "episodes must be >= 1")])
def test_train_refuses_a_bad_route_twin_or_value_before_any_folder(tmp_path, capsys, extra, says):
    """Before, ``agents train`` made its runs folder first; a bad ``--episodes`` was refused after it."""
    runs = tmp_path / "runs"
    assert main(["agents", "train", str(_dataset(tmp_path)), "--out", str(tmp_path / "agent"), "--runs", str(runs),
                 "--seeds", "1", *extra]) != 0
    assert says in capsys.readouterr().err
    assert not runs.exists()
