"""A link made live: its relays on a reactor thread, with packet log, pcap and control port.

Describe, then run: ``LinkRelay.plan()`` returns what would be started (plain
data a test can assert), ``start()`` binds and runs it, ``stop()`` closes every
socket, flushes the log and the pcap, and is safe to call twice or from a
``finally``; after it, ``timing_rows()`` sums up from the log how far the
relays' sends were from the model's schedule (``testbed.net.timing``). The
``Link`` it drives can be steered from any thread
(``set_distance``, ``set_outage``, ``set_profile``).
"""

from __future__ import annotations

import json
import logging
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.errors import UserError
from testbed.net.link import Link
from testbed.net.profile import LinkProfile, load_profile
from testbed.net.reactor import Reactor
from testbed.net.realtime import RealtimeConfig
from testbed.net.sockets import Address, bind_udp, format_address
from testbed.net.tcp_relay import TcpRelay
from testbed.net.timing import LATE_AFTER_NS
from testbed.net.udp_relay import UdpRelay

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RelayPlan:
    """What a LinkRelay will start, before anything is bound."""

    profile: str
    seed: int
    udp: tuple[tuple[str, str], ...]
    tcp: tuple[tuple[str, str], ...]
    log_path: str | None
    pcap_path: str | None
    control: str | None
    range_m: float | None
    transparent: dict[str, bool] = field(default_factory=dict)
    realtime: dict[str, Any] = field(default_factory=dict)
    """How the reactor thread asks to be timed (``RealtimeConfig.as_dict``)."""


class LinkRelay:
    """One emulated link with any number of UDP and TCP LISTEN=TARGET relays."""

    def __init__(
        self,
        profile: LinkProfile,
        *,
        udp: Iterable[tuple[Address, Address]] = (),
        tcp: Iterable[tuple[Address, Address]] = (),
        seed: int = 0,
        log_path: str | Path | None = None,
        pcap_path: str | Path | None = None,
        control: Address | None = None,
        reactor: Reactor | None = None,
        spin_us: float = 150.0,
        late_after_ns: int = LATE_AFTER_NS,
        realtime: RealtimeConfig | None = None,
    ) -> None:
        """``realtime``: how this relay's own reactor thread is timed (``testbed.net.realtime``;
        None: ``$LDT_REALTIME`` or normal scheduling); a given ``reactor`` keeps its own."""
        self.profile = profile
        self.seed = seed
        self.udp_pairs = list(udp)
        self.tcp_pairs = list(tcp)
        if not self.udp_pairs and not self.tcp_pairs:
            raise UserError("a link needs at least one relay: give --udp LISTEN=TARGET or --tcp LISTEN=TARGET")
        self.log_path = Path(log_path) if log_path else None
        self.pcap_path = Path(pcap_path) if pcap_path else None
        self.control_address = control
        #: a delivered packet sent more than this after its scheduled egress counts as late (timing_rows)
        self.late_after_ns = late_after_ns
        self._own_reactor = reactor is None
        self.reactor = reactor or Reactor(spin_us=spin_us, realtime=realtime)
        self.link: Link | None = None
        self.udp_relays: list[UdpRelay] = []
        self.tcp_relays: list[TcpRelay] = []
        self.packet_log = None
        self.pcap = None
        self._control: socket.socket | None = None
        self._started = False
        self._stopped = False

    def plan(self) -> RelayPlan:
        return RelayPlan(
            profile=self.profile.name,
            seed=self.seed,
            udp=tuple((format_address(a), format_address(b)) for a, b in self.udp_pairs),
            tcp=tuple((format_address(a), format_address(b)) for a, b in self.tcp_pairs),
            log_path=str(self.log_path) if self.log_path else None,
            pcap_path=str(self.pcap_path) if self.pcap_path else None,
            control=format_address(self.control_address) if self.control_address else None,
            range_m=self.profile.range_m,
            transparent={"down": self.profile.down.is_transparent, "up": self.profile.up.is_transparent},
            realtime=self.reactor.realtime.as_dict(),
        )

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> LinkRelay:
        if self._started:
            return self
        self._started = True
        try:
            if self.log_path is not None:
                from testbed.net.packet_log import PacketLog

                self.packet_log = PacketLog(self.log_path)
            if self.pcap_path is not None:
                from testbed.net.pcap import PcapWriter

                self.pcap = PcapWriter(self.pcap_path)
            self.link = Link(self.profile, seed=self.seed)
            for listen, target in self.udp_pairs:
                self.udp_relays.append(UdpRelay(self.reactor, self.link, listen, target, self.packet_log, self.pcap))
            for listen, target in self.tcp_pairs:
                self.tcp_relays.append(TcpRelay(self.reactor, self.link, listen, target, self.packet_log, self.pcap))
            if self.control_address is not None:
                self._control = bind_udp(self.control_address)
            self.reactor.run_sync(self._register)
            if self._own_reactor:
                self.reactor.start(name=f"ldt-link-{self.profile.name}")
        except BaseException:
            self.stop()
            raise
        return self

    def _register(self) -> None:
        for relay in (*self.udp_relays, *self.tcp_relays):
            relay.start()
        if self._control is not None:
            self.reactor.add_reader(self._control, self._on_control)
        if self.packet_log is not None:
            self.reactor.add_idle_hook(self.packet_log.maybe_flush)

    def stop(self, drain_s: float = 0.5) -> None:
        """Stop taking packets, let those in flight arrive (up to ``drain_s``), close
        relays, stop the reactor (if owned), then flush and close log and pcap."""
        if self._stopped:
            return
        self._stopped = True
        if self._started and self.reactor.error is None and drain_s > 0:
            try:
                self.reactor.run_sync(self._stop_ingress)
                deadline = time.monotonic() + drain_s
                while self.reactor.run_sync(self.reactor.pending_timers) and time.monotonic() < deadline:
                    time.sleep(0.005)
            except (TimeoutError, OSError):
                pass

        def unregister() -> None:
            for relay in (*self.udp_relays, *self.tcp_relays):
                relay.close()
            if self._control is not None:
                self.reactor.remove_reader(self._control)
                self._control.close()

        try:
            if self._own_reactor or self.reactor.error is not None:
                self.reactor.stop()
                unregister()
            else:
                self.reactor.run_sync(unregister)
        finally:
            if self._own_reactor:
                self.reactor.close()
            for sink in (self.packet_log, self.pcap):
                if sink is not None:
                    sink.close()

    @staticmethod
    def stop_all(relays: Iterable[LinkRelay], drain_s: float = 0.5) -> None:
        """Stop relays that share one reactor: all stop taking packets, the packets in flight of
        all of them arrive (one wait of up to ``drain_s``, not one per relay), then each closes."""
        relays = [r for r in relays if r._started and not r._stopped]
        live = [r for r in relays if r.reactor.error is None]
        try:
            for r in live:
                r.reactor.run_sync(r._stop_ingress)
            deadline = time.monotonic() + drain_s
            for reactor in {id(r.reactor): r.reactor for r in live}.values():
                while reactor.run_sync(reactor.pending_timers) and time.monotonic() < deadline:
                    time.sleep(0.005)
        except (TimeoutError, OSError):
            pass
        for r in relays:
            r.stop(drain_s=0.0)

    def timing_rows(self, link: str | None = None) -> list[dict[str, Any]]:
        """The emulator's timing error and faults of this link (rows of the run table ``link_timing``).

        Read from the packet log, so only once ``stop()`` has closed it, and
        only with a log (``log_path``): [] without one. ``link`` names the
        rows (default: the profile's name).
        """
        if not self._stopped:
            raise RuntimeError("timing_rows() reads the closed packet log: stop() the relay first")
        if self.log_path is None or self.link is None:
            return []
        from testbed.net.packet_log import read_packet_log
        from testbed.net.timing import timing_rows

        return timing_rows(read_packet_log(self.log_path), self.link.counters.kernel_drops_by_direction,
                           self.late_after_ns, link=self.profile.name if link is None else link,
                           release_paths=self.reactor.timing_info()["release_path"])

    def _stop_ingress(self) -> None:
        for relay in (*self.udp_relays, *self.tcp_relays):
            self.reactor.remove_reader(relay.sock)

    def __enter__(self) -> LinkRelay:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ addresses and state

    @property
    def udp_addresses(self) -> list[Address]:
        """Bound listen addresses (useful with port 0)."""
        return [r.address for r in self.udp_relays]

    @property
    def tcp_addresses(self) -> list[Address]:
        return [r.address for r in self.tcp_relays]

    @property
    def control_bound(self) -> Address | None:
        return self._control.getsockname()[:2] if self._control is not None else None

    def counters(self) -> dict:
        """Packets and bytes per direction and fate, read on the reactor thread, and how the reactor
        was timed (``timing``: the realtime mechanisms in effect or refused, late timers)."""
        assert self.link is not None, "start() the relay first"
        if self.reactor.error is not None:
            return {**self.link.counters.as_dict(), "timing": self.reactor.timing_info()}

        def read() -> dict:
            self.reactor.collect_released(settle=True)  # every send made so far counts, also one in flight
            return {**self.link.counters.as_dict(), "timing": self.reactor.timing_info()}

        return self.reactor.run_sync(read)

    # ------------------------------------------------------------------ control port

    def _on_control(self) -> None:
        assert self._control is not None
        answer_control_requests(self._control, self.apply_command)

    def apply_command(self, command: Any) -> dict:
        """Apply one control command to this relay's link (``apply_control``); a reply with counters
        counts every send made so far, as ``counters()`` does."""
        assert self.link is not None
        if isinstance(command, dict) and command.get("counters"):
            self.reactor.collect_released(settle=True)
        return apply_control(self.link, command)


def answer_control_requests(sock: socket.socket, apply: Callable[[Any], dict]) -> None:
    """Answer every request queued on a control port's (non-blocking) UDP socket: each datagram is one
    JSON command, ``apply`` gives the reply, and a bad command gets ``{"ok": false, "error": ...}``.
    One loop for every holder of a control port (the socket relays and the link shell)."""
    while True:
        try:
            data, address = sock.recvfrom(65536)
        except OSError:  # BlockingIOError: nothing more queued; anything else: the socket is gone
            return
        try:
            reply = apply(json.loads(data))
        except (ValueError, TypeError, UserError) as exc:
            reply = {"ok": False, "error": str(exc)}
        try:
            sock.sendto(json.dumps(reply).encode(), address)
        except OSError:
            pass


def apply_control(link: Link, command: Any) -> dict:
    """Apply one control command to ``link``: ``{"distance_m": 12.5}``, ``{"outage": true}``,
    ``{"profile": "wifi-5ghz"}``, ``{"counters": true}`` (keys combine); returns the reply.

    One function for every holder of a control port (the socket relays and the link shell), so
    that both speak the same protocol and refuse the same bad commands.
    """
    if not isinstance(command, dict):
        raise ValueError("a control command is a JSON object")
    allowed = {"distance_m", "outage", "profile", "counters"}
    unknown = set(command) - allowed
    if unknown:
        raise ValueError(f"unknown control key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    if "distance_m" in command:
        value = command["distance_m"]
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError("distance_m must be a number or null")
        link.set_distance(None if value is None else float(value))
    if "outage" in command:
        if not isinstance(command["outage"], bool):
            raise ValueError("outage must be true or false")
        link.set_outage(command["outage"])
    if "profile" in command:
        link.set_profile(load_profile(str(command["profile"])))
    reply: dict = {"ok": True, "up": link.is_up(), "profile": link.profile.name}
    if command.get("counters"):
        reply["counters"] = link.counters.as_dict()
    return reply
