"""The links process: every emulated link of the run, on one reactor, following the CAVs.

For each link of the plan a ``LinkRelay`` (UDP and/or TCP relays sharing one
``Link`` model, so a radio's flows share its capacity and its range), with its
packet log in ``RUN/links/<link>.parquet`` (and with ``Plan.links_pcap``, ``ldt run --pcap``, the
packets themselves in ``RUN/links/<link>.pcap``). Each link runs the profile the plan
carries (``LinkPlan.link_profile``: the content resolved when the run was
planned), never a profile loaded again by name. A CAV's Wi-Fi and mmWave links
follow its distance to its RSU: the process subscribes to the world bus's CAV
poses and calls ``Link.set_distance``; ``tables/link_state`` records every
up/down change by the one range rule (``testbed.net.range.in_range``; the PDR's
"inside the link's range" comes from it), and puts the same change on the bus, on
the link's ROS 2 topic ``/ldt/links/<link>/state`` (``testbed.nodes.link_states``: the
bus tap and a ROS 2 user hear every change, the byte faults' outages too). Before the drive
starts (no pose yet) every link is up. Commands on stdin:
``outage LINK on|off`` (the orchestrator's time faults). The byte faults (an outage once a link
has delivered ``after_bytes`` down) it fires itself, from the one fault schedule
(``testbed.nodes.faults.FaultSchedule``, ``by="bytes"``). On stop: relays drained and closed, logs flushed,
``RUN/links/counters.json`` written, then ``tables/link_timing``: per link,
direction and transport, the emulator's own timing error (actual minus
scheduled egress, from the closed packet logs), late packets and kernel drops
(``testbed.net.timing``), which every latency of the run sits on.

The relays run in a child process (``testbed.nodes.links_relays``), so that no thread of this one
(zenoh's callbacks, the pose subscriber) shares a GIL with the reader that stamps each packet: this
process keeps the bus work, and steers each link's model there over ``apply_control``'s protocol.
The child writes the packet logs, pcaps, ``counters.json`` and ``link_timing``. ``$LDT_LINKS_RELAYS``
``inline`` runs the relays here, on one reactor, as before; the TUN links of ``--isolation netns``
(descriptors this process was handed) always do.
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import TYPE_CHECKING

from testbed.net.range import in_range
from testbed.nodes import bus
from testbed.nodes.faults import FaultSchedule
from testbed.nodes.link_states import LinkStates
from testbed.nodes.links_relays import RelaysProcess, build_relay, close_relays
from testbed.nodes.runtime import NodeContext, unpack_arrays
from testbed.runs.tables import Table

if TYPE_CHECKING:
    from testbed.net.runtime import LinkRelay


#: ``inline``: the relays on a reactor in this process (the way before the relays process)
RELAYS_ENV = "LDT_LINKS_RELAYS"
#: a measurement hook: ``1`` starts a pure-Python busy thread in this process (the worst a bus
#: callback can do to the relays' timing; ``docs/links.md``)
BUSY_THREAD_ENV = "LDT_LINKS_BUSY_THREAD"
#: the most the node waits for the relays process's ready line (imports on a loaded host)
RELAYS_READY_S = 25.0
#: the most the node waits for the relays process's stop (drain, logs, tables): inside the 4 s the
#: orchestrator gives after ``stop`` before its SIGTERM
RELAYS_STOP_S = 3.5


_preloaded: RelaysProcess | None = None


def _relays_inline(ctx: NodeContext) -> bool:
    return os.environ.get(RELAYS_ENV) == "inline" or any(spec.tun is not None for spec in ctx.plan.links)


def preload(ctx: NodeContext) -> None:
    """Start the relays process now, before the node's turn (``ldt node links`` calls it before
    ``NodeContext.wait_start``): it loads its code meanwhile and opens nothing until :func:`main`.
    A stop before the turn ends it too (its stdin closes with this process)."""
    global _preloaded
    if not _relays_inline(ctx) and _preloaded is None:
        _preloaded = RelaysProcess(ctx.plan_path, ctx.id, wait_start=True)


def main(ctx: NodeContext) -> int:
    """The links node: its relays in a child process, or here (``$LDT_LINKS_RELAYS=inline``, TUN links)."""
    if os.environ.get(BUSY_THREAD_ENV) == "1":
        _start_busy_thread(ctx)
    if _relays_inline(ctx):
        return _main_inline(ctx)
    return _main_child(ctx)


def _start_busy_thread(ctx: NodeContext) -> None:
    import threading

    def spin() -> None:
        x = 0
        while not ctx.stop.is_set():
            x += 1

    ctx.log.warning("%s=1: a busy Python thread runs beside the links (a measurement)", BUSY_THREAD_ENV)
    threading.Thread(target=spin, name="busy", daemon=True).start()


def _fire_faults(ctx: NodeContext, faults: FaultSchedule, run_t: float, delivered, set_outage) -> None:
    """The outages due at ``run_t`` (by time, or by the bytes a link has delivered down), applied
    and reported to the orchestrator: one schedule for both ways of running the relays."""
    for a in faults.poll(run_t, delivered if faults.watched_links() else None):
        on = a.kind == "outage_on"
        # a byte fault's outage says so on the bus (link_states): what made the link go down
        cause = [f"outage on after {a.after_bytes} B"] if on and a.after_bytes is not None else []
        set_outage([a.link, "on" if on else "off", *cause])
        ctx.emit("fault", link=a.link, outage=on, **({"after_bytes": a.after_bytes} if on else {}))


def _close_sessions(sessions: list) -> None:
    """The pose subscriber and the session, last declared first; a stop must not fail on one."""
    for s in reversed(sessions):
        try:
            (s.undeclare if hasattr(s, "undeclare") else s.close)()
        except Exception:  # noqa: BLE001
            pass


def _followers(plan) -> dict[str, list[str]]:
    """CAV -> its links that follow its distance (``follow_cav``), in plan order."""
    follow: dict[str, list[str]] = {}
    for spec in plan.links:
        if spec.follow_cav:
            follow.setdefault(spec.follow_cav, []).append(spec.name)
    return follow


def _link_distances(sample, follow: dict[str, list[str]], states: LinkStates):
    """A world's CAV poses (one ``cavs`` sample): the frame noted in ``states``, then (link, the CAV's
    distance to its RSU, the frame's wall time) for every link that follows a CAV of it. Both relay
    modes' pose callbacks start from this."""
    meta, _ = unpack_arrays(sample.payload.to_bytes())
    t_ns = int(meta["wall_ns"])
    states.note_frame(float(meta["run_t"]), t_ns)
    for cav, pose in meta["cavs"].items():
        d = math.hypot(pose[0], pose[1])
        for name in follow.get(cav, ()):
            yield name, d, t_ns


def _main_child(ctx: NodeContext) -> int:
    plan = ctx.plan
    profiles = {spec.name: plan.link_profile(spec.name) for spec in plan.links}  # all refusals before any relay
    global _preloaded
    child, _preloaded = _preloaded or RelaysProcess(ctx.plan_path, ctx.id, wait_start=True), None
    state = None
    states: LinkStates | None = None
    sessions = []
    try:
        child.start()
        # the bus's sessions open while the relays process loads
        clients = [bus.client_via(rsu.world_connect, timeout_ms=10_000) for rsu in plan.rsus.values()]
        sessions.extend(clients)
        try:
            ready = child.wait_ready(RELAYS_READY_S, ctx.stop)
        except RuntimeError:
            if ctx.stop.is_set():  # stopped while the relays started: not a failure
                return 0
            raise
        ctx.log.info("relays process %d ready; relay timing (links.realtime): %s", child.proc.pid, ready["timing"])
        names = list(ready["links"])
        state = Table(ctx.run_dir, "link_state", ctx.id)
        follow = _followers(plan)
        world_of = dict(zip(plan.rsus, clients))
        states = LinkStates(state, names, {n: world_of.get(bus.link_world(plan, n)) for n in names})
        states.start()

        def set_outage(args: list[str]) -> None:
            name, value = args[0], args[1]
            if name not in states.in_range or value not in ("on", "off"):
                raise ValueError(f"outage {name} {value}: unknown link or not on/off; links: {sorted(states.in_range)}")
            child.request(name, outage=value == "on")
            # up = in range and not in outage (what the PDR's "inside the link's range" needs)
            states.set_outage(name, value == "on", " ".join(args[2:]) or None)
            ctx.log.info("%s: outage %s", name, value)

        ctx.on_command("outage", set_outage)

        # the bus's callback never waits for the relays process (a zenoh callback that blocks holds
        # back the publisher, and with it the world and the RSUs): it notes each link's newest
        # distance, and this thread's loop hands them over
        distances: dict[str, float] = {}
        lock = threading.Lock()
        wake = threading.Event()

        def on_cavs(sample) -> None:
            for name, d, t_ns in _link_distances(sample, follow, states):
                with lock:
                    distances[name] = d
                states.set_range(name, in_range(d, profiles[name].range_m), d, t_ns)
            wake.set()

        def hand_over() -> None:
            with lock:
                todo = list(distances.items())
                distances.clear()
            for name, d in todo:
                child.request(name, distance_m=d)

        for rid, s in zip(plan.rsus, clients):
            sessions.append(s.declare_subscriber(bus.K.cavs(rid), on_cavs))
        faults = FaultSchedule(plan.faults, by="bytes")

        def delivered(name: str) -> int:
            return child.request(name, counters=True)["counters"]["down"]["delivered"]["bytes"]

        ctx.ready(links=sorted(names), epochs_ns=ready["epochs_ns"])
        t0_mono = time.monotonic()
        while not ctx.stop.is_set():
            if child.proc.poll() is not None:
                raise RuntimeError(f"the relays process exited during the run (exit {child.proc.returncode})")
            hand_over()
            _fire_faults(ctx, faults, time.monotonic() - t0_mono, delivered, set_outage)
            states.poll()
            wake.wait(0.002 if not faults.done else 0.05)
            wake.clear()
        return 0
    finally:
        if states is not None:
            states.close()
        _close_sessions(sessions)
        if not child.stop(timeout_s=RELAYS_STOP_S):
            ctx.log.error("the relays process did not stop cleanly (exit %s): its logs may be short",
                          child.proc.returncode)
        if state is not None:
            state.close()


def _main_inline(ctx: NodeContext) -> int:
    from testbed.net.reactor import Reactor

    plan = ctx.plan
    links_dir = ctx.run_dir / "links"
    links_dir.mkdir(parents=True, exist_ok=True)
    reactor = Reactor(realtime=plan.links_realtime)
    relays: dict[str, LinkRelay] = {}
    state = Table(ctx.run_dir, "link_state", ctx.id)
    follow = _followers(plan)
    states: LinkStates | None = None
    sessions = []
    try:
        profiles = {spec.name: plan.link_profile(spec.name) for spec in plan.links}  # all refusals before any relay
        for spec in plan.links:
            relay = build_relay(spec, profiles[spec.name], links_dir, reactor, plan.links_pcap)
            relay.start()
            relays[spec.name] = relay
        reactor.start(name="ldt-links")
        ctx.log.info("relay timing (links.realtime): %s", reactor.realtime_state.summary())
        world_of = {rid: bus.client_via(rsu.world_connect, timeout_ms=10_000) for rid, rsu in plan.rsus.items()}
        sessions.extend(world_of.values())
        states = LinkStates(state, list(relays), {n: world_of.get(bus.link_world(plan, n)) for n in relays})
        states.start()

        def set_outage(args: list[str]) -> None:
            name, value = args[0], args[1]
            if name not in relays or value not in ("on", "off"):
                raise ValueError(f"outage {name} {value}: unknown link or not on/off; links: {sorted(relays)}")
            relays[name].link.set_outage(value == "on")
            # up = in range and not in outage (what the PDR's "inside the link's range" needs)
            states.set_outage(name, value == "on", " ".join(args[2:]) or None)
            ctx.log.info("%s: outage %s", name, value)

        ctx.on_command("outage", set_outage)

        def on_cavs(sample) -> None:
            for name, d, t_ns in _link_distances(sample, follow, states):
                relay = relays[name]
                relay.link.set_distance(d)
                states.set_range(name, in_range(d, relay.profile.range_m), d, t_ns)

        for rid, s in world_of.items():
            sessions.append(s.declare_subscriber(bus.K.cavs(rid), on_cavs))
        # outages that start once a link has delivered N bytes down (mid-download, whatever the
        # timing): the one fault schedule (testbed.nodes.faults), the byte faults are this process's
        faults = FaultSchedule(plan.faults, by="bytes")

        def delivered(name: str) -> int:
            return relays[name].link.counters.as_dict()["down"]["delivered"]["bytes"]

        # each link's clock origin: where its capacity trace and outage schedule start (time.time_ns)
        ctx.ready(links=sorted(relays), epochs_ns={n: r.link.start_ns for n, r in relays.items()})
        t0_mono = time.monotonic()
        while not ctx.stop.is_set():
            _fire_faults(ctx, faults, time.monotonic() - t0_mono, delivered, set_outage)
            states.poll()
            ctx.stop.wait(0.002 if not faults.done else 0.1)
        return 0
    finally:
        if states is not None:
            states.close()
        _close_sessions(sessions)
        close_relays(ctx, relays, reactor)
        state.close()
