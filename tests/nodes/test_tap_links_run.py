"""An outage the links node fires after N bytes reaches the tap's recording (a real run, ``-m slow``).

The scenario is ``test_run.py``'s mid-download outage (mmWave and Wi-Fi down once mmWave delivered
120 kB, the agent then over cellular), recorded with ``ldt run --mcap``. No time fault of the plan
says when that outage happens: before the links node put its link states on the bus the recording
showed both links up throughout. Now the MCAP's ``/ldt/links/<link>/state`` holds the outage, with
its cause and the links node's time, which the run's ``link_state`` table and ``run.json`` agree with.

A real-time run of its own (~30-40 s): marked ``slow``, deselected by default (``pytest -m slow``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from testbed.messages import ego
from testbed.nodes.orchestrator import run_scenario
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table

HERE = Path(__file__).parent


@pytest.mark.slow
def test_a_byte_triggered_outage_is_in_the_recording(tmp_path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    data = {"name": "byte-outage", "seed": 3, "duration_s": 12.0, "warmup_s": 5.0,
            "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
            "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0}],
            "cp": {"probe_seconds": 0.5},
            "links": {"mmwave": str(HERE / "profiles" / "mmwave-slow.yaml")},
            "download": {"chunk_kib": 32, "chunk_timeout_s": 0.4},
            "faults": [{"kind": "outage", "cav": "cav-1", "link": "mmwave+wifi", "after_bytes": 120_000,
                        "duration_s": 4.0}]}
    mcap = tmp_path / "run.mcap"
    result = run_scenario(parse_scenario(data, source="test.yaml"), tmp_path / "run", progress=False,
                          tap=[("mcap", str(mcap))])
    assert result.status == "completed", result.error
    run_dir = result.run_dir
    meta = json.loads((run_dir / "run.json").read_text())
    fired = [f for f in meta["faults_fired"] if f["kind"] == "outage" and f["on"]]
    assert {f["link"] for f in fired} == {"cav-1.mmwave", "cav-1.wifi"}
    tap = json.loads((run_dir / "tap.json").read_text())
    assert tap["rejected"] == {}, tap
    assert tap["link_sources"]["cav-1.mmwave"].get("links", 0) > 0, tap["link_sources"]
    states = read_table(run_dir, "link_state")
    on_ns = int(states[(states["link"] == "cav-1.mmwave") & (states["why"] == "outage on")]["t_ns"].iloc[0])
    got: dict[str, list] = {"cav-1.mmwave": [], "cav-1.wifi": []}
    with AnyReader([mcap], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic in {ego.topic("link", n) for n in got}]
        for c, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, c.msgtype)
            got[m.link].append(m)
    for name, msgs in got.items():
        out = [m for m in msgs if m.outage]
        assert out, f"{name}: the recording shows no outage"
        assert all(not m.up and m.cause.startswith("outage on after ") for m in out), name
        # the links node's own time of the change, as its table has it
        assert {m.link_time_ns for m in out if name == "cav-1.mmwave"} <= {on_ns}
        # up before, down for the outage's 4 s (world frames of 0.1 s), up again after
        t = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in out]
        assert 3.0 <= max(t) - min(t) <= 4.5, (name, min(t), max(t))
        assert msgs[0].up or not msgs[0].in_range
        assert not msgs[-1].outage
