"""``ldt run --mcap``: the shared default-like run (``tests/nodes/shared_run.py``) is recorded by the bus
tap; its MCAP opens with mcap's reader and with a plain rosbags, and its counts match the run's tables.

The tap listens before the drive begins and is the last node told to stop, so it hears every message
the tables count: CP (``cp_tx`` rows of the RSU that were sent), truth (``world_ticks`` rows), odometry
(``cav_state`` rows), the download's final state (``downloads`` rows), one link state per frame.
"""

from __future__ import annotations

import json

from testbed.messages import ego
from testbed.messages.recording import read_counts
from testbed.nodes.cp_message import ros2_topic
from testbed.runs.plan import read_plan
from testbed.runs.tables import read_table


def test_the_mcap_of_a_run_opens_and_counts_what_its_tables_count(default_like_run) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    run = default_like_run
    assert run.result.status == "completed", run.result.error
    path = run.mcap
    counts = read_counts(path)
    plan = read_plan(run.run_dir)
    (rsu,) = plan.rsus
    (cav,) = plan.cavs
    cp_tx, ticks = read_table(run.run_dir, "cp_tx"), read_table(run.run_dir, "world_ticks")
    states, downloads = read_table(run.run_dir, "cav_state"), read_table(run.run_dir, "downloads")
    # > 20 CP messages: a slow CI host's RSU sent 40 of the 120 frames (it skips frames it is late for)
    assert len(cp_tx) > 20 and counts[ros2_topic(rsu)] == len(cp_tx[(cp_tx["node"] == rsu) & cp_tx["sent"]])
    assert counts[ego.topic("truth", rsu)] == len(ticks)
    assert counts[ego.topic("odometry", cav)] == len(states[states["cav"] == cav])
    links = [ln.name for ln in plan.links if ln.follow_cav == cav]
    assert links and all(counts[ego.topic("link", name)] == len(ticks) for name in links)
    tap = json.loads((run.run_dir / "tap.json").read_text())
    assert tap["rejected"] == {} and tap["queue_overflow"] == {} and tap["dropped_sinks"] == []
    assert sum(counts.values()) == sum(tap["records"].values()) + counts.get(ego.topic("mode", cav), 0)
    # a plain rosbags (none of the testbed's types: the file's schemas) reads every message
    finals = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        for c, _, raw in reader.messages():
            m = reader.deserialize(raw, c.msgtype)
            if c.topic == ego.topic("agent_download", cav) and m.state in (2, 3):  # loaded, failed
                finals += 1
    assert finals == len(downloads[downloads["cav"] == cav])
    # and mcap-ros2-support decodes the first messages of every topic
    with open(path, "rb") as fh:
        seen = set()
        for _, channel, _, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            assert msg is not None
            seen.add(channel.topic)
            if len(seen) == len(counts):
                break
    assert seen == set(counts)
