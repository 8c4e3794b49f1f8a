"""TCP stream relay: every accepted connection is spliced to TARGET through the link.

The relay terminates TCP on both sides (like toxiproxy and Mahimahi's shells
seen from the application), so the emulated link acts on the byte stream: each
chunk read is cut into MSS-sized segments (MTU - 40), each segment is scheduled
by the link model (serialization at the rate or trace, delay, jitter) and
written to the other side at its egress time, in order.

A chunk enters the link model at the kernel's arrival stamp of its newest
segment (``SO_TIMESTAMPNS`` on the read), not when the relay's thread got to
read it, so a relay that waited for a core does not let the link's
opportunities pass with the bytes already there (docs/links.md, TCP, gives
the transfer times with either admission and the command that measures them).
Admissions never go back in time, and bytes that waited while the pipe was
paused (queue full, link down) enter when it resumes.

What loss means here: the kernel's TCP on either side never sees a loss, so the
model plays the sender's recovery instead. A lost segment is retransmitted one
retransmission delay later (``tcp.retransmit_ms``, by default one RTT of the
base delays, as fast retransmit recovers) and may be lost again; it pays its
serialization once per transmission, and every later byte waits behind it
(head-of-line blocking). Bytes are never lost, duplicated or corrupted on a TCP
stream: the real stack would have repaired them.

A link that is down (outage, out of range) stalls the stream at once: the
relay stops reading, and the bytes it had already scheduled but not written
wait too (``DirectionModel.hold``: the serializer takes back the capacity it
had promised them). When the link is back they cross it again from that moment,
at the rate or trace of then, each keeping its first arrival as its ingress
time, so the packet log shows what the outage cost. The relay reads ahead up
to ``max(queue_bytes, CHUNK_BYTES)`` and stops reading while that much waits
in the emulated link (backpressure).

Where the reactor runs the compiled release thread for TCP too (``release: compiled-tcp``), a chunk
that is one segment at a fixed delay (``DirectionModel.admit_segment_fast``: small
records) is handed to it and written at its egress time without the GIL. Order
holds: the thread writes a stream's records in egress order, stops writing to it
after a short write (the peer's window is full), and the pipe then takes back
what the thread still held, writes the rest itself once the socket is writable,
and hands records over again only when the thread holds none of its bytes. A link
that goes down is seen within one collection (``Reactor.RELEASE_DRAIN_NS``): what
the thread still holds then is taken back and held like the rest.

With ``release: compiled-reader`` the reactor's native reader thread reads the sockets too
(``Reactor.read_with``): it reads as soon as the kernel has bytes and stamps each read (the
kernel's ``SO_TIMESTAMPNS`` of its newest segment, else its clock right after the read), and the
pipe gets the read later, when the reactor drains the thread (``_read_item``). The admission is the
same as on the Python path, from that stamp. A pipe that pauses (backpressure, link down) stops the
thread reading its socket; reads it made before the pause wait in ``unread`` and enter the link when
the pipe resumes, as bytes left in the kernel would.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import time
from bisect import bisect_right
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from testbed.net.fast import releaser_module
from testbed.net.link import DirectionModel, Fate, Link
from testbed.net.profile import TCP_IPV4_OVERHEAD_BYTES
from testbed.net.reactor import Reactor
from testbed.net.sockets import (
    ANCILLARY_BYTES,
    Address,
    enable_rx_stamps,
    format_address,
    grow_buffers,
    listen_tcp,
    parse_ancillary,
)

if TYPE_CHECKING:
    from testbed.net.packet_log import PacketLog
    from testbed.net.pcap import PcapWriter

log = logging.getLogger(__name__)

UP, DOWN = 1, 0
CHUNK_BYTES = 256 * 1024
#: segments due within this window are written together (fewer wake-ups at Gbps rates).
COALESCE_NS = 100_000
#: how often a stalled stream (link down) checks whether the link is back.
STALL_RECHECK_NS = 5_000_000
UNSHAPED_WATERMARK_BYTES = 4 * 1024 * 1024
#: a chunk of up to this many segments goes to the compiled release thread one segment an entry (a
#: few records read at once); a larger one (a bulk transfer) stays on this thread's timers
SPLIT_SEGMENTS = 8
#: a block of more segments than this, or one with others queued behind it, is a bulk transfer: its
#: flush timers are not spun for
#: (``Reactor.call_at(spin=False)``). Its writes are ``COALESCE_NS`` apart at Gbps rates, so the
#: reactor's spin lead (150 us in ``rt``) covered the whole gap: under SCHED_FIFO it spun its 30 %
#: budget through every download and took that core's time from the download's own endpoints
#: (docs/nodes.md, "Where the download's excess over its window goes"). A one-segment record at a
#: fixed delay (the link bench's TCP segment rows, however many wait) and a lone small read are still
#: spun for.
BULK_SEGMENTS = SPLIT_SEGMENTS
#: how soon a block that waits for the release thread to finish this pipe's records looks again
RELEASED_RECHECK_NS = 50_000
DELIVERED = int(Fate.DELIVERED)
LOST = int(Fate.LOST)
_release = releaser_module()
#: a record the release thread did not write (an earlier write to its socket fell short)
SKIPPED = _release.SKIPPED if _release is not None else None


class _Block:
    """A chunk read from the source, with its segments' schedule."""

    __slots__ = ("data", "t_in", "egress", "end", "sizes", "done_segments", "sent")

    def __init__(self, data: bytes, t_in: int, egress: np.ndarray, end: np.ndarray, sizes: np.ndarray | None) -> None:
        self.data = data
        self.t_in = t_in
        self.egress = egress
        self.end = end
        self.sizes = sizes
        self.done_segments = 0
        self.sent = 0


class _Pipe:
    """One direction of one connection."""

    def __init__(self, conn: _Connection, direction: int, src: socket.socket, dst: socket.socket) -> None:
        self.conn = conn
        self.direction = direction
        self.src = src
        self.dst = dst
        self.pending: deque[_Block] = deque()
        self.pending_bytes = 0
        self.reading = False
        self.eof = False
        self.shut = False
        self.waiting_write = False
        self.timer_at = -1
        self.admitted_ns = 0  # the latest admission time: admissions never go back in time
        self.held = False  # the link went down with bytes of this pipe scheduled and not written
        self.released: deque[_Block] = deque()  # handed to the compiled release thread, in order
        self.release_gen = 0  # bumped when those are taken back: their late reports are stale
        self.watched = False
        #: the compiled reader's reads that came while this pipe was paused, in order (stamp, data, err)
        self.unread: deque[tuple[int, bytes, int]] = deque()
        self.read_token: int | None = None  # this pipe's token with the compiled reader (Reactor.read_with)

    @property
    def model(self) -> DirectionModel:
        return self.conn.relay.link.directions[self.direction]

    def watermark(self) -> int:
        rate = self.model.spec.rate
        return max(rate.queue_bytes, CHUNK_BYTES) if rate is not None else UNSHAPED_WATERMARK_BYTES

    def resume(self, _arg=None) -> None:
        if self.eof or self.reading or self.conn.closed:
            return
        # bytes that waited in the kernel while this pipe was paused (queue full, link down) enter
        # the link now, not when they arrived
        self.admitted_ns = max(self.admitted_ns, time.time_ns())
        self.reading = True
        reactor = self.conn.relay.reactor
        if reactor.tcp_reader is None:
            reactor.add_reader(self.src, self.on_readable)
            return
        while self.unread and self.reading:  # what the reader thread read before the pause, first
            self._take(*self.unread.popleft())
        if self.reading and not self.conn.closed:
            reactor.read_with(self.src, self)

    def pause(self) -> None:
        if self.reading:
            self.reading = False
            reactor = self.conn.relay.reactor
            if reactor.tcp_reader is None:
                reactor.remove_reader(self.src)
            else:
                reactor.read_stop(self.src)

    def _read_item(self, stamp_ns: int, data: bytes, err: int) -> None:
        """A read of the compiled reader thread (``Reactor.read_with``): data at ``stamp_ns``, b"" at
        EOF, ``err`` -errno of a failed read. Kept in order behind the reads of a pause."""
        if self.conn.closed:
            return
        if not self.reading or self.unread:
            self.unread.append((stamp_ns, data, err))
            return
        self._take(stamp_ns, data, err)

    def _take(self, stamp_ns: int, data: bytes, err: int) -> None:
        """One read of the reader thread enters the link, as ``on_readable`` does with its own read."""
        if err:
            self.conn.abort(f"recv: {os.strerror(-err)}")
            return
        if not data:
            self._end_of_stream()
            return
        now = time.time_ns()
        if not self.model.state.is_up(now):
            # the link is down: the bytes wait, as they would have in the kernel, and enter when it is back
            self.unread.appendleft((stamp_ns, data, err))
            self._stall(now)
            return
        self._enter(data, stamp_ns, now)

    def _stall(self, now_ns: int) -> None:
        """The link is down: stop reading and look again in ``STALL_RECHECK_NS``."""
        self.pause()
        relay = self.conn.relay
        relay.stalls += 1
        relay.reactor.call_at(now_ns + STALL_RECHECK_NS, self.resume, spin=False)

    def _end_of_stream(self) -> None:
        self.eof = True
        self.pause()
        self._maybe_shutdown()

    def on_readable(self) -> None:
        t_ns = time.time_ns()
        if not self.model.state.is_up(t_ns):
            self._stall(t_ns)
            return
        try:
            data, anc, _flags, _addr = self.src.recvmsg(CHUNK_BYTES, ANCILLARY_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self.conn.abort(f"recv: {exc}")
            return
        if not data:
            self._end_of_stream()
            return
        # admitted when the kernel had the last of these bytes (SO_TIMESTAMPNS: the newest segment
        # read), not when this thread got round to reading them: a relay thread that waited for a
        # core would otherwise let the link's opportunities pass with the bytes already there
        now = time.time_ns()
        arrived, _ = parse_ancillary(anc, now)
        self._enter(data, arrived, now)

    def _enter(self, data: bytes, arrived: int, now: int) -> None:
        """Admit a read that the kernel had complete at ``arrived``; never back in time, never later than now."""
        t_ns = min(now, max(arrived, self.admitted_ns))
        self.admitted_ns = t_ns
        self.pending.append(self._admit(data, t_ns, t_ns))
        self.pending_bytes += len(data)
        if self.pending_bytes >= self.watermark():
            self.pause()
        if len(self.pending) == 1 and self.timer_at < 0:
            self.flush()

    def _admit(self, data: bytes, t_in: int, t_ns: int) -> _Block:
        """Schedule ``data`` through the link from ``t_ns``; ``t_in`` is when the relay first had it."""
        model = self.model
        egress = model.admit_segment_fast(t_ns, len(data))
        if egress >= 0:
            # one segment at a fixed delay: plain tuples, no arrays (see _delivered)
            n = len(data)
            return _Block(data, t_in, (egress,), (n,), (n,))
        if model.transparent:
            # one due-now entry for the whole chunk; segments are counted at the MSS when delivered
            return _Block(data, t_in, np.full(1, t_ns, dtype=np.int64), np.array([len(data)], dtype=np.int64), None)
        adm = model.admit_stream(t_ns, len(data))
        if int(adm.retransmissions.sum()):
            self._record_losses(adm, t_ns)
        return _Block(data, t_in, adm.egress_ns, adm.end_offset, adm.payload_bytes)

    def _hold(self, t_ns: int) -> None:
        """The link is down with bytes of ours not written: keep them, look again in a while."""
        if not self.held:
            self.held = True
            self.model.hold(t_ns)
            self.conn.relay.stalls += 1
        self.timer_at = t_ns + STALL_RECHECK_NS
        self.conn.relay.reactor.call_at(self.timer_at, self.flush, self.timer_at, spin=False)

    def _readmit(self, t_ns: int) -> None:
        """The link is back: what it held crosses it again from now, in order."""
        self.held = False
        self.model.release()
        self.admitted_ns = max(self.admitted_ns, t_ns)
        held = list(self.pending)
        self.pending.clear()
        for block in held:
            if block.sent:
                # a segment cut short by a full socket is delivered as far as it was written
                if block.sizes is not None:  # (a transparent block counts every byte written)
                    counted = int(block.end[block.done_segments - 1]) if block.done_segments else 0
                    if block.sent > counted:
                        self.conn.relay.link.counters.add(self.direction, DELIVERED, block.sent - counted)
                self.pending_bytes -= block.sent
                data = block.data[block.sent :]
            else:
                data = block.data
            self.pending.append(self._admit(data, block.t_in, t_ns))

    def _record_losses(self, adm, t_ns: int) -> None:
        relay = self.conn.relay
        idx = np.flatnonzero(adm.retransmissions)
        counts = adm.retransmissions[idx]
        sizes = np.repeat(adm.payload_bytes[idx], counts)
        relay.link.counters.add(self.direction, LOST, int(sizes.sum()), packets=int(counts.sum()))
        if relay.packet_log is not None:
            n = len(sizes)
            relay.packet_log.record_many(
                np.full(n, t_ns, dtype=np.int64), np.full(n, -1, dtype=np.int64), sizes, self.direction, LOST,
                self.conn.flow,
            )

    def flush(self, deadline: int | None = None) -> None:
        """Write every byte whose egress time has come; arm a timer for the next."""
        if deadline is not None and deadline != self.timer_at:
            return  # a timer superseded by a later flush
        if self.conn.closed or self.waiting_write:
            return
        self.timer_at = -1
        relay = self.conn.relay
        while self.pending:
            now = time.time_ns()
            if not self.model.state.is_up(now):
                self._take_back()
                self._hold(now)
                return
            if self.held:
                self._readmit(now)
            block = self.pending[0]
            compiled = relay.reactor.releaser is not None and relay.reactor.release_tcp
            if compiled and not block.sent and type(block.egress) is not tuple and block.sizes is not None \
                    and len(block.egress) <= SPLIT_SEGMENTS:
                # a few records read at once: each segment on its own to the release thread, at its time
                self.pending.popleft()
                self.pending.extendleft(reversed(self._split(block)))
                continue
            if type(block.egress) is tuple and not block.sent and compiled:
                # one segment at a fixed delay: the release thread writes it at its time, without the GIL
                self.pending.popleft()
                self.released.append(block)
                relay.reactor.release_at(block.egress[0], self.dst.fileno(), None, block.data, self,
                                         (self.release_gen, block), True)
                if not self.watched:
                    self.watched = True
                    relay.reactor.watch_release(self._watch)
                continue
            if self.released:
                # this thread writes only once the release thread holds none of ours (order): look again
                # at this block's time, collecting the thread's sends first, not one collection later
                due = max(int(block.egress[0]) if not block.sent else now, now + RELEASED_RECHECK_NS)
                if self.timer_at < 0 or self.timer_at > due:
                    self.timer_at = due
                    relay.reactor.call_at(due, self._recheck_released, due)
                return
            if type(block.egress) is tuple:
                k = bisect_right(block.egress, now + COALESCE_NS)
            else:
                k = int(np.searchsorted(block.egress, now + COALESCE_NS, side="right"))
            target = int(block.end[k - 1]) if k > 0 else 0
            if target > block.sent:
                try:
                    n = self.dst.send(memoryview(block.data)[block.sent : target])
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    self.conn.abort(f"send: {exc}")
                    return
                block.sent += n
                self._delivered(block, time.time_ns())
                if block.sent < target:
                    self.waiting_write = True
                    relay.reactor.add_writer(self.dst, self.on_writable)
                    return
            if block.sent == len(block.data):
                self.pending.popleft()
                self.pending_bytes -= len(block.data)
                if not self.reading and not self.eof and self.pending_bytes < self.watermark() // 2:
                    self.resume()
                continue
            self.timer_at = int(block.egress[k])
            # a bulk transfer (a big block, or blocks queued behind this one) is not spun for; a
            # one-segment record at a fixed delay always is (the link bench's TCP segment rows)
            spin = type(block.egress) is tuple or (len(block.egress) <= BULK_SEGMENTS and len(self.pending) == 1)
            relay.reactor.call_at(self.timer_at, self.flush, self.timer_at, spin=spin)
            return
        self._maybe_shutdown()

    # ------------------------------------------------------------------ compiled release

    @staticmethod
    def _split(block: _Block) -> list[_Block]:
        """``block`` (not written yet) as one-segment blocks, each with its own scheduled egress."""
        out = []
        for off, end, size, egress in zip((block.end - block.sizes).tolist(), block.end.tolist(),
                                          block.sizes.tolist(), block.egress.tolist()):
            out.append(_Block(block.data[off:end], block.t_in, (egress,), (size,), (size,)))
        return out

    def _recheck_released(self, deadline: int) -> None:
        if deadline != self.timer_at:
            return  # superseded
        self.timer_at = -1
        self.conn.relay.reactor.collect_released()  # may already flush us (_released)
        if self.timer_at < 0 and not self.conn.closed:
            self.flush()

    def _released(self, item: tuple, t_out: int, result: int) -> None:
        """The release thread wrote a record handed to it (``result``: bytes, -errno or SKIPPED)."""
        gen, block = item
        if gen != self.release_gen:
            return  # taken back before this report came
        if result == len(block.data):
            self._written(block, t_out, result)
            if not self.conn.closed and not self.released:
                if self.pending:
                    self.flush()
                else:
                    self._maybe_shutdown()
            return
        if self.conn.closed:
            return
        if result < 0 and result not in (SKIPPED, -errno.EAGAIN, -errno.EWOULDBLOCK):
            self.conn.abort(f"send: {os.strerror(-result)}")
            return
        if result > 0:  # short: the rest is this thread's, once the socket can take it
            block.sent = result
            self._delivered(block, t_out)
        self._take_back()
        if result == SKIPPED:
            self.flush()
        else:
            self.waiting_write = True
            self.conn.relay.reactor.add_writer(self.dst, self.on_writable)

    def _written(self, block: _Block, t_out: int, n: int) -> None:
        if self.released and self.released[0] is block:
            self.released.popleft()
        else:
            self.released.remove(block)
        block.sent = n
        self._delivered(block, t_out)
        self.pending_bytes -= n
        if not self.conn.closed and not self.reading and not self.eof and self.pending_bytes < self.watermark() // 2:
            self.resume()

    def _take_back(self) -> None:
        """What the release thread still holds of this pipe comes back to the front of ``pending``, in
        order (what it wrote meanwhile is accounted first); it writes nothing more to this socket."""
        if not self.released:
            return
        reactor = self.conn.relay.reactor
        for (gen, block), t_out, result in reactor.release_cancel(self):
            if gen != self.release_gen:
                continue
            if result == len(block.data):
                self._written(block, t_out, result)
            elif result > 0:
                block.sent = result
                self._delivered(block, t_out)
        self.release_gen += 1
        self.pending.extendleft(reversed(self.released))
        self.released.clear()
        if reactor.releaser is not None and self.dst.fileno() >= 0:
            reactor.releaser.unblock(self.dst.fileno())

    def _watch(self) -> bool:
        """After each collection: a link gone down takes back what the release thread holds of ours."""
        if self.conn.closed or not self.released:
            self.watched = False
            return False
        now = time.time_ns()
        if not self.model.state.is_up(now):
            self._take_back()
            self._hold(now)
            self.watched = False
            return False
        return True

    def on_writable(self) -> None:
        self.waiting_write = False
        self.conn.relay.reactor.remove_writer(self.dst)
        self.flush()

    def _delivered(self, block: _Block, t_out: int) -> None:
        """Account the segments whose last byte has now been written."""
        relay = self.conn.relay
        mss = self.model.spec.mtu - TCP_IPV4_OVERHEAD_BYTES
        if block.sizes is None:  # transparent: cut what was written at the MSS
            start = block.done_segments
            sent = block.sent
            if sent <= start:
                return
            offsets = np.arange(start, sent, mss, dtype=np.int64)
            sizes = np.minimum(offsets + mss, sent) - offsets
            block.done_segments = sent
            scheduled = np.full(len(sizes), block.egress[0], dtype=np.int64)  # the whole chunk was due at once
        elif type(block.sizes) is tuple:  # one segment (DirectionModel.admit_segment_fast)
            size = block.sizes[0]
            if block.done_segments or block.sent < size:
                return
            block.done_segments = 1
            relay.link.counters.add(self.direction, DELIVERED, size)
            if relay.packet_log is not None:
                relay.packet_log.record(block.t_in, t_out, size, self.direction, DELIVERED, self.conn.flow, 0, False,
                                        block.egress[0])
            if relay.pcap is not None:
                relay.pcap.tcp_data(self.conn.id, "up" if self.direction == UP else "down", t_out,
                                    memoryview(block.data)[:size])
            return
        else:
            first = block.done_segments
            last = int(np.searchsorted(block.end, block.sent, side="right"))
            if last <= first:
                return
            sizes = block.sizes[first:last]
            offsets = block.end[first:last] - sizes
            scheduled = block.egress[first:last]
            block.done_segments = last
        count = len(sizes)
        relay.link.counters.add(self.direction, DELIVERED, int(sizes.sum()), packets=count)
        if relay.packet_log is not None:
            relay.packet_log.record_many(
                np.full(count, block.t_in, dtype=np.int64), np.full(count, t_out, dtype=np.int64), sizes,
                self.direction, DELIVERED, self.conn.flow, scheduled,
            )
        if relay.pcap is not None:
            view = memoryview(block.data)
            direction = "up" if self.direction == UP else "down"
            for off, size in zip(offsets.tolist(), sizes.tolist()):
                relay.pcap.tcp_data(self.conn.id, direction, t_out, view[off : off + size])

    def _maybe_shutdown(self) -> None:
        if self.eof and not self.pending and not self.released and not self.shut:
            self.shut = True
            try:
                self.dst.shutdown(socket.SHUT_WR)
            except OSError:
                pass
            self.conn.maybe_close()


class _Connection:
    def __init__(self, relay: TcpRelay, conn_id: int, client: socket.socket, address: Address) -> None:
        self.relay = relay
        self.id = conn_id
        self.client = client
        self.address = address
        self.closed = False
        family = socket.AF_INET6 if ":" in relay.target[0] else socket.AF_INET
        self.upstream = socket.socket(family, socket.SOCK_STREAM)
        for s in (client, self.upstream):
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            enable_rx_stamps(s)
            grow_buffers(s, 4 * 1024 * 1024)
        self.flow = -1
        if relay.packet_log is not None:
            self.flow = relay.packet_log.flow_id(f"tcp {format_address(address)}>{format_address(relay.target)}")
        self.up = _Pipe(self, UP, client, self.upstream)
        self.down = _Pipe(self, DOWN, self.upstream, client)
        #: the pcap has this connection's handshake: only then does close() write its FIN/ACKs (a
        #: refused connect has none, and closing it in the pcap would stop the reactor)
        self.in_pcap = False

    def connect(self) -> None:
        err = self.upstream.connect_ex(self.relay.target)
        if err in (0, errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
            self.relay.reactor.add_writer(self.upstream, self._on_connected)
        else:
            self.abort(f"connect to {format_address(self.relay.target)}: {errno.errorcode.get(err, err)}")

    def _on_connected(self) -> None:
        self.relay.reactor.remove_writer(self.upstream)
        err = self.upstream.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self.abort(f"connect to {format_address(self.relay.target)}: {errno.errorcode.get(err, err)}")
            return
        if self.relay.pcap is not None:
            self.relay.pcap.tcp_open(self.id, self.address, self.relay.target, time.time_ns())
            self.in_pcap = True
        self.up.resume()
        self.down.resume()

    def maybe_close(self) -> None:
        if self.up.shut and self.down.shut:
            self.close()

    def abort(self, why: str) -> None:
        log.debug("tcp relay %s conn %d: %s", self.relay.address, self.id, why)
        for pipe in (self.up, self.down):
            if pipe.pending_bytes:
                self.relay.link.counters.add(pipe.direction, int(Fate.ERROR), pipe.pending_bytes)
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        reactor = self.relay.reactor
        for pipe in (self.up, self.down):
            pipe._take_back()  # before the sockets close: the release thread writes nothing more to them
            if pipe.read_token is not None:  # and the reader thread reads nothing more from them
                reactor.read_forget(pipe.src, pipe)
        self.closed = True
        for s in (self.client, self.upstream):
            reactor.remove_reader(s)
            reactor.remove_writer(s)
            s.close()
        if self.in_pcap:
            self.relay.pcap.tcp_close(self.id, time.time_ns())
        self.relay.connections.pop(self.id, None)


class TcpRelay:
    """Accepts connections on LISTEN and splices each to TARGET through the link."""

    def __init__(
        self,
        reactor: Reactor,
        link: Link,
        listen: Address,
        target: Address,
        packet_log: PacketLog | None = None,
        pcap: PcapWriter | None = None,
        max_connections: int = 256,
    ) -> None:
        self.reactor = reactor
        self.link = link
        self.target = target
        self.packet_log = packet_log
        self.pcap = pcap
        self.max_connections = max_connections
        self.sock = listen_tcp(listen)
        self.address: Address = self.sock.getsockname()[:2]
        self.connections: dict[int, _Connection] = {}
        self._next_id = 0
        self.stalls = 0
        self.refused = 0
        self._closed = False

    def start(self) -> None:
        self.reactor.add_reader(self.sock, self._on_accept)

    def _on_accept(self) -> None:
        for _ in range(16):
            try:
                client, address = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.warning("tcp relay %s: accept failed: %s", self.address, exc)
                return
            if len(self.connections) >= self.max_connections:
                self.refused += 1
                client.close()
                continue
            conn = _Connection(self, self._next_id, client, address[:2])
            self._next_id += 1
            self.connections[conn.id] = conn
            conn.connect()

    def close(self) -> None:
        """Close the listener and every connection; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.reactor.remove_reader(self.sock)
        self.sock.close()
        for conn in list(self.connections.values()):
            conn.close()
