"""``ldt run --view [PORT]``: the run on a Foxglove WebSocket, as it happens.

A tap sink (``testbed.nodes.tap.TapSink``): the bus tap hands it the run's records, it turns each
into Foxglove messages and logs them on channels of its own ``foxglove.Context``, which the SDK's
WebSocket server (``foxglove.start_server``, loopback only) sends to every subscribed client. Open
Foxglove, "Open connection", ``ws://127.0.0.1:PORT``, and a 3D panel shows (each RSU's twin in its
own frame ``map-<rsu>``, laid side by side in ``world``):

====================  =======================================================================
topic                 what
====================  =======================================================================
``/map``              lanes (from the twin's SUMO network), junctions, each RSU and its sensor range
``/tf``               ``world`` -> ``map-<rsu>``
``/truth``            the twin's ground truth (grey-blue boxes)
``/cp``               each RSU's perceived objects as its CP carries them (orange), and per RSU a
                      label: sequence, objects, bytes, encoding, RSU-to-tap latency, CP offset
``/cavs``             each CAV, coloured by who drives (green: the local agent, blue: the onboard
                      planner), with its speed, download state and last second's CP figures
``/fused``            what CP gave (magenta) or confirmed (violet) in each CAV's fused view
``/links``            each V2I link: a line RSU-CAV, green up, red down (an outage), grey out of its
                      range (the profile's ``range_m``), with the distance
``/kpi/<cav>``        JSON per second of the run clock: CP sent, received, delivery, latency
                      p50/max (a Plot panel plots ``/kpi/<cav>.latency_p50_ms``)
``/rsu/<rsu>/cp``     JSON per CP message: seq, objects, bytes, encoding, tap latency, offset
``/events``           a ``foxglove.Log`` line per change: link up/down, who drives, download
====================  =======================================================================

The CP offset is the mean distance of a message's objects to the nearest ground-truth object of
the frame it describes (the RSU's perception error as the CAV would receive it). The fused view
and the per-second CP figures come from the CAVs' own tables (``testbed.view.live_tables``), 1-3 s
behind the scene; the rest is at the bus's pace.

The sink's methods run on the tap's thread; ``log`` on a channel only queues the message for the
SDK's own server threads, so a slow client never holds the tap. The server stops in :meth:`close`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from testbed.errors import UserError
from testbed.nodes.tap import ControlCommand, CpMeta, DownloadState, LinkState, NullSink, ObjectRecord, Odometry
from testbed.view.live_tables import CpSecond, FusedFrame, LiveTables
from testbed.view.mapgeo import MapGeometry

#: the port ``ldt run --view`` serves on when none is given (Foxglove's own default)
DEFAULT_PORT = 8765
#: metres between the twins of two RSUs in the ``world`` frame (each twin's network is centred near 0)
TWIN_SPACING_M = 300.0
#: run-clock seconds between two reads of the run's tables (their rows reach the files once a second)
POLL_S = 1.0
#: run-clock seconds between two re-sends of the map (a client that joined late has it by then)
MAP_EVERY_S = 10.0
MODE_TEXT = {"local": "local agent", "conventional": "planner"}
#: seconds ``close`` waits for the server's port to be free again
STOP_WAIT_S = 3.0

_ROAD = (0.32, 0.33, 0.36, 1.0)
_WALK = (0.55, 0.55, 0.50, 1.0)
_INTERNAL = (0.85, 0.85, 0.85, 0.5)
_JUNCTION = (0.7, 0.7, 0.7, 1.0)
_TRUTH = (0.62, 0.72, 0.85, 0.9)
_CP = (1.0, 0.55, 0.1, 0.55)
_FUSED = {"cp": (0.9, 0.2, 0.8, 0.9), "both": (0.55, 0.3, 0.95, 0.9)}
_MODE = {"local": (0.1, 0.8, 0.3, 1.0), "conventional": (0.2, 0.45, 1.0, 1.0)}
_UNKNOWN_MODE = (0.6, 0.6, 0.6, 1.0)
_UP, _DOWN, _OUT_OF_RANGE = (0.1, 0.85, 0.3, 0.9), (0.95, 0.15, 0.15, 0.9), (0.6, 0.6, 0.6, 0.7)
_RSU = (0.95, 0.85, 0.2, 1.0)
_EGO_SIZE = (4.5, 1.8, 1.5)  # metres: the box a CAV is drawn as (its truth box is drawn too)

KPI_SCHEMA = {
    "type": "object",
    "title": "ldt.CpSecond",
    "properties": {
        "t": {"type": "number", "description": "end of the second, run clock (s)"},
        "cav": {"type": "string"}, "rsu": {"type": "string"},
        "second": {"type": "integer"}, "sent": {"type": "integer"}, "received": {"type": "integer"},
        "delivery": {"type": ["number", "null"]},
        "latency_p50_ms": {"type": ["number", "null"]}, "latency_max_ms": {"type": ["number", "null"]},
    },
}
CP_SCHEMA = {
    "type": "object",
    "title": "ldt.CpMessage",
    "properties": {
        "t": {"type": "number"}, "rsu": {"type": "string"}, "seq": {"type": "integer"},
        "objects": {"type": "integer"}, "bytes": {"type": "integer"}, "encoding": {"type": "string"},
        "tap_latency_ms": {"type": "number"}, "offset_m": {"type": ["number", "null"]},
    },
}


@dataclass(frozen=True)
class RsuView:
    """What the view knows of one RSU before the run: its twin's map and where it sits."""

    id: str
    origin: tuple[float, float]
    """The RSU's map position (its twin profile's ``rsu.x_m, y_m``)."""
    sensor_range_m: float
    geometry: MapGeometry
    offset_x_m: float = 0.0
    """Where its ``map-<rsu>`` frame sits in ``world`` (twins side by side)."""

    @property
    def frame(self) -> str:
        return f"map-{self.id}"


@dataclass(frozen=True)
class ViewLayout:
    """The run's shape as the view needs it: RSUs, which RSU each CAV drives at, which CAV each link follows."""

    rsus: Mapping[str, RsuView]
    cav_rsu: Mapping[str, str]
    link_cav: Mapping[str, str | None] = field(default_factory=dict)
    """Link name -> the CAV whose distance it follows (None: a backhaul, always in range)."""
    link_rsu: Mapping[str, str] = field(default_factory=dict)
    link_range_m: Mapping[str, float | None] = field(default_factory=dict)
    """Link name -> its profile's range (None or absent: no range, always in range)."""


def yaw_quaternion(yaw: float):
    """The quaternion of a rotation by ``yaw`` (rad, counter-clockwise) about the z axis."""
    from foxglove.messages import Quaternion

    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def cp_offset_m(objects: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]) -> float | None:
    """Mean distance (m) from each CP object to its nearest ground-truth object (None: nothing to compare)."""
    if not objects or not truth:
        return None
    total = 0.0
    for o in objects:
        total += min(math.hypot(o.x - g.x, o.y - g.y) for g in truth)
    return total / len(objects)


class FoxgloveView(NullSink):
    """The tap sink that serves the run on a Foxglove WebSocket (see the module docstring).

    ``port``: 0 lets the system pick one (``self.port`` says which). ``tables``: the run's live
    tables (None: no fused view, no per-second CP figures; unit tests feed records only)."""

    def __init__(self, layout: ViewLayout, port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 tables: LiveTables | None = None, name: str = "ldt run",
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        import foxglove
        from foxglove import channels as ch
        from foxglove.websocket import ServerListener

        self.layout = layout
        self.tables = tables
        self._ctx = foxglove.Context()
        self._map_due = threading.Event()
        self._map_due.set()
        due = self._map_due
        self._subscribed: set[str] = set()
        self._sub_cond = threading.Condition()
        subscribed, cond = self._subscribed, self._sub_cond

        class _Listener(ServerListener):
            # called on the SDK's threads: only notes what a client subscribed to (a late one wants the map)
            def on_subscribe(self, client, channel) -> None:
                if channel.topic in ("/map", "/tf"):
                    due.set()
                with cond:
                    subscribed.add(channel.topic)
                    cond.notify_all()

        self._listener = _Listener()
        ctx = self._ctx
        self.ch_map = ch.SceneUpdateChannel("/map", context=ctx)
        self.ch_tf = ch.FrameTransformsChannel("/tf", context=ctx)
        self.ch_truth = ch.SceneUpdateChannel("/truth", context=ctx)
        self.ch_cp = ch.SceneUpdateChannel("/cp", context=ctx)
        self.ch_cavs = ch.SceneUpdateChannel("/cavs", context=ctx)
        self.ch_fused = ch.SceneUpdateChannel("/fused", context=ctx)
        self.ch_links = ch.SceneUpdateChannel("/links", context=ctx)
        self.ch_events = ch.LogChannel("/events", context=ctx)
        self.ch_kpi = {cav: foxglove.Channel(f"/kpi/{cav}", schema=KPI_SCHEMA, context=ctx)
                       for cav in layout.cav_rsu}
        self.ch_rsu = {rsu: foxglove.Channel(f"/rsu/{rsu}/cp", schema=CP_SCHEMA, context=ctx)
                       for rsu in layout.rsus}
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=ctx,
                                                 server_listener=self._listener)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own FoxgloveError (a taken port)
            raise UserError(f"--view {port}: cannot serve the live view on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self._server.port)
        self._closed = False
        self.port_freed: bool | None = None
        """After :meth:`close`: whether the port was free again within ``STOP_WAIT_S``."""
        self._pose: dict[str, Odometry] = {}
        self._mode: dict[str, str] = {}
        self._download: dict[str, DownloadState] = {}
        self._link: dict[str, LinkState] = {}
        self._kpi: dict[str, CpSecond] = {}
        self._truth: dict[str, deque] = {rsu: deque(maxlen=30) for rsu in layout.rsus}
        self._last_poll = -math.inf
        self._last_map = -math.inf
        self._t = 0.0
        self._clock_ns = clock_ns
        self._now_ns = clock_ns()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wait_subscribed(self, topics: Sequence[str], timeout_s: float) -> bool:
        """Wait until a client has subscribed to every one of ``topics`` (what is logged before that
        reaches no one); False at the timeout."""
        with self._sub_cond:
            return self._sub_cond.wait_for(lambda: set(topics) <= self._subscribed, timeout_s)

    # ------------------------------------------------------------------ scene pieces
    def _log(self, channel, message) -> None:
        """``message`` on ``channel``, logged at the current record's wall time (the entities' stamp)."""
        channel.log(message, log_time=self._now_ns)

    def _stamp(self):
        from foxglove.messages import Timestamp

        return Timestamp(self._now_ns // 1_000_000_000, self._now_ns % 1_000_000_000)

    def _frame(self, rsu: str) -> str:
        view = self.layout.rsus.get(rsu)
        return view.frame if view is not None else f"map-{rsu}"

    @staticmethod
    def _color(rgba):
        from foxglove.messages import Color

        return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])

    def _box(self, x: float, y: float, yaw: float, size: tuple[float, float, float], rgba):
        from foxglove.messages import CubePrimitive, Pose, Vector3

        return CubePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=size[2] / 2.0), orientation=yaw_quaternion(yaw)),
                             size=Vector3(x=size[0], y=size[1], z=size[2]), color=self._color(rgba))

    def _text(self, x: float, y: float, z: float, text: str, rgba=(1.0, 1.0, 1.0, 1.0), size: float = 14.0):
        from foxglove.messages import Pose, TextPrimitive, Vector3

        return TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=yaw_quaternion(0.0)),
                             billboard=True, font_size=size, scale_invariant=True, color=self._color(rgba), text=text)

    def _line(self, points, rgba, thickness: float, z: float = 0.0, loop: bool = False):
        from foxglove.messages import LinePrimitive, LinePrimitiveLineType, Point3

        return LinePrimitive(type=LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip,
                             thickness=thickness, scale_invariant=False,
                             points=[Point3(x=float(x), y=float(y), z=z) for x, y in points],
                             color=self._color(rgba))

    def _entity(self, entity_id: str, frame: str, lifetime_s: float | None = None, **primitives):
        from foxglove.messages import Duration, SceneEntity

        life = None if lifetime_s is None else Duration.from_secs(lifetime_s)
        # stamped: Foxglove counts an entity's lifetime from its timestamp (0 would be 1970: gone at once)
        return SceneEntity(timestamp=self._stamp(), frame_id=frame, id=entity_id, lifetime=life, **primitives)

    @staticmethod
    def _update(*entities):
        from foxglove.messages import SceneUpdate

        return SceneUpdate(entities=list(entities))

    def _event(self, text: str, level: str = "Info") -> None:
        from foxglove.messages import Log, LogLevel

        self._log(self.ch_events, Log(timestamp=self._stamp(), level=getattr(LogLevel, level),
                                      message=f"t={self._t:.1f} s: {text}", name="ldt run"))

    # ------------------------------------------------------------------ the map
    def publish_map(self) -> None:
        """Every RSU's lanes, junctions, position and sensor range on ``/map``, and the frames on ``/tf``."""
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

        entities = []
        transforms = []
        for rsu in self.layout.rsus.values():
            lines = []
            for lane in rsu.geometry.lanes:
                if lane.kind == "internal":
                    lines.append(self._line(lane.points, _INTERNAL, 0.08, z=0.01))
                else:
                    lines.append(self._line(lane.points, _WALK if lane.kind == "walk" else _ROAD, lane.width_m,
                                            z=-0.02))
            lines += [self._line(j, _JUNCTION, 0.12, z=0.0, loop=True) for j in rsu.geometry.junctions]
            ox, oy = rsu.origin
            circle = [(ox + rsu.sensor_range_m * math.cos(a), oy + rsu.sensor_range_m * math.sin(a))
                      for a in (2 * math.pi * i / 72 for i in range(72))]
            lines.append(self._line(circle, (*_RSU[:3], 0.5), 0.1, z=0.02, loop=True))
            entities.append(self._entity(f"map/{rsu.id}", rsu.frame, lines=lines,
                                         cubes=[self._box(ox, oy, 0.0, (1.0, 1.0, 4.0), _RSU)],
                                         texts=[self._text(ox, oy, 5.0, rsu.id, _RSU, 16.0)]))
            transforms.append(FrameTransform(timestamp=self._stamp(), parent_frame_id="world", child_frame_id=rsu.frame,
                                             translation=Vector3(x=rsu.offset_x_m, y=0.0, z=0.0),
                                             rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
        self._log(self.ch_tf, FrameTransforms(transforms=transforms))
        self._log(self.ch_map, self._update(*entities))

    def _tick(self, t: float) -> None:
        """Once per record: the map when a client asked for it (or every ``MAP_EVERY_S``), the tables once a
        second of run clock."""
        self._t = max(self._t, t)
        self._now_ns = self._clock_ns()
        if self._map_due.is_set() or t - self._last_map >= MAP_EVERY_S:
            self._map_due.clear()
            self._last_map = t
            self.publish_map()
        if self.tables is not None and t - self._last_poll >= POLL_S:
            self._last_poll = t
            self._publish_tables(*self.tables.poll(t))

    # ------------------------------------------------------------------ the tap's records
    def truth(self, t: float, rsu: str, objects: Sequence[ObjectRecord]) -> None:
        self._tick(t)
        self._truth.setdefault(rsu, deque(maxlen=30)).append((round(t, 3), list(objects)))
        boxes = [self._box(o.x, o.y, o.yaw, (o.length, o.width, o.height or 1.5), _TRUTH) for o in objects]
        self._log(self.ch_truth, self._update(self._entity(f"truth/{rsu}", self._frame(rsu), 0.5, cubes=boxes)))

    def _truth_at(self, rsu: str, t: float) -> list[ObjectRecord] | None:
        for t_truth, objects in reversed(self._truth.get(rsu, ())):
            if abs(t_truth - t) < 0.02:  # frames are 0.1 s apart; a CPM carries its time in ms
                return objects
        return None

    def cp(self, t: float, rsu: str, objects: Sequence[ObjectRecord], encoding: str, meta: CpMeta) -> None:
        self._tick(t)
        truth = self._truth_at(rsu, t)
        offset = cp_offset_m(objects, truth) if truth is not None else None
        tap_ms = (meta.recv_time_ns - meta.send_time_ns) / 1e6
        boxes = [self._box(o.x, o.y, o.yaw, (o.length + 0.2, o.width + 0.2, (o.height or 1.5) + 0.2), _CP)
                 for o in objects]
        label = (f"{rsu} CP #{meta.seq}: {len(objects)} objects, {meta.nbytes} B {encoding}, "
                 f"tap {tap_ms:.1f} ms" + ("" if offset is None else f", offset {offset:.2f} m"))
        frame = self._frame(rsu)
        self._log(self.ch_cp, self._update(
            self._entity(f"cp/{rsu}", frame, 0.5, cubes=boxes),
            self._entity(f"cp-label/{rsu}", frame, 1.0,
                         texts=[self._text(meta.origin_x, meta.origin_y, 7.0, label, (1.0, 0.7, 0.3, 1.0))])))
        channel = self.ch_rsu.get(rsu)
        if channel is not None:
            self._log(channel, {"t": t, "rsu": rsu, "seq": meta.seq, "objects": len(objects), "bytes": meta.nbytes,
                         "encoding": encoding, "tap_latency_ms": tap_ms, "offset_m": offset})

    def ego(self, t: float, cav: str, odometry: Odometry, mode: str) -> None:
        self._tick(t)
        self._pose[cav] = odometry
        before = self._mode.get(cav)
        self._mode[cav] = mode
        if before is not None and before != mode:
            self._event(f"{cav}: {MODE_TEXT.get(before, before)} -> {MODE_TEXT.get(mode, mode)} drives")
        self._draw_cav(cav)
        for link, follow in self.layout.link_cav.items():
            if follow == cav and link in self._link:
                self._draw_link(link)

    def control(self, t: float, cav: str, command: ControlCommand) -> None:
        self._tick(t)

    def download(self, t: float, cav: str, state: DownloadState) -> None:
        self._tick(t)
        before = self._download.get(cav)
        self._download[cav] = state
        if before is None or before.state != state.state:
            text = f"{cav}: download {state.state}" + (f" {state.agent}" if state.agent else "")
            self._event(text + (f" ({state.detail})" if state.detail else ""),
                        "Warning" if state.state == "failed" else "Info")
        if cav in self._pose:
            self._draw_cav(cav)

    def link(self, t: float, link: str, state: LinkState) -> None:
        self._tick(t)
        before = self._link.get(link)
        self._link[link] = state
        now = self._link_state(link)
        if before is None or self._link_state(link, before) != now:
            d = state.distance_m
            why = f" ({state.cause})" if state.cause and state.cause != "start" else ""
            self._event(f"{link} {now}{why}" + ("" if d is None else f" at {d:.1f} m"),
                        "Warning" if now == "down" else "Info")
        self._draw_link(link)

    def _link_state(self, link: str, value: LinkState | None = None) -> str:
        """``down`` (an outage), ``out of range`` (the links node's range rule) or ``up``."""
        s = self._link[link] if value is None else value
        if s.outage:
            return "down"
        return "up" if s.in_range else "out of range"

    # ------------------------------------------------------------------ drawn from the state
    def _draw_cav(self, cav: str) -> None:
        odo = self._pose[cav]
        mode = self._mode.get(cav, "?")
        lines = [f"{cav}: {MODE_TEXT.get(mode, mode)}, {odo.v * 3.6:.0f} km/h"]
        dl = self._download.get(cav)
        if dl is not None:
            done = f" {dl.bytes_done / 1e6:.2f}/{dl.bytes_total / 1e6:.2f} MB" if dl.bytes_total else ""
            lines.append(f"agent {dl.agent or '-'}: {dl.state}{done}")
        kpi = self._kpi.get(cav)
        if kpi is not None:
            lat = "-" if kpi.latency_p50_ms is None else f"{kpi.latency_p50_ms:.1f}/{kpi.latency_max_ms:.1f} ms"
            lines.append(f"CP s{kpi.second}: {kpi.received}/{kpi.sent}, p50/max {lat}")
        from foxglove.messages import ArrowPrimitive, Pose, Vector3

        arrow = ArrowPrimitive(pose=Pose(position=Vector3(x=odo.x, y=odo.y, z=_EGO_SIZE[2] + 0.2),
                                         orientation=yaw_quaternion(odo.yaw)),
                               shaft_length=3.0, shaft_diameter=0.2, head_length=1.0, head_diameter=0.5,
                               color=self._color(_MODE.get(mode, _UNKNOWN_MODE)))
        rsu = self.layout.cav_rsu.get(cav, "")
        self._log(self.ch_cavs, self._update(self._entity(
            f"cav/{cav}", self._frame(rsu), 1.0,
            cubes=[self._box(odo.x, odo.y, odo.yaw, _EGO_SIZE, _MODE.get(mode, _UNKNOWN_MODE))], arrows=[arrow],
            texts=[self._text(odo.x, odo.y, 4.0, "\n".join(lines))])))

    def _draw_link(self, link: str) -> None:
        distance = self._link[link].distance_m
        state = self._link_state(link)
        rsu_id = self.layout.link_rsu.get(link)
        rsu = self.layout.rsus.get(rsu_id) if rsu_id is not None else None
        if rsu is None:
            return
        cav = self.layout.link_cav.get(link)
        ox, oy = rsu.origin
        text = f"{link} {'DOWN' if state == 'down' else state}" + ("" if distance is None else f" {distance:.1f} m")
        pose = self._pose.get(cav) if cav is not None else None
        rgba = {"up": _UP, "down": _DOWN}.get(state, _OUT_OF_RANGE)
        role = link.rsplit(".", 1)[-1]
        z = {"wifi": 3.0, "mmwave": 3.5, "cellular": 4.0}.get(role, 4.5)
        if pose is not None:
            entity = self._entity(f"link/{link}", rsu.frame,
                                  lines=[self._line([(ox, oy), (pose.x, pose.y)], rgba, 0.15, z=z)],
                                  texts=[self._text((ox + pose.x) / 2, (oy + pose.y) / 2, z + 0.5, text, rgba)])
        else:
            entity = self._entity(f"link/{link}", rsu.frame, texts=[self._text(ox, oy, z + 4.0, text, rgba)])
        self._log(self.ch_links, self._update(entity))

    def _publish_tables(self, seconds: list[CpSecond], fused: list[FusedFrame]) -> None:
        for s in seconds:
            self._kpi[s.cav] = s
            channel = self.ch_kpi.get(s.cav)
            if channel is not None:
                self._log(channel, {"t": float(s.second + 1), "cav": s.cav, "rsu": s.rsu, "second": s.second,
                             "sent": s.sent, "received": s.received, "delivery": s.delivery,
                             "latency_p50_ms": s.latency_p50_ms, "latency_max_ms": s.latency_max_ms})
        for f in fused:
            rsu = self.layout.rsus.get(f.rsu)
            if rsu is None:
                continue
            ox, oy = rsu.origin  # cp_fused positions are in the RSU's frame
            from foxglove.messages import Pose, SpherePrimitive, Vector3

            spheres = [SpherePrimitive(pose=Pose(position=Vector3(x=ox + x, y=oy + y, z=2.2),
                                                 orientation=yaw_quaternion(0.0)),
                                       size=Vector3(x=1.0, y=1.0, z=1.0),
                                       color=self._color(_FUSED.get(src, _FUSED["cp"])))
                       for src, x, y in f.objects]
            self._log(self.ch_fused, self._update(self._entity(f"fused/{f.cav}", rsu.frame, 1.5, spheres=spheres)))

    def close(self) -> None:
        """The tables' last settled seconds, then the server stops (its port is free again)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.tables is not None:
                # the seconds settled by the run's last record: later ones would count rows that the
                # nodes, stopping, turned into Parquet before this tail read them
                self._publish_tables(*self.tables.poll(self._t))
        finally:
            self._server.stop()
            self.port_freed = _wait_port_free(self.host, self.port, STOP_WAIT_S)


def _port_free(host: str, port: int) -> bool:
    import socket

    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT left by a client is no listener
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def _wait_port_free(host: str, port: int, timeout_s: float) -> bool:
    """Wait until nothing listens on ``host:port`` (the SDK's ``stop`` returns before its server thread has
    let the socket go); False at the timeout."""
    end = time.monotonic() + timeout_s
    while not _port_free(host, port):
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def layout_for_plan(plan) -> ViewLayout:
    """The :class:`ViewLayout` of a planned run: each RSU's twin network, position and sensor range."""
    from testbed.nodes.rsu_logic import rsu_map_origin
    from testbed.twin.world import intersection_geometry
    from testbed.view.mapgeo import read_network

    rsus = {}
    for i, (rsu_id, rsu) in enumerate(plan.rsus.items()):
        net_path, _, sensor_range = intersection_geometry(rsu.intersection)
        rsus[rsu_id] = RsuView(rsu_id, rsu_map_origin(rsu.intersection), float(sensor_range),
                               read_network(net_path), offset_x_m=i * TWIN_SPACING_M)
    cav_rsu = {cav_id: cav.rsu for cav_id, cav in plan.cavs.items()}
    link_cav = {lk.name: lk.follow_cav for lk in plan.links}
    link_rsu = {}
    for lk in plan.links:
        if lk.follow_cav is not None and lk.follow_cav in cav_rsu:
            link_rsu[lk.name] = cav_rsu[lk.follow_cav]
        else:
            owner = lk.name.rsplit(".", 1)[0]
            link_rsu[lk.name] = owner if owner in rsus else cav_rsu.get(owner, next(iter(rsus), ""))
    link_range = {lk.name: lk.range_m for lk in plan.links}
    return ViewLayout(rsus, cav_rsu, link_cav, link_rsu, link_range)


def parse_port(text: str | int | None) -> int:
    """``--view``'s port: 1024-65535 (a privileged port needs root; 0 would hide where it serves)."""
    try:
        port = DEFAULT_PORT if text in (None, "") else int(text)
    except (TypeError, ValueError):
        raise UserError(f"--view {text!r}: a port number, 1024-65535") from None
    if not 1024 <= port <= 65535:
        raise UserError(f"--view {port}: allowed 1024-65535")
    return port


def sink_for_run(arg: str, plan) -> FoxgloveView:
    """The tap's factory (``testbed.nodes.tap.SINK_FACTORIES["view"]``): the view of ``plan`` on port ``arg``."""
    layout = layout_for_plan(plan)
    return FoxgloveView(layout, parse_port(arg), tables=LiveTables(plan.run_dir, layout.cav_rsu),
                        name=f"ldt run {plan.scenario}")
