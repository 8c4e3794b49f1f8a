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
"inside the link's range" comes from it). Before the drive starts (no pose
yet) every link is up. Commands on stdin:
``outage LINK on|off`` (the orchestrator's time faults). The byte faults (an outage once a link
has delivered ``after_bytes`` down) it fires itself, from the one fault schedule
(``testbed.nodes.faults.FaultSchedule``, ``by="bytes"``). On stop: relays drained and closed, logs flushed,
``RUN/links/counters.json`` written, then ``tables/link_timing``: per link,
direction and transport, the emulator's own timing error (actual minus
scheduled egress, from the closed packet logs), late packets and kernel drops
(``testbed.net.timing``), which every latency of the run sits on.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

from testbed.net.range import in_range
from testbed.nodes import bus
from testbed.nodes.faults import FaultSchedule
from testbed.nodes.runtime import NodeContext, unpack_arrays
from testbed.runs.schema import LINK_TIMING
from testbed.runs.tables import Table

if TYPE_CHECKING:
    from testbed.net.profile import LinkProfile
    from testbed.net.reactor import Reactor
    from testbed.net.runtime import LinkRelay
    from testbed.runs.plan import LinkPlan


def _addr(s: str) -> tuple[str, int]:
    host, port = s.rsplit(":", 1)
    return host, int(port)


def build_relay(spec: LinkPlan, profile: LinkProfile, links_dir: Path, reactor: Reactor, pcap: bool) -> LinkRelay:
    """The link's relay (not started): its packet log beside the other links', and its pcap when asked.
    Under ``--isolation netns`` (``spec.tun``), the link's TUN pair instead, which stands where a relay does."""
    from testbed.net.runtime import LinkRelay

    if spec.tun is not None:
        from testbed.nodes.isolation import tun_link

        return tun_link(spec, profile, links_dir, reactor, pcap)

    return LinkRelay(profile, udp=[(_addr(a), _addr(b)) for a, b in spec.udp],
                     tcp=[(_addr(a), _addr(b)) for a, b in spec.tcp], seed=spec.seed,
                     log_path=links_dir / f"{spec.name}.parquet",
                     pcap_path=links_dir / f"{spec.name}.pcap" if pcap else None, reactor=reactor)


def main(ctx: NodeContext) -> int:
    from testbed.net.reactor import Reactor
    from testbed.net.runtime import LinkRelay

    plan = ctx.plan
    links_dir = ctx.run_dir / "links"
    links_dir.mkdir(parents=True, exist_ok=True)
    reactor = Reactor(realtime=plan.links_realtime)
    relays: dict[str, LinkRelay] = {}
    state = Table(ctx.run_dir, "link_state", ctx.id)
    follow: dict[str, list[str]] = {}  # cav -> its links that follow its distance
    up: dict[str, bool] = {}
    sessions = []
    try:
        profiles = {spec.name: plan.link_profile(spec.name) for spec in plan.links}  # all refusals before any relay
        for spec in plan.links:
            relay = build_relay(spec, profiles[spec.name], links_dir, reactor, plan.links_pcap)
            relay.start()
            relays[spec.name] = relay
            up[spec.name] = True
            if spec.follow_cav:
                follow.setdefault(spec.follow_cav, []).append(spec.name)
        reactor.start(name="ldt-links")
        ctx.log.info("relay timing (links.realtime): %s", reactor.realtime_state.summary())
        t0 = time.time_ns()
        for name in relays:
            state.add(t_ns=t0, link=name, in_range=True, up=True, distance_m=None, why="start")

        outage: dict[str, bool] = {name: False for name in relays}

        def set_outage(args: list[str]) -> None:
            name, value = args[0], args[1]
            if name not in relays or value not in ("on", "off"):
                raise ValueError(f"outage {name} {value}: unknown link or not on/off; links: {sorted(relays)}")
            outage[name] = value == "on"
            relays[name].link.set_outage(outage[name])
            # up = in range and not in outage (what the PDR's "inside the link's range" needs)
            state.add(t_ns=time.time_ns(), link=name, in_range=up[name], up=up[name] and not outage[name],
                      distance_m=None, why=f"outage {value}")
            ctx.log.info("%s: outage %s", name, value)

        ctx.on_command("outage", set_outage)

        def on_cavs(sample) -> None:
            meta, _ = unpack_arrays(sample.payload.to_bytes())
            t_ns = int(meta["wall_ns"])
            for cav, pose in meta["cavs"].items():
                d = math.hypot(pose[0], pose[1])
                for name in follow.get(cav, ()):
                    relay = relays[name]
                    relay.link.set_distance(d)
                    now_up = in_range(d, relay.profile.range_m)
                    if now_up != up[name]:
                        up[name] = now_up
                        state.add(t_ns=t_ns, link=name, in_range=now_up, up=now_up and not outage[name],
                                  distance_m=d, why="range")

        for rid, rsu in plan.rsus.items():
            s = bus.client_via(rsu.world_connect, timeout_ms=10_000)
            sessions.append(s)
            sessions.append(s.declare_subscriber(bus.K.cavs(rid), on_cavs))
        # outages that start once a link has delivered N bytes down (mid-download, whatever the
        # timing): the one fault schedule (testbed.nodes.faults), the byte faults are this process's
        faults = FaultSchedule(plan.faults, by="bytes")

        def delivered(name: str) -> int:
            return relays[name].link.counters.as_dict()["down"]["delivered"]["bytes"]

        # each link's clock origin: where its capacity trace and outage schedule start (time.time_ns)
        ctx.emit("ready", links=sorted(relays), epochs_ns={n: r.link.start_ns for n, r in relays.items()})
        t0_mono = time.monotonic()
        while not ctx.stop.is_set():
            for a in faults.poll(time.monotonic() - t0_mono, delivered if faults.watched_links() else None):
                on = a.kind == "outage_on"
                set_outage([a.link, "on" if on else "off"])
                ctx.emit("fault", link=a.link, outage=on, **({"after_bytes": a.after_bytes} if on else {}))
            ctx.stop.wait(0.002 if not faults.done else 0.5)
        return 0
    finally:
        for s in reversed(sessions):
            try:
                (s.undeclare if hasattr(s, "undeclare") else s.close)()
            except Exception:  # noqa: BLE001
                pass
        counters = {}
        for name, relay in relays.items():
            try:
                counters[name] = relay.counters() if relay.link is not None else {}
            except Exception as exc:  # noqa: BLE001
                counters[name] = {"error": str(exc)}
        # one drain for all relays: 60 relays draining one after another outlasted the grace period
        LinkRelay.stop_all(relays.values(), drain_s=0.5)
        reactor.close()
        (links_dir / "counters.json").write_text(json.dumps(counters, indent=1), encoding="utf-8")
        state.close()
        _write_timing(ctx, relays)


def _write_timing(ctx: NodeContext, relays: dict) -> None:
    """``tables/link_timing`` from every link's closed packet log; a link whose log cannot be read
    is logged and left out (its rows would be guesses), the others are still written."""
    timing = Table(ctx.run_dir, LINK_TIMING, ctx.id)
    try:
        for name, relay in relays.items():
            try:
                rows = relay.timing_rows(name)
            except Exception as exc:  # noqa: BLE001
                ctx.log.warning("%s: no link_timing rows: %s", name, exc)
                continue
            for row in rows:
                timing.add(**row)
    finally:
        timing.close()
