"""The forwarder of a link shell: IP packets between two TUN devices, through the link model.

What the command in the namespace sends comes out of the inside TUN device: the
``up`` direction. What the parent namespace sends to the command comes out of
the outside one: ``down``. Each packet read gets its fate and egress time from
the same :class:`testbed.net.link.Link` the socket relays use (one model: the
IP packet is the datagram, its length the wire size, so MTU, loss, queue and
serialization apply to the real packet) and is written to the other device at
that time, by the same reactor the relays run on.

The packet log (``--log``) has one row per IP packet, in the relays' schema;
flows are labelled by the packet's own header ("tcp 100.64.0.2:40000>
100.64.0.1:5201", "icmp A>B"). The pcap (``--pcap``, ``LINKTYPE_RAW``) holds
the real IP packets, from one of two capture points:

- ``egress`` (the default, as the socket relays' pcap): what the link delivered,
  stamped when it left the link: the receivers' view;
- ``ingress``: everything the two ends sent, stamped when it entered the link,
  the packets the link then lost included: the senders' view, what tcpdump on
  the sending host shows. tshark marks kernel TCP's retransmissions as such
  only here: at egress the lost original is missing, so a resent segment fills
  a gap and tshark calls most of them out-of-order.

The control port speaks the socket relays' protocol (``testbed.net.runtime.apply_control``):
``{"distance_m": 12}``, ``{"outage": true}``, ``{"profile": "NAME"}``,
``{"counters": true}``.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

from testbed.net.egress import EgressQueue
from testbed.net.impairments import flip_bit
from testbed.net.link import Fate, Link
from testbed.net.pcap import PcapWriter
from testbed.net.profile import UDP_IPV4_OVERHEAD_BYTES, LinkProfile
from testbed.net.reactor import Reactor
from testbed.net.realtime import RealtimeConfig
from testbed.net.runtime import answer_control_requests, apply_control
from testbed.net.shell import gso
from testbed.net.sockets import Address

log = logging.getLogger(__name__)

UP, DOWN = 1, 0
#: packets read per readiness callback before timers get their turn.
READ_BATCH = 64
#: the largest packet a TUN device hands over without offloads (its MTU is at most this).
MAX_PACKET = 65535
DELIVERED = int(Fate.DELIVERED)
ERROR = int(Fate.ERROR)
_PROTOCOLS = {1: "icmp", 6: "tcp", 17: "udp"}
#: where the pcap captures: the link's egress (delivered packets) or its ingress (all sent packets)
CAPTURE_POINTS = ("egress", "ingress")


def flow_label(packet: bytes) -> str:
    """The packet log's flow label of an IP packet, from its own header."""
    if len(packet) < 20 or packet[0] >> 4 != 4:
        return "ip other"
    ihl = (packet[0] & 0x0F) * 4
    proto = packet[9]
    src = socket.inet_ntoa(packet[12:16])
    dst = socket.inet_ntoa(packet[16:20])
    name = _PROTOCOLS.get(proto, f"ip{proto}")
    first_fragment = struct.unpack_from("!H", packet, 6)[0] & 0x1FFF == 0
    if proto in (6, 17) and first_fragment and len(packet) >= ihl + 4:
        sport, dport = struct.unpack_from("!HH", packet, ihl)
        return f"{name} {src}:{sport}>{dst}:{dport}"
    return f"{name} {src}>{dst}"


def _flow_key(packet: bytes) -> bytes:
    ihl = (packet[0] & 0x0F) * 4 if packet else 0
    return packet[9:10] + packet[12:20] + packet[ihl:ihl + 4]


#: consecutive segments of a super-packet due within this much of the first leave in one write
#: (the TCP relay's rule); a segment due later starts a new write
GROUP_NS = 100_000


class TunForwarder(EgressQueue):
    """Both directions between an inside and an outside TUN fd; lives on a reactor thread. Admitted
    packets leave at their egress times through ``EgressQueue`` (items: egress, bytes, direction, ...,
    the segment sizes at 7: a run of segments counts as that many packets).

    ``vnet``: the fds were opened with ``IFF_VNET_HDR`` and TSO (``testbed.net.shell.gso``): every
    packet read or written starts with a ``virtio_net_hdr``, and TCP super-packets are admitted per
    segment and cut where their segments' fates part.
    """

    def __init__(self, reactor: Reactor, link: Link, inside_fd: int, outside_fd: int,
                 packet_log: Any = None, pcap: PcapWriter | None = None, capture: str = "egress",
                 vnet: bool = False) -> None:
        if capture not in CAPTURE_POINTS:
            raise ValueError(f"capture {capture!r}: allowed: {', '.join(CAPTURE_POINTS)}")
        self.reactor = reactor
        self.link = link
        self.packet_log = packet_log
        self.pcap = pcap
        self._pcap_in = pcap if capture == "ingress" else None
        self._pcap_out = pcap if capture == "egress" else None
        self.vnet = vnet
        self.off = gso.VNET_HDR_LEN if vnet else 0
        #: per direction, the fd packets come from and the fd they go to
        self.source = {UP: inside_fd, DOWN: outside_fd}
        self.sink = {UP: outside_fd, DOWN: inside_fd}
        super().__init__()
        self._flows: dict[bytes, int] = {}
        self._closed = False
        #: super-packets read, and those cut into more than one write
        self.super_packets = 0
        self.cut = 0

    def start(self) -> None:
        self.reactor.add_reader(self.source[UP], lambda: self._on_readable(UP))
        self.reactor.add_reader(self.source[DOWN], lambda: self._on_readable(DOWN))

    def stop_ingress(self) -> None:
        for fd in self.source.values():
            self.reactor.remove_reader(fd)

    def close(self) -> None:
        self._closed = True
        self.stop_ingress()

    # ------------------------------------------------------------------ ingress

    def _flow(self, packet: bytes) -> int:
        if self.packet_log is None:
            return -1
        key = _flow_key(packet)
        fid = self._flows.get(key)
        if fid is None:
            fid = self._flows[key] = self.packet_log.flow_id(flow_label(packet))
        return fid

    def _on_readable(self, direction: int) -> None:
        fd = self.source[direction]
        read = os.read
        now_ns = time.time_ns
        size = MAX_PACKET + self.off
        for _ in range(READ_BATCH):
            try:
                data = read(fd, size)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("link shell: read error on %s: %s", direction, exc)
                return
            t_ns = now_ns()
            if self.vnet and data[1] & 0x7F == gso.GSO_TCPV4:
                self._admit_super(direction, data, t_ns)
            else:
                self._admit(direction, data, t_ns)

    def _admit(self, direction: int, data: bytes, t_ns: int) -> None:
        """Ask the link model about one IP packet: the packet is the datagram, its length the wire size."""
        model = self.link.directions[direction]
        off = self.off
        packet = data[off:] if off else data
        size = len(packet)
        payload = max(size - UDP_IPV4_OVERHEAD_BYTES, 0)
        flow = self._flow(packet)
        if self._pcap_in is not None:
            self._pcap_in.packet(t_ns, packet)
        sizes = (size,)
        if model.transparent and size <= model.spec.mtu and model.state.is_up(t_ns):
            self._send((t_ns, data, direction, t_ns, 0, False, flow, sizes))
            return
        egress_ns = model.admit_fast(t_ns, payload)
        if egress_ns >= 0:
            self._schedule(direction, (egress_ns, data, direction, t_ns, 0, False, flow, sizes))
            return
        for fate, egress_ns, copy, bit in model.admit_datagram(t_ns, payload):
            if fate != DELIVERED:
                self._count(direction, fate, size, t_ns, flow, copy)
                continue
            # the model's bit counts from the end of a UDP/IPv4 header, as in a relay's datagram
            out = data if bit < 0 else flip_bit(data, off * 8 + bit + 8 * UDP_IPV4_OVERHEAD_BYTES)
            self._schedule(direction, (egress_ns, out, direction, t_ns, copy, bit >= 0, flow, sizes))

    def _admit_super(self, direction: int, data: bytes, t_ns: int) -> None:
        """A TCP super-packet: each MSS-sized segment admitted on its own; runs of consecutive segments
        that leave together are written together, the rest cut apart (``gso.SuperPacket.run``)."""
        _flags, gso_type, _hdr_len, gso_size, _cs, _co = gso.VNET_HDR.unpack_from(data)
        packet = data[gso.VNET_HDR_LEN:]
        sp = gso.SuperPacket(packet, gso_size, ecn=bool(gso_type & gso.GSO_ECN))
        sizes = sp.segment_wire_sizes()
        model = self.link.directions[direction]
        flow = self._flow(packet)
        self.super_packets += 1
        if self._pcap_in is not None:
            self._pcap_in.packet(t_ns, packet)
        if model.transparent and model.state.is_up(t_ns) and max(sizes) <= model.spec.mtu:
            self._send((t_ns, data, direction, t_ns, 0, False, flow, tuple(sizes)))
            return
        runs: list[list[int]] = []  # [first, last, egress, egress of first]
        due_ns = [0] * len(sizes)  # each segment's own scheduled egress, for the log

        def join(k: int, egress_ns: int) -> None:
            """Segment k leaves at egress_ns: with the run before it if it follows it within GROUP_NS."""
            due_ns[k] = egress_ns
            last = runs[-1] if runs else None
            if last is not None and last[1] == k - 1 and egress_ns - last[3] <= GROUP_NS and egress_ns >= last[2]:
                last[1], last[2] = k, egress_ns
            else:
                runs.append([k, k, egress_ns, egress_ns])

        burst = model.admit_burst(t_ns, sizes)  # all segments at once, where each has one fate
        if burst is not None:
            for k, (fate, egress_ns) in enumerate(zip(burst[0].tolist(), burst[1].tolist())):
                if fate != DELIVERED:
                    self._count(direction, fate, sizes[k], t_ns, flow)
                    continue
                join(k, egress_ns)
        for k, size in enumerate(sizes if burst is None else ()):
            payload = size - UDP_IPV4_OVERHEAD_BYTES
            egress_ns = model.admit_fast(t_ns, payload)
            fates = [(DELIVERED, egress_ns, 0, -1)] if egress_ns >= 0 else model.admit_datagram(t_ns, payload)
            for fate, egress_ns, copy, bit in fates:
                if fate != DELIVERED:
                    self._count(direction, fate, size, t_ns, flow, copy)
                    continue
                if copy or bit >= 0:  # a duplicate or a corrupted segment leaves on its own
                    one = sp.run(k, k)
                    if bit >= 0:
                        one = flip_bit(one, (gso.VNET_HDR_LEN + sp.header_len) * 8 + bit)
                    self._schedule(direction, (egress_ns, one, direction, t_ns, copy, bit >= 0, flow, (size,)))
                    continue
                join(k, egress_ns)
        if len(runs) > 1 or (runs and (runs[0][0] != 0 or runs[0][1] != sp.count - 1)):
            self.cut += 1
        for first, last, egress_ns, _ in runs:
            out = data if first == 0 and last == sp.count - 1 else sp.run(first, last)
            # the run leaves with its last segment; the log keeps each segment's own schedule, so that
            # the lateness the grouping adds (up to GROUP_NS) shows in link_timing
            self._schedule(direction, (egress_ns, out, direction, t_ns, 0, False, flow,
                                       tuple(sizes[first:last + 1]), tuple(due_ns[first:last + 1])))

    # ------------------------------------------------------------------ egress

    DIRECTION_AT = 2

    def _packets(self, item: tuple) -> int:
        return len(item[7])

    def _transmit(self, item: tuple, t_out: int) -> int:
        """Write ``item`` and log each segment it carries; the bytes (IP) it carried, or -1 on error."""
        t_sched, data, direction, t_in, copy, corrupted, flow, sizes = item[:8]
        try:
            os.write(self.sink[direction], data)
        except OSError as exc:
            log.debug("link shell: write error %s", exc)
            for size in sizes:
                self._count(direction, ERROR, size, t_in, flow, copy)
            return -1
        if self.packet_log is not None:
            record = self.packet_log.record
            if len(item) > 8:  # a run of segments, each with its own scheduled egress
                for size, due in zip(sizes, item[8]):
                    record(t_in, t_out, size, direction, DELIVERED, flow, copy, corrupted, due)
            else:
                for size in sizes:
                    record(t_in, t_out, size, direction, DELIVERED, flow, copy, corrupted, t_sched)
        if self._pcap_out is not None:
            self._pcap_out.packet(t_out, data[self.off:] if self.off else data)
        return sum(sizes)

    def _count(self, direction: int, fate: int, nbytes: int, t_in: int, flow: int, copy: int = 0) -> None:
        self.link.counters.add(direction, fate, nbytes)
        if self.packet_log is not None:
            self.packet_log.record(t_in, -1, nbytes, direction, fate, flow, copy, False)



class ShellLink:
    """The live link of a shell: model, forwarder, reactor thread, log, pcap and control port.

    ``start()`` in the namespace whose address the control port should have;
    ``stop()`` is safe to call twice and from a ``finally``.
    """

    def __init__(self, profile: LinkProfile, inside_fd: int, outside_fd: int, *, seed: int = 0,
                 log_path: str | Path | None = None, pcap_path: str | Path | None = None,
                 control: socket.socket | None = None, realtime: RealtimeConfig | None = None,
                 capture: str = "egress", vnet: bool = False, reactor: Reactor | None = None) -> None:
        """``control``: a bound UDP socket for the control port (bound by the caller, in the namespace
        whose address it should have); it is closed with the link. ``reactor``: a reactor shared with
        other links (``ldt run --isolation netns``: every link of the run on the links process's one
        reactor, as the socket relays are), which the caller starts and closes; None: one of its own.
        ``stop_all`` of the socket relays (``LinkRelay.stop_all``) stops a set of these too."""
        self.profile = profile
        self.seed = seed
        self.inside_fd = inside_fd
        self.outside_fd = outside_fd
        self.log_path = Path(log_path) if log_path else None
        self.pcap_path = Path(pcap_path) if pcap_path else None
        self.capture = capture
        self.vnet = vnet
        self._own_reactor = reactor is None
        self.reactor = Reactor(realtime=realtime) if reactor is None else reactor
        self.link: Link | None = None
        self.forwarder: TunForwarder | None = None
        self.packet_log = None
        self.pcap: PcapWriter | None = None
        self._control = control
        self._started = False
        self._stopped = False

    def start(self) -> ShellLink:
        if self._started:
            return self
        self._started = True
        try:
            if self.log_path is not None:
                from testbed.net.packet_log import PacketLog

                self.packet_log = PacketLog(self.log_path)
            if self.pcap_path is not None:
                self.pcap = PcapWriter(self.pcap_path)
            self.link = Link(self.profile, seed=self.seed)
            self.forwarder = TunForwarder(self.reactor, self.link, self.inside_fd, self.outside_fd,
                                          self.packet_log, self.pcap, self.capture, self.vnet)
            self.reactor.run_sync(self._register)
            if self._own_reactor:
                self.reactor.start(name=f"ldt-shell-{self.profile.name}")
        except BaseException:
            self.stop()
            raise
        return self

    def _register(self) -> None:
        assert self.forwarder is not None
        self.forwarder.start()
        if self._control is not None:
            self.reactor.add_reader(self._control, self._on_control)
        if self.packet_log is not None:
            self.reactor.add_idle_hook(self.packet_log.maybe_flush)
        if self.pcap is not None:
            self.reactor.add_idle_hook(lambda _now: self.pcap.flush())

    @property
    def control_bound(self) -> Address | None:
        return self._control.getsockname()[:2] if self._control is not None else None

    def _stop_ingress(self) -> None:
        """Take no more packets (on the reactor thread); those in flight still leave."""
        if self.forwarder is not None:
            self.forwarder.stop_ingress()

    def stop(self, drain_s: float = 0.2) -> None:
        """Stop reading, let packets in flight leave (up to ``drain_s``), stop the reactor (if its own),
        close sinks."""
        if self._stopped:
            return
        self._stopped = True
        fwd = self.forwarder
        if self._started and fwd is not None and self.reactor.error is None and drain_s > 0:
            try:
                self.reactor.run_sync(fwd.stop_ingress)
                deadline = time.monotonic() + drain_s
                while self.reactor.run_sync(fwd.pending) and time.monotonic() < deadline:
                    time.sleep(0.005)
            except (TimeoutError, OSError):
                pass
        try:
            if self._own_reactor:
                self.reactor.stop()
                if fwd is not None:
                    fwd.close()
            elif fwd is not None:  # a shared reactor goes on for the other links
                try:
                    self.reactor.run_sync(fwd.close)
                except (TimeoutError, OSError, RuntimeError):
                    fwd._closed = True
            if self._control is not None:
                self._control.close()
        finally:
            if self._own_reactor:
                self.reactor.close()
            for sink in (self.packet_log, self.pcap):
                if sink is not None:
                    sink.close()

    def counters(self) -> dict:
        """Packets and bytes per direction and fate (read on the reactor thread while it runs), and how
        the reactor was timed (``timing``), as ``LinkRelay.counters`` gives them."""
        assert self.link is not None
        if self.reactor.error is not None or self._stopped:
            return {**self.link.counters.as_dict(), "timing": self.reactor.timing_info()}
        return self.reactor.run_sync(lambda: {**self.link.counters.as_dict(), "timing": self.reactor.timing_info()})

    def timing_rows(self, link: str | None = None) -> list[dict[str, Any]]:
        """The emulator's own timing error and faults of this link (rows of ``link_timing``), from the
        closed packet log: [] without one. The packets are real, so a lost TCP segment entered the link
        (the kernel resends it as a new one), and the TUN queues' kernel drops are the ``ip`` row's."""
        if not self._stopped:
            raise RuntimeError("timing_rows() reads the closed packet log: stop() the link first")
        if self.log_path is None or self.link is None:
            return []
        from testbed.net.packet_log import read_packet_log
        from testbed.net.timing import timing_rows

        return timing_rows(read_packet_log(self.log_path), self.link.counters.kernel_drops_by_direction,
                           link=self.profile.name if link is None else link, model_retransmits=False,
                           kernel_drops_transport="ip")

    # ------------------------------------------------------------------ control port

    def _on_control(self) -> None:
        assert self._control is not None
        answer_control_requests(self._control, self.apply_command)

    def apply_command(self, command: Any) -> dict:
        """The socket relays' control protocol, applied to this shell's link (``apply_control``)."""
        assert self.link is not None
        return apply_control(self.link, command)
