"""What the read-only bus tap hands on: plain Python records, and the interface of a sink.

The tap node (:mod:`testbed.nodes.tap_node`) subscribes to everything a run carries on its bus
(the worlds' ground truth, each RSU's CP in its encoding, each CAV's ego topics, the agent
downloads' state, the links node's link states), decodes it and calls its sinks: an MCAP writer
(:mod:`testbed.nodes.tap_mcap`), a live viewer, a test's list. A sink sees no zenoh, no CDR and
no plan: only the records below, so that it can be written and tested without a run.

Conventions, the same for every method:

- ``t`` is the **run clock** in seconds (the world's ``run_t``: 0 at the drive's ``go``), the time
  of the state the record describes (the frame it belongs to), not the time the tap received it;
  records of one kind come in ``t`` order per source, but kinds and sources interleave.
- Positions are in the **map frame** (metres, SUMO's network coordinates: an RSU's frame plus
  that RSU's map origin, ``testbed.twin.world.rsu_map_origin``), yaw in radians (0 = east,
  counter-clockwise), so every source can be drawn on one map.
- Ids are strings: the SUMO vehicle id for truth, ``"<rsu>:<track id>"`` for CP objects, scenario
  ids for RSUs, CAVs and links.
- Labels are Autoware's ``ObjectClassification`` codes (:data:`LABELS`).
- A sink's methods are called from one thread of the tap, never at the same time; a sink that
  needs another thread (a server) hands the record over itself. A sink must not block for long:
  the tap's zenoh callbacks wait for it. An exception in a sink is logged by the tap and that
  sink is dropped for the rest of the run (the others go on).
- ``close()`` is called once, at the end of the run (also after a failure), and must flush.

Changing this interface breaks sinks written against it: a change is written down at the top of
``/work/notes/s30/M-interface.md`` (during the session that made it) and in this docstring.

Changes: s31, ``link(t, link, up, distance_m)`` became ``link(t, link, state)`` with a
:class:`LinkState` (in range, outage, the cause, the links node's time, where the state came from),
and it is called for every link of the plan, those that follow no CAV too.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

#: Autoware ``ObjectClassification`` labels, by code (what :attr:`ObjectRecord.label` holds)
LABELS = ("unknown", "car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")


@dataclass(frozen=True)
class ObjectRecord:
    """One object of a ground-truth frame or of a CP list (map frame)."""

    id: str
    label: int
    """Autoware's ObjectClassification code (:data:`LABELS`)."""
    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    v_lon: float
    """Speed along the object's heading (m/s)."""
    v_lat: float = 0.0
    existence_probability: float = 1.0


@dataclass(frozen=True)
class CpMeta:
    """What rides with one CP message besides its objects."""

    seq: int
    send_time_ns: int
    """The RSU's publish stamp (wall clock, ns since the epoch)."""
    recv_time_ns: int
    """When the tap got it (wall clock): ``recv - send`` is the RSU-to-tap latency, not a CAV's."""
    nbytes: int
    """The payload's size on the bus (what the encoding costs)."""
    origin_x: float
    origin_y: float
    """The sending RSU's map position."""


@dataclass(frozen=True)
class Odometry:
    """A CAV's pose and speed (map frame), as its ``nav_msgs/Odometry`` topic carries it."""

    x: float
    y: float
    yaw: float
    v: float
    """Speed along the heading (m/s)."""
    yaw_rate: float = 0.0


@dataclass(frozen=True)
class ControlCommand:
    """A CAV's control command, as its ``autoware_control_msgs/Control`` topic carries it."""

    speed: float
    """Target (rear-axle) speed, m/s."""
    steering_angle: float
    """Steering tyre angle, rad."""
    mode: str
    """``local`` (the downloaded agent) or ``conventional`` (the onboard planner)."""


@dataclass(frozen=True)
class DownloadState:
    """Where a CAV's agent download stands (its ``ldt_msgs/AgentDownload`` topic)."""

    state: str
    """One of :data:`DOWNLOAD_STATES`."""
    agent: str
    """The bundle's name ('' before one is selected)."""
    bytes_done: int
    bytes_total: int
    detail: str = ""
    """Why it failed (the downloads table's ``reason``), '' otherwise."""


@dataclass(frozen=True)
class LinkState:
    """One emulated link's state at a world frame (its ``ldt_msgs/LinkState`` topic)."""

    up: bool
    """The link carries traffic: in range and not in an outage."""
    in_range: bool
    """Its CAV is inside the link's range (True for a link that follows no CAV)."""
    outage: bool
    """An outage fault holds it down (by time, or after a number of delivered bytes)."""
    distance_m: float | None
    """Its CAV's distance to its RSU at the frame (None: a link that follows no CAV)."""
    cause: str = ""
    """What made this state (the links node's: start, range, outage on, outage off, outage on after <N> B)."""
    since_ns: int | None = None
    """When the links node made that change (its wall clock, ns); None: not known."""
    source: str = "links"
    """One of :data:`LINK_SOURCES`."""


#: :attr:`LinkState.source`: ``links``, the links node's own stream (every change it makes, byte
#: faults included); ``plan``, where that stream was not heard: derived by the tap from the plan's
#: time faults and the range rule (an outage after bytes then does not show)
LINK_SOURCES = ("links", "plan")


#: :attr:`DownloadState.state`: selecting (TUF metadata), downloading, loaded (the agent drives when
#: in its range), failed (the CAV stays on its planner)
DOWNLOAD_STATES = ("selecting", "downloading", "loaded", "failed")


@runtime_checkable
class TapSink(Protocol):
    """Where the tap's records go (see the module docstring for the conventions)."""

    def truth(self, t: float, rsu: str, objects: Sequence[ObjectRecord]) -> None:
        """The ground truth of ``rsu``'s twin at ``t`` (every object, CAVs included)."""

    def cp(self, t: float, rsu: str, objects: Sequence[ObjectRecord], encoding: str, meta: CpMeta) -> None:
        """One CP message of ``rsu`` (``encoding``: compact, ros2 or cpm), decoded."""

    def ego(self, t: float, cav: str, odometry: Odometry, mode: str) -> None:
        """A CAV's pose at ``t`` and who drives it (``local`` or ``conventional``)."""

    def control(self, t: float, cav: str, command: ControlCommand) -> None:
        """The control command a CAV computed from its frame at ``t`` (closed loop only)."""

    def download(self, t: float, cav: str, state: DownloadState) -> None:
        """A change of a CAV's agent download."""

    def link(self, t: float, link: str, state: LinkState) -> None:
        """A link's state at world frame ``t`` (one call per link per frame of the link's twin)."""

    def close(self) -> None:
        """The run is over: flush and let go."""


class NullSink:
    """A sink that ignores everything: subclass it and override what you need."""

    def truth(self, t: float, rsu: str, objects: Sequence[ObjectRecord]) -> None:
        pass

    def cp(self, t: float, rsu: str, objects: Sequence[ObjectRecord], encoding: str, meta: CpMeta) -> None:
        pass

    def ego(self, t: float, cav: str, odometry: Odometry, mode: str) -> None:
        pass

    def control(self, t: float, cav: str, command: ControlCommand) -> None:
        pass

    def download(self, t: float, cav: str, state: DownloadState) -> None:
        pass

    def link(self, t: float, link: str, state: LinkState) -> None:
        pass

    def close(self) -> None:
        pass


class ListSink(NullSink):
    """Every call as ``(method, args...)`` in ``calls`` (tests, and a sink to compare against)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.closed = False

    def truth(self, t: float, rsu: str, objects: Sequence[ObjectRecord]) -> None:
        self.calls.append(("truth", t, rsu, list(objects)))

    def cp(self, t: float, rsu: str, objects: Sequence[ObjectRecord], encoding: str, meta: CpMeta) -> None:
        self.calls.append(("cp", t, rsu, list(objects), encoding, meta))

    def ego(self, t: float, cav: str, odometry: Odometry, mode: str) -> None:
        self.calls.append(("ego", t, cav, odometry, mode))

    def control(self, t: float, cav: str, command: ControlCommand) -> None:
        self.calls.append(("control", t, cav, command))

    def download(self, t: float, cav: str, state: DownloadState) -> None:
        self.calls.append(("download", t, cav, state))

    def link(self, t: float, link: str, state: LinkState) -> None:
        self.calls.append(("link", t, link, state))

    def close(self) -> None:
        self.closed = True

    def of(self, method: str) -> list[tuple]:
        """The calls of one method."""
        return [c for c in self.calls if c[0] == method]


#: the sink kinds ``ldt run`` can ask the tap for (``--mcap FILE``, ``--view``): kind -> "module:factory",
#: each factory called as ``factory(arg, plan)`` in the tap process (``arg`` the option's value)
SINK_FACTORIES = {
    "mcap": "testbed.nodes.tap_mcap:sink_for_run",
    "view": "testbed.view.foxglove_view:sink_for_run",
}


def parse_sink_arg(text: str) -> tuple[str, str]:
    """``KIND=ARG`` (the tap node's ``--sink``) as (kind, arg); the kind must be known."""
    kind, sep, arg = text.partition("=")
    if not sep or kind not in SINK_FACTORIES:
        raise ValueError(f"tap sink {text!r}: expected KIND=ARG with KIND one of {', '.join(SINK_FACTORIES)}")
    return kind, arg


def sink_args(sinks: Iterable[tuple[str, str]]) -> list[str]:
    """The tap node's argv for these (kind, arg) sinks (what the orchestrator passes)."""
    out: list[str] = []
    for kind, arg in sinks:
        parse_sink_arg(f"{kind}={arg}")
        out += ["--sink", f"{kind}={arg}"]
    return out
