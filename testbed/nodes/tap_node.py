"""The bus tap: a read-only node that decodes what a run carries and hands it to sinks.

Started by ``ldt run`` when the run asks for a recording or a view (``--mcap FILE``, ``--view``:
``run_scenario(tap=[(kind, arg), ...])``), as ``ldt node tap --id tap --sink KIND=ARG ...``, in the
last start stage beside the CAVs, so it is listening before the drive begins.

What it listens to, and where (it never crosses an emulated link: it is an observer, not a radio):

- each world's peer (a client to ``world_connect``): the ground truth (``ldt/world/<rsu>/truth``:
  every object with its SUMO id), the CAVs' poses of that twin (``ldt/world/<rsu>/cavs``: the link
  states' distances), and each CAV's ROS 2 topics on rmw_zenoh's keys (odometry, control, mode,
  agent download: ``testbed.messages.ego``), which the CAVs put on their world session;
- each RSU's peer (a client to its ``agents_listen`` endpoint, direct): its CP on the key of the
  run's encoding (``bus.K.cp_for``), decoded by the same codecs as a CAV's (compact, ros2, cpm),
  without the CAV's signature, freshness or replay checks: the tap shows what was sent.

On a closed bus the tap has its own identity (role ``tap``, ``pki``), and the access control of
every world and RSU lets it subscribe (and watch liveliness tokens) and nothing else: it cannot
put, reply or declare a queryable (``bus.access_control``; ``tests/nodes/test_tap_bus.py`` shows a
put refused).

Threads: zenoh's callbacks only queue the sample; one thread (the node's main) decodes it into
records (``testbed.nodes.tap``) and calls the sinks in order, so a sink sees one call at a time.
A sink that raises is logged and dropped; the others go on. At the stop the queue is drained, every
sink is closed, and ``RUN/tap.json`` says what was decoded, refused and dropped per kind.

Link states: the links node publishes every change of a link's state (``ldt_msgs/LinkState`` on
the link's rmw_zenoh key, ``bus.K.link_state``, on the world of the link's RSU, ``bus.link_world``:
in range or not, outage or not, what made the change, by time or after N bytes, and the links
node's own time of it), and the tap subscribes. Every world frame it makes one ``link`` record per
link of that twin (a link that follows a CAV: when the frame has the CAV's pose, with its distance
to the RSU), its state the links node's newest; where no state of that link was heard (a links
node that does not publish, a tap that joined late and missed it), the state is derived from the
plan as before: the time faults (``faults.FaultSchedule``) and the range rule, so an outage after
bytes does not show there. Each record says which (``LinkState.source``), and ``RUN/tap.json``'s
``link_sources`` counts them per link.

Under ``--isolation netns`` the tap runs in a namespace of its own on the harness network (no
emulated link), and reaches each RSU's peer at the RSU's harness address
(``isolation.harness_endpoint``), as the world bus is reached.
"""

from __future__ import annotations

import importlib
import json
import math
import queue
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

from testbed.nodes import bus
from testbed.nodes.runtime import NodeContext, end_process, unpack_arrays
from testbed.nodes.tap import (
    SINK_FACTORIES,
    ControlCommand,
    CpMeta,
    DownloadState,
    LinkState,
    ObjectRecord,
    Odometry,
    TapSink,
    parse_sink_arg,
)
from testbed.runs.plan import Plan

#: the samples the queue holds at most: beyond, a sample is dropped and counted (a sink too slow)
QUEUE_MAX = 10_000
#: after the stop: samples are taken until none came for DRAIN_QUIET_S, at most DRAIN_MAX_S (the
#: node's stop budget is 4 s before the orchestrator's SIGTERM)
DRAIN_QUIET_S, DRAIN_MAX_S = 0.3, 1.5


class Tap:
    """Samples in, records out: the tap's decoding, without zenoh (tests feed it bytes).

    ``sinks``: where the records go; ``log``: a logger (a sink's exception is logged there)."""

    def __init__(self, plan: Plan, sinks: Sequence[TapSink], log: Any, clock_ns: Callable[[], int] = time.time_ns) \
            -> None:
        from testbed.nodes.faults import FaultSchedule
        from testbed.nodes.rsu_logic import rsu_map_origin

        self.plan = plan
        self.sinks = list(sinks)
        self.log = log
        self.clock_ns = clock_ns
        self.encoding = plan.cp.encoding
        self.origin = {rid: rsu_map_origin(r.intersection) for rid, r in plan.rsus.items()}
        self.cav_rsu = {c.id: c.rsu for c in plan.cavs.values()}
        self.mode = {cid: "conventional" for cid in plan.cavs}
        self._offset: dict[str, float] = {}  # per RSU: the twin's time minus the run clock (CP's t is the twin's)
        self._follow = {ln.name: ln.follow_cav for ln in plan.links if ln.follow_cav}
        self._range = {ln.name: ln.range_m for ln in plan.links}
        self._links_of: dict[str, list[str]] = {rid: [] for rid in plan.rsus}
        for ln in plan.links:
            self._links_of.setdefault(bus.link_world(plan, ln.name) or "", []).append(ln.name)
        self._faults = FaultSchedule(plan.faults, by="time")
        self._outages: set[str] = set()
        self._stream: dict[str, dict[str, Any]] = {}  # link -> the links node's newest state (ego.decode_link)
        self._derived: dict[str, tuple[bool, bool]] = {}  # link -> (in range, outage) the plan gave last
        self._derived_cause: dict[str, str] = {}
        self.link_sources: dict[str, Counter[str]] = {ln.name: Counter() for ln in plan.links}
        """Link records per link and source (``LinkState.source``)."""
        self.records: Counter[str] = Counter()
        """Records handed to the sinks, per method."""
        self.rejected: Counter[str] = Counter()
        """Samples that did not decode, per ``<kind>:<reason>``."""
        self.dropped_sinks: list[str] = []

    # ---- the sinks
    def _call(self, method: str, *args: Any) -> None:
        self.records[method] += 1
        for sink in list(self.sinks):
            try:
                getattr(sink, method)(*args)
            except Exception:  # noqa: BLE001 - one bad sink must not end the others
                self.log.exception("tap sink %s failed in %s: dropped for the rest of the run",
                                   type(sink).__name__, method)
                self.sinks.remove(sink)
                self.dropped_sinks.append(type(sink).__name__)

    def close(self) -> None:
        for sink in self.sinks:
            try:
                sink.close()
            except Exception:  # noqa: BLE001
                self.log.exception("tap sink %s failed to close", type(sink).__name__)
                self.dropped_sinks.append(type(sink).__name__)
        self.sinks = []

    # ---- samples
    def on_truth(self, rsu: str, payload: bytes) -> None:
        from testbed.nodes.cp_message import CATEGORY_TO_LABEL
        from testbed.nodes.world_node import truth_from_message
        from testbed.twin.frame import CATEGORIES
        from testbed.twin.perception import CATEGORY_HEIGHT_M

        try:
            meta, gt = truth_from_message(payload)
        except Exception as exc:  # noqa: BLE001 - a sample the tap cannot read is counted, not fatal
            self._reject("truth", type(exc).__name__)
            return
        t = float(meta["run_t"])
        self._offset[rsu] = float(meta["t"]) - t
        ox, oy = self.origin[rsu]
        cat = [int(c) for c in gt.category]
        objects = [ObjectRecord(id=str(gt.sumo_id[i]), label=int(CATEGORY_TO_LABEL[cat[i]]),
                                x=float(gt.x[i]) + ox, y=float(gt.y[i]) + oy, yaw=float(gt.yaw[i]),
                                length=float(gt.length[i]), width=float(gt.width[i]),
                                height=float(CATEGORY_HEIGHT_M[CATEGORIES[cat[i]]]),
                                v_lon=float(gt.v_lon[i]), v_lat=float(gt.v_lat[i]))
                   for i in range(len(gt.sumo_id))]
        self._call("truth", t, rsu, objects)

    def on_link_state(self, link: str, payload: bytes) -> None:
        """One ``LinkState`` of the links node on ``link``'s key: that link's state from now on."""
        from testbed.messages import MessageDecodeError, ego

        try:
            d = ego.decode_link(payload)
        except MessageDecodeError as exc:
            self._reject("link_state", exc.reason)
            return
        if d["link"] != link:  # the key names the link: a message about another is not this link's
            self._reject("link_state", "wrong_link")
            return
        held = self._stream.get(link)
        if held is not None and (d["link_time_ns"] or 0) < (held["link_time_ns"] or 0):
            self._reject("link_state", "stale")  # older than the state held (sent again to a new subscriber)
            return
        self._stream[link] = d

    def on_cavs(self, rsu: str, payload: bytes) -> None:
        """The world's CAV poses of one frame: a link record for each link of this twin."""
        from testbed.net.range import in_range

        try:
            meta, _ = unpack_arrays(payload)
            t, poses = float(meta["run_t"]), meta["cavs"]
        except Exception as exc:  # noqa: BLE001
            self._reject("cavs", type(exc).__name__)
            return
        for a in self._faults.poll(t):
            if a.kind == "outage_on" and a.link:
                self._outages.add(a.link)
            elif a.kind == "outage_off" and a.link:
                self._outages.discard(a.link)
        for name in self._links_of.get(rsu, ()):
            cav = self._follow.get(name)
            distance = None
            if cav is not None:
                if cav not in poses:
                    continue
                p = poses[cav]
                distance = float(math.hypot(p[0], p[1]))
            s = self._stream.get(name)
            if s is not None:
                state = LinkState(up=s["up"], in_range=s["in_range"], outage=s["outage"], distance_m=distance,
                                  cause=s["cause"], since_ns=s["link_time_ns"], source="links")
            else:
                now = (in_range(distance, self._range[name]), name in self._outages)
                before = self._derived.get(name)
                if before is None:
                    self._derived_cause[name] = "start"
                elif now[1] != before[1]:
                    self._derived_cause[name] = "outage on" if now[1] else "outage off"
                elif now[0] != before[0]:
                    self._derived_cause[name] = "range"
                self._derived[name] = now
                state = LinkState(up=now[0] and not now[1], in_range=now[0], outage=now[1], distance_m=distance,
                                  cause=self._derived_cause[name], source="plan")
            self.link_sources[name][state.source] += 1
            self._call("link", t, name, state)

    def on_cp(self, rsu: str, payload: bytes, attachment: bytes | None, recv_ns: int) -> None:
        from testbed.nodes import cp_message as cpm

        try:
            if self.encoding == "compact":
                msg = cpm.decode(payload)
            else:
                msg = cpm.decode_foreign(payload, attachment, self.encoding, rsu_id=self.plan.rsus[rsu].numeric_id,
                                         origin_xy=self.origin[rsu])
        except cpm.CpDecodeError as exc:
            self._reject("cp", exc.reason)
            return
        ox, oy = float(msg.origin_x), float(msg.origin_y)
        n = len(msg)
        cols = {f: getattr(msg, f).tolist() for f in ("object_id", "label", "x", "y", "yaw", "length", "width",
                                                      "height", "v_lon", "v_lat", "existence_probability")}
        objects = [ObjectRecord(id=f"{rsu}:{cols['object_id'][i]}", label=int(cols["label"][i]),
                                x=cols["x"][i] + ox, y=cols["y"][i] + oy, yaw=cols["yaw"][i],
                                length=cols["length"][i], width=cols["width"][i], height=cols["height"][i],
                                v_lon=cols["v_lon"][i], v_lat=cols["v_lat"][i],
                                existence_probability=cols["existence_probability"][i]) for i in range(n)]
        meta = CpMeta(seq=int(msg.seq), send_time_ns=int(msg.send_time_ns), recv_time_ns=int(recv_ns),
                      nbytes=len(payload), origin_x=ox, origin_y=oy)
        self._call("cp", float(msg.t) - self._offset.get(rsu, 0.0), rsu, objects, self.encoding, meta)

    def on_ego(self, cav: str, kind: str, payload: bytes) -> None:
        """One sample of a CAV's ROS 2 topic ``kind`` (``ego.CAV_TOPICS``)."""
        from testbed.messages import MessageDecodeError, ego

        try:
            if kind == "odometry":
                o = ego.decode_odometry(payload)
                self._call("ego", o["t"], cav, Odometry(o["x"], o["y"], o["yaw"], o["v"], o["yaw_rate"]),
                           self.mode[cav])
            elif kind == "control":
                c = ego.decode_control(payload)
                self._call("control", c["t"], cav, ControlCommand(c["speed"], c["steering_angle"], self.mode[cav]))
            elif kind == "mode":
                self.mode[cav] = ego.decode_mode(payload)
            elif kind == "agent_download":
                d = ego.decode_download(payload)
                self._call("download", d["t"], cav, DownloadState(d["state"], d["agent"], d["bytes_done"],
                                                                  d["bytes_total"], d["detail"]))
            else:
                raise ValueError(f"unknown ego topic kind {kind!r}")
        except MessageDecodeError as exc:
            self._reject(kind, exc.reason)

    def _reject(self, kind: str, reason: str) -> None:
        self.rejected[f"{kind}:{reason}"] += 1

    def summary(self) -> dict[str, Any]:
        return {"records": dict(self.records), "rejected": dict(self.rejected), "dropped_sinks": self.dropped_sinks,
                "link_sources": {name: dict(c) for name, c in self.link_sources.items()}}


def make_sinks(specs: Sequence[tuple[str, str]], plan: Plan) -> list[TapSink]:
    """The sinks of ``--sink KIND=ARG`` (``tap.SINK_FACTORIES``), built in this process."""
    out = []
    for kind, arg in specs:
        module, _, name = SINK_FACTORIES[kind].partition(":")
        out.append(getattr(importlib.import_module(module), name)(arg, plan))
    return out


def subscriptions(plan: Plan) -> dict[str, list[tuple[str, str, str]]]:
    """Per session (``world:<rsu>`` or ``rsu:<rsu>``), the (key, handler, argument) the tap subscribes to."""
    from testbed.messages import ego

    out: dict[str, list[tuple[str, str, str]]] = {}
    for rid in plan.rsus:
        w = [(bus.K.truth(rid), "truth", rid), (bus.K.cavs(rid), "cavs", rid)]
        w += [(bus.K.link_state(ln.name), "link_state", ln.name) for ln in plan.links
              if bus.link_world(plan, ln.name) == rid]
        for c in plan.cavs.values():
            if c.rsu == rid:
                w += [(ego.keyexpr(kind, c.id), kind, c.id) for kind in ego.CAV_TOPICS]
        out[f"world:{rid}"] = w
        out[f"rsu:{rid}"] = [(bus.K.cp_for(rid, plan.cp.encoding), "cp", rid)]
    return out


def rsu_endpoint(plan: Plan, rsu: str) -> str:
    """Where the tap reaches ``rsu``'s peer: its agents endpoint (TCP, direct: no emulated link), on
    loopback, or under ``--isolation netns`` at the RSU's harness address (it listens on 0.0.0.0)."""
    ep = plan.rsus[rsu].agents_listen
    if plan.isolation == "netns":
        from testbed.nodes.isolation import harness_endpoint

        return harness_endpoint(plan, rsu, ep)
    return ep


def main(ctx: NodeContext, sink_specs: Sequence[str]) -> None:
    """Listen until told to stop, then drain, close the sinks, write ``RUN/tap.json``."""
    specs = [parse_sink_arg(s) for s in sink_specs]
    plan = ctx.plan
    tap = Tap(plan, make_sinks(specs, plan), ctx.log)
    samples: queue.Queue = queue.Queue(maxsize=QUEUE_MAX)
    overflow = Counter()

    def handler(kind: str, arg: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            recv = time.time_ns()
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            try:
                samples.put_nowait((kind, arg, sample.payload.to_bytes(), att, recv))
            except queue.Full:
                overflow[kind] += 1
        return on_sample

    sessions, handles, left = [], [], []
    try:
        for where, subs in subscriptions(plan).items():
            role, rid = where.split(":")
            endpoint = plan.rsus[rid].world_connect if role == "world" else rsu_endpoint(plan, rid)
            s = bus.client_via(endpoint, timeout_ms=10_000)
            sessions.append(s)
            handles += [s.declare_subscriber(key, handler(kind, arg)) for key, kind, arg in subs]
        ctx.ready(sinks=[k for k, _ in specs])
        while not ctx.stop.is_set():
            try:
                item = samples.get(timeout=0.2)
            except queue.Empty:
                continue
            _dispatch(tap, *item)
        # told to stop last (the orchestrator stops in reverse start order): what the others sent
        # as they stopped is still on its way; take it until the bus is quiet for DRAIN_QUIET_S
        end = time.monotonic() + DRAIN_MAX_S
        while time.monotonic() < end:
            try:
                item = samples.get(timeout=DRAIN_QUIET_S)
            except queue.Empty:
                break
            _dispatch(tap, *item)
    finally:
        for h in handles:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001
                pass
        closers = bus.start_closing(sessions)
        while not samples.empty():
            _dispatch(tap, *samples.get_nowait())
        tap.close()
        summary = {**tap.summary(), "queue_overflow": dict(overflow), "sinks": [k for k, _ in specs]}
        (ctx.run_dir / "tap.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
        ctx.log.info("tap: %s", json.dumps(summary))
        left = bus.still_closing(closers, time.monotonic() + 2.0)
    end_process(ctx, 0, left)


def _dispatch(tap: Tap, kind: str, arg: str, payload: bytes, att: bytes | None, recv: int) -> None:
    if kind == "truth":
        tap.on_truth(arg, payload)
    elif kind == "cavs":
        tap.on_cavs(arg, payload)
    elif kind == "cp":
        tap.on_cp(arg, payload, att, recv)
    elif kind == "link_state":
        tap.on_link_state(arg, payload)
    else:
        tap.on_ego(arg, kind, payload)
