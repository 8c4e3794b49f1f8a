"""UDP datagram relay: LISTEN -> link (up) -> TARGET, and replies back through the down direction.

Admitted datagrams leave at their egress times through ``EgressQueue``: on the reactor's
compiled release thread where it runs one (``release: compiled``, sent without the GIL), else on
reactor timers. Each client address gets its own upstream socket connected to the target, so the
target sees one peer per client and its replies find their way back. Arrival
times come from the kernel (SO_TIMESTAMPNS), so a datagram read late by the loop
still gets its delay from the moment it really arrived.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from typing import TYPE_CHECKING

from testbed.net.egress import EgressQueue
from testbed.net.fast import releaser_module
from testbed.net.impairments import flip_bit
from testbed.net.link import Fate, Link
from testbed.net.reactor import Reactor
from testbed.net.sockets import (
    ANCILLARY_BYTES,
    MAX_DATAGRAM,
    Address,
    bind_udp,
    enable_rx_stamps,
    format_address,
    grow_buffers,
    parse_ancillary,
)

if TYPE_CHECKING:
    from testbed.net.packet_log import PacketLog
    from testbed.net.pcap import PcapWriter

log = logging.getLogger(__name__)

UP, DOWN = 1, 0
#: datagrams read per readiness callback before timers get their turn.
READ_BATCH = 64
DELIVERED = int(Fate.DELIVERED)
ERROR = int(Fate.ERROR)


class _Client:
    __slots__ = ("address", "upstream", "flow", "kernel_drops")

    def __init__(self, address: Address, upstream: socket.socket, flow: int) -> None:
        self.address = address
        self.upstream = upstream
        self.flow = flow
        self.kernel_drops = 0


class UdpRelay(EgressQueue):
    """One LISTEN=TARGET pair of a link; lives on a reactor thread. Admitted datagrams leave at their
    egress times through ``EgressQueue`` (items: egress, socket, destination, payload, direction, ...)."""

    DIRECTION_AT = 4
    COMPILED_RELEASE = True

    def __init__(
        self,
        reactor: Reactor,
        link: Link,
        listen: Address,
        target: Address,
        packet_log: PacketLog | None = None,
        pcap: PcapWriter | None = None,
        max_clients: int = 256,
    ) -> None:
        self.reactor = reactor
        self.link = link
        self.target = target
        self.packet_log = packet_log
        self.pcap = pcap
        self.max_clients = max_clients
        self.sock = bind_udp(listen)
        self.address: Address = self.sock.getsockname()[:2]
        self.clients: dict[Address, _Client] = {}
        self._kernel_drops_listen = 0
        self._closed = False
        self._rejected_clients = 0
        self._packed: dict[Address, bytes] = {}  # a client's address as the release thread sends to it
        super().__init__()  # per direction, the datagrams waiting for their egress time (``_schedule``)

    def start(self) -> None:
        self.reactor.add_reader(self.sock, self._on_listen_readable)

    # ------------------------------------------------------------------ up: client -> target

    def _client(self, address: Address) -> _Client | None:
        client = self.clients.get(address)
        if client is not None:
            return client
        if len(self.clients) >= self.max_clients:
            self._rejected_clients += 1
            if self._rejected_clients == 1:
                log.warning("udp relay %s: more than %d clients; extra clients are refused",
                            self.address, self.max_clients)
            return None
        family = socket.AF_INET6 if ":" in self.target[0] else socket.AF_INET
        upstream = socket.socket(family, socket.SOCK_DGRAM)
        upstream.setblocking(False)
        grow_buffers(upstream)
        enable_rx_stamps(upstream)
        upstream.connect(self.target)
        flow = -1
        if self.packet_log is not None:
            flow = self.packet_log.flow_id(f"udp {format_address(address)}>{format_address(self.target)}")
        client = _Client(address, upstream, flow)
        self.clients[address] = client
        self.reactor.add_reader(upstream, lambda c=client: self._on_upstream_readable(c))
        return client

    def _read(self, sock: socket.socket, seen_drops: int, handle, direction: int) -> int:
        """Read up to READ_BATCH datagrams, handing each with its kernel arrival time to
        ``handle(data, t_ns, address)``; returns the socket's kernel drop counter.

        The socket's drops (SO_RXQ_OVFL: its receive buffer was full because this
        thread did not read in time) count against ``direction``, the direction
        the socket receives for: they are the emulator's fault, not the link's."""
        for _ in range(READ_BATCH):
            try:
                data, anc, _flags, address = sock.recvmsg(MAX_DATAGRAM + 1, ANCILLARY_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue  # ICMP port unreachable from an earlier send: the target is not up (yet)
            except OSError as exc:
                log.debug("udp relay %s: recv error %s", self.address, exc)
                break
            t_ns, drops = parse_ancillary(anc, time.time_ns())
            if drops > seen_drops:
                self.link.counters.add_kernel_drops(direction, drops - seen_drops)
                seen_drops = drops
            handle(data, t_ns, address)
        return seen_drops

    def _on_listen_readable(self) -> None:
        self._kernel_drops_listen = self._read(self.sock, self._kernel_drops_listen, self._from_client, UP)

    def _from_client(self, data: bytes, t_ns: int, address) -> None:
        client = self._client(address[:2])
        if client is None:
            self._count(UP, ERROR, len(data), t_ns, self._rejected_flow(), -1)
            return
        self._admit(UP, data, t_ns, client.upstream, None, client, address[:2], self.target)

    def _rejected_flow(self) -> int:
        return self.packet_log.flow_id("udp rejected clients") if self.packet_log is not None else -1

    # ------------------------------------------------------------------ down: target -> client

    def _on_upstream_readable(self, client: _Client) -> None:
        def from_target(data: bytes, t_ns: int, _address) -> None:
            self._admit(DOWN, data, t_ns, self.sock, client.address, client, self.target, client.address)

        client.kernel_drops = self._read(client.upstream, client.kernel_drops, from_target, DOWN)

    # ------------------------------------------------------------------ shared path

    def _admit(self, direction: int, data: bytes, t_ns: int, out_sock, dest, client: _Client, src, dst) -> None:
        model = self.link.directions[direction]
        if model.transparent and model.state.is_up(t_ns) and len(data) + 28 <= model.spec.mtu:
            self._send((t_ns, out_sock, dest, data, direction, t_ns, 0, False, client.flow, src, dst))
            return
        egress_ns = model.admit_fast(t_ns, len(data))
        if egress_ns >= 0:
            self._schedule(direction, (egress_ns, out_sock, dest, data, direction, t_ns, 0, False, client.flow,
                                       src, dst))
            return
        for fate, egress_ns, copy, bit in model.admit_datagram(t_ns, len(data)):
            if fate != DELIVERED:
                self._count(direction, fate, len(data), t_ns, client.flow, -1, copy)
                continue
            payload = data if bit < 0 else flip_bit(data, bit)
            self._schedule(direction, (egress_ns, out_sock, dest, payload, direction, t_ns, copy, bit >= 0,
                                       client.flow, src, dst))

    def _transmit(self, item: tuple, t_out: int) -> int:
        """Send ``item`` at ``t_out`` and log it, its actual send time beside the model's (``item[0]``);
        its size, or -1 after a failed send (counted as an error). The caller counts the delivery, so
        that ``_fire`` adds a batch at once."""
        t_sched, out_sock, dest, payload, direction, t_in, copy, corrupted, flow, src, dst = item
        try:
            if dest is None:
                out_sock.send(payload)
            else:
                out_sock.sendto(payload, dest)
        except OSError as exc:
            log.debug("udp relay %s: send error %s", self.address, exc)
            self._count(direction, ERROR, len(payload), t_in, flow, -1, copy)
            return -1
        self._log_sent(item, t_out)
        return len(payload)

    def _log_sent(self, item: tuple, t_out: int) -> None:
        t_sched, _sock, _dest, payload, direction, t_in, copy, corrupted, flow, src, dst = item
        if self.packet_log is not None:
            self.packet_log.record(t_in, t_out, len(payload), direction, DELIVERED, flow, copy, corrupted, t_sched)
        if self.pcap is not None:
            self.pcap.udp(t_out, src, dst, payload, self.link.directions[direction].spec.mtu)

    def _release_args(self, item: tuple) -> tuple[int, bytes | None, bytes]:
        dest = item[2]
        packed = None
        if dest is not None:
            packed = self._packed.get(dest)
            if packed is None:
                packed = self._packed[dest] = releaser_module().pack_address(dest[0], dest[1])
        return item[1].fileno(), packed, item[3]

    def _released(self, item: tuple, t_out: int, result: int) -> None:
        """The release thread sent ``item`` at ``t_out`` (``result``: bytes, or -errno): log and count it
        as ``_transmit`` does."""
        direction = item[4]
        if result < 0:
            log.debug("udp relay %s: send error %s", self.address, os.strerror(-result))
            self._count(direction, ERROR, len(item[3]), item[5], item[8], -1, item[6])
            return
        self._log_sent(item, t_out)
        self.link.counters.add(direction, DELIVERED, result, 1)

    def _count(self, direction: int, fate: int, nbytes: int, t_in: int, flow: int, t_out: int, copy: int = 0) -> None:
        self.link.counters.add(direction, fate, nbytes)
        if self.packet_log is not None:
            self.packet_log.record(t_in, t_out, nbytes, direction, fate, flow, copy, False)

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Unregister and close every socket; safe to call twice."""
        if self._closed:
            return
        for item, t_out, result in self.reactor.release_cancel(self):  # before the sockets close (their
            self._released(item, t_out, result)  # numbers may be reused); what it sent is logged
        self._closed = True
        for sock in [self.sock] + [c.upstream for c in self.clients.values()]:
            try:
                self.reactor.remove_reader(sock)
            except (ValueError, OSError):
                pass
            sock.close()
        self.clients.clear()
