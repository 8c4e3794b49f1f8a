"""Issue 19's done-when, first sentence: your own intersection, from a map to an agent on a chosen route.

A third intersection, imported from an OSM file this test writes (a small four-arm junction with a
signal and a zebra crossing, right-hand traffic), is recorded with demand from counts, a dataset is
built from the recording, an agent is trained briefly on a chosen route (``--route S2C-right``) and
evaluated there; the agent is refused on another approach. Every step is the ``ldt`` command a user
types, with ``--twin DIR``.

The dataset is the chosen route's (``agents dataset --route S2C-right``), and ``agents train`` takes the
route and the twin folder from it, so the bundle names the approach without a ``--route`` or
``--twin`` at training.

Cost: the one end-to-end test of the chain, so it is in the default run and made cheap: one minute
recorded (half a minute holds no complete right turn), 20 training steps of the smallest net (hidden
8), one evaluation episode, and the training run in this process rather than a spawned worker (the
sweep's own tests cover the worker). Measured figures are in the report of the change that brought it
into the default run; the import's netconvert (~5-12 s cold) is most of what is left.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import yaml

from testbed.cli import main

LAT0, LON0 = 48.137, 11.575  # a residential crossing; no driving_side tag: right-hand by default


def write_osm(path: Path) -> Path:
    """Four 120 m arms of a residential street (30 km/h, sidewalks) meeting at a signalised node, and a
    zebra crossing 12 m down the south arm."""
    m_lat = 111_320.0
    m_lon = m_lat * math.cos(math.radians(LAT0))
    nodes = {1: (0, 0), 2: (0, 120), 3: (120, 0), 4: (0, -120), 5: (-120, 0), 6: (0, -12)}
    tags = {1: {"highway": "traffic_signals"}, 6: {"highway": "crossing", "crossing": "zebra"}}
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="ldt-testbed test">']
    for i, (x, y) in nodes.items():
        lat, lon = LAT0 + y / m_lat, LON0 + x / m_lon
        t = tags.get(i, {})
        lines.append(f'  <node id="{i}" lat="{lat:.7f}" lon="{lon:.7f}" version="1"' + (">" if t else "/>"))
        if t:
            lines += [f'    <tag k="{k}" v="{v}"/>' for k, v in t.items()] + ["  </node>"]
    for w, nds in {10: [2, 1], 11: [1, 3], 12: [1, 6, 4], 13: [5, 1]}.items():
        lines.append(f'  <way id="{w}" version="1">')
        lines += [f'    <nd ref="{n}"/>' for n in nds]
        lines += [f'    <tag k="{k}" v="{v}"/>' for k, v in
                  {"highway": "residential", "maxspeed": "30", "sidewalk": "both", "name": "Teststrasse"}.items()]
        lines.append("  </way>")
    path.write_text("\n".join(lines + ["</osm>", ""]), encoding="utf-8")
    return path


class _Phases:
    """Wall time per step, printed (pytest -s) to see where the test's time goes."""

    def __init__(self) -> None:
        import time

        self.clock, self.last = time.perf_counter, time.perf_counter()

    def mark(self, name: str) -> None:
        now = self.clock()
        print(f"[byo] {name}: {now - self.last:.1f} s", file=sys.__stderr__)
        self.last = now


@pytest.fixture
def inline_training(monkeypatch):
    """The training run in this process, not a spawned worker: a worker pays its own torch import and
    start (~10-20 s here), which the sweep's own tests (tests/rl/test_sweep*.py) already cover; what
    this test checks is the chain's data and refusals, which do not depend on the process it trains in."""
    import testbed.rl.sweep as sweep

    real = sweep.make_executor

    def inline(kind, workers, address=None, **local):
        return real(kind, workers, address, **{**local, "pool": "inline"})

    monkeypatch.setattr(sweep, "make_executor", inline)


def test_a_map_becomes_a_twin_a_recording_a_dataset_and_an_agent_on_a_chosen_route(tmp_path, capsys,
                                                                                   inline_training):
    T = _Phases()
    osm = write_osm(tmp_path / "junction.osm")
    counts = tmp_path / "counts.yaml"  # most traffic on the route the agent learns
    counts.write_text(yaml.safe_dump({"counts": {"S2C-right": {"car": 1200}, "W2C-straight": {"car": 200},
                                                 "N2C-left": {"car": 100}}, "pedestrians_per_h": 100}))
    twin = tmp_path / "twin"
    assert main(["twin", "import", str(osm), "--out", str(twin), "--counts", str(counts), "--json"]) == 0
    discovered = yaml.safe_load((twin / "discovered.yaml").read_text())
    text = json.dumps(discovered)
    assert "S2C-right" in text and "signal" in text and "cross" in text
    capsys.readouterr()
    T.mark("import")

    log = tmp_path / "rec.parquet"
    assert main(["twin", "record", "--twin", str(twin), "--density", "high", "--minutes", "1", "--out", str(log),
                 "--json"]) == 0
    ds = tmp_path / "s2c-right.npz"  # the chosen route's dataset: its tracks are the egos, the rest is traffic
    capsys.readouterr()
    T.mark("record")
    assert main(["agents", "dataset", str(log), "--twin", str(twin), "--route", "S2C-right", "--out", str(ds),
                 "--json"]) == 0
    built = json.loads(capsys.readouterr().out)
    assert built["route"] == "S2C-right" and built["episodes"] >= 1
    from testbed.rl.dataset import load_dataset

    meta = load_dataset(ds).meta
    assert (meta["approach"], meta["twin"]) == ("S2C", str(twin.resolve()))
    T.mark("dataset")

    # the route and the twin folder come from the dataset: no --route, no --twin
    agent = tmp_path / "agent"
    assert main(["agents", "train", str(ds), "--seeds", "1", "--steps", "20", "--eval-every", "20", "--episodes",
                 "1", "--jobs", "1", "--hidden", "8", "--density", "low", "--out", str(agent),
                 "--runs", str(tmp_path / "runs")]) == 0
    T.mark("train")
    manifest = json.loads((agent / "manifest.json").read_text())
    assert (manifest["intersection"], manifest["route"], manifest["approach"]) == ("twin", "S2C-right", "S2C")
    assert manifest["traffic_side"] == "right"
    capsys.readouterr()

    assert main(["agents", "eval", str(agent), "--twin", str(twin), "--route", "S2C-right", "--episodes", "1",
                 "--density", "low", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["route"] == "S2C-right" and res["episodes"] == 1 and math.isfinite(res["normalized_reward"])
    T.mark("eval")

    # the same agent on another approach of its twin is refused before any world starts
    assert main(["agents", "eval", str(agent), "--twin", str(twin), "--route", "E2C-right", "--episodes", "1"]) != 0
    assert "was trained for route S2C-right" in capsys.readouterr().err
