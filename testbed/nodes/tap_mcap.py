"""The tap's MCAP sink: every record of a run as a ROS 2 message in an MCAP file (``ldt run --mcap``).

Topics and types are ``testbed.messages.ego``'s (the ones the nodes publish on the bus); CP of
every encoding is written as the ROS 2 encoding's ``TrackedObjects`` in the map frame on
``/ldt/<rsu>/objects`` (the topic ``cp.encoding: ros2`` publishes), so one recording reads the
same whatever the run's encoding was (the encoding is in the file's ``ldt`` metadata; the bytes
it took on the bus are the run's ``cp_tx`` table's). One message per record: the counts per topic
equal the records the tap decoded (``RUN/tap.json``'s ``records``). A link's state is written once per
world frame of its twin (``/ldt/links/<link>/state``), as the links node last published it (its cause
and its own time in the message) or, where that was not heard, as the plan gives it (``tap.json``'s
``link_sources``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from testbed.messages import ego
from testbed.messages.recording import McapRecorder
from testbed.nodes.cp_message import ros2_topic
from testbed.nodes.tap import ControlCommand, CpMeta, DownloadState, LinkState, NullSink, ObjectRecord, Odometry
from testbed.runs.plan import Plan


class McapSink(NullSink):
    """Writes each record to ``recorder`` as its ROS 2 message."""

    def __init__(self, recorder: McapRecorder) -> None:
        self.rec = recorder
        self._mode: dict[str, str] = {}

    def truth(self, t: float, rsu: str, objects: Sequence[ObjectRecord]) -> None:
        t = max(0.0, t)  # a ROS 2 stamp cannot be negative
        self.rec.write(ego.topic("truth", rsu), ego.TRUTH, t, _objects(t, objects))

    def cp(self, t: float, rsu: str, objects: Sequence[ObjectRecord], encoding: str, meta: CpMeta) -> None:
        t = max(0.0, t)  # a ROS 2 stamp cannot be negative
        ids = [int(o.id.rpartition(":")[2]) for o in objects]  # "<rsu>:<track id>": the track id, as CP's UUID
        self.rec.write(ros2_topic(rsu), ego.TRUTH, t, _objects(t, objects, ids), publish_ns=meta.send_time_ns)

    def ego(self, t: float, cav: str, odometry: Odometry, mode: str) -> None:
        t = max(0.0, t)  # a ROS 2 stamp cannot be negative
        o = odometry
        self.rec.write(ego.topic("odometry", cav), ego.ODOMETRY, t,
                       ego.encode_odometry(t, cav, o.x, o.y, o.yaw, o.v, o.yaw_rate))
        if self._mode.get(cav) != mode:  # the bus's mode topic: on change
            self._mode[cav] = mode
            self.rec.write(ego.topic("mode", cav), ego.MODE, t, ego.encode_mode(mode))

    def control(self, t: float, cav: str, command: ControlCommand) -> None:
        t = max(0.0, t)  # a ROS 2 stamp cannot be negative
        self.rec.write(ego.topic("control", cav), ego.CONTROL, t,
                       ego.encode_control(t, command.speed, command.steering_angle))

    def download(self, t: float, cav: str, state: DownloadState) -> None:
        t = max(0.0, t)  # a ROS 2 stamp cannot be negative
        self.rec.write(ego.topic("agent_download", cav), ego.DOWNLOAD, t,
                       ego.encode_download(t, state.state, state.agent, state.bytes_done, state.bytes_total,
                                           state.detail))

    def link(self, t: float, link: str, state: LinkState) -> None:
        t = max(0.0, t)  # a ROS 2 stamp cannot be negative
        s = state
        self.rec.write(ego.topic("link", link), ego.LINK, t,
                       ego.encode_link(t, link, s.up, s.distance_m, in_range=s.in_range, outage=s.outage,
                                       cause=s.cause, link_time_ns=s.since_ns or 0))

    def close(self) -> None:
        self.rec.close()


def _objects(t: float, objects: Sequence[ObjectRecord], ids: Sequence[str | int] | None = None) -> bytes:
    return ego.encode_objects(
        t, [o.id for o in objects] if ids is None else ids, [o.label for o in objects], [o.x for o in objects],
        [o.y for o in objects],
        [o.yaw for o in objects], [o.length for o in objects], [o.width for o in objects],
        [o.height for o in objects], [o.v_lon for o in objects], [o.v_lat for o in objects],
        [o.existence_probability for o in objects])


def sink_for_run(arg: str, plan: Plan) -> McapSink:
    """The sink ``ldt run --mcap FILE`` asks for (``tap.SINK_FACTORIES``): ``arg`` is the file."""
    meta = {"scenario": plan.scenario, "seed": str(plan.seed), "cp_encoding": plan.cp.encoding,
            "run_dir": plan.run_dir,
            "clock": "log_time = the tap's start (wall clock) + the run clock; header stamps = the run clock"}
    return McapSink(McapRecorder(Path(arg), epoch_ns=time.time_ns(), metadata=meta))
