"""Release of admitted packets at their egress times: one scheme for the UDP relay and the link shell.

The model never lets a direction's egress go back in time except for a reordered packet, so each
direction keeps a FIFO in egress order with one reactor timer for its head: a burst due together
costs one timer and one callback, not one each. A packet due before the FIFO's tail (a reordered
one) gets a timer of its own. Never early: a packet leaves only once the clock has reached its
time. The reactor counts the head's lateness; the rest of a late batch is counted here, by the
same rule (later than the spin lead).

A holder that sets ``COMPILED_RELEASE`` hands its items to the reactor's compiled release thread
instead, where the reactor runs one (``Reactor.releaser``, ``release: compiled``): that thread
sends each at its egress time without the GIL, and the reactor hands the actual send time back
(``_released``). The order and never-early rules are the thread's (one heap by egress time).
"""

from __future__ import annotations

import time
from collections import deque

from testbed.net.link import Fate, Link
from testbed.net.reactor import Reactor

DELIVERED = int(Fate.DELIVERED)


class EgressQueue:
    """Per direction, the items waiting for their egress time (``item[0]``, ns since the epoch).

    A holder sets ``reactor``, ``link`` and ``_closed`` and gives ``_transmit(item, t_out)``: send the
    item now and log it, returning the bytes it carried or -1 after a failed send (counted by the
    holder as an error). ``DIRECTION_AT``: the item's index of its direction; ``_packets(item)``:
    the packets it stands for in the link's counters (one; a link shell's run of segments: each)."""

    reactor: Reactor
    link: Link
    _closed: bool
    DIRECTION_AT: int
    #: hand items to the reactor's compiled release thread where it runs one; the holder then gives
    #: ``_release_args(item) -> (fd, packed address or None, payload)`` and ``_released(item, t_out, result)``
    COMPILED_RELEASE = False

    def __init__(self) -> None:
        self._due: tuple[deque[tuple], deque[tuple]] = (deque(), deque())

    def _transmit(self, item: tuple, t_out: int) -> int:
        raise NotImplementedError

    def _packets(self, item: tuple) -> int:
        return 1

    def _release_args(self, item: tuple) -> tuple[int, bytes | None, bytes]:
        raise NotImplementedError

    def _released(self, item: tuple, t_out: int, result: int) -> None:
        raise NotImplementedError

    def _schedule(self, direction: int, item: tuple) -> None:
        """Queue ``item`` for its egress time (see the module doc)."""
        reactor = self.reactor
        if self.COMPILED_RELEASE and reactor.releaser is not None:
            fd, address, payload = self._release_args(item)
            reactor.release_at(item[0], fd, address, payload, self, item)
            return
        due = self._due[direction]
        if due:
            if item[0] >= due[-1][0]:
                due.append(item)
            else:
                self.reactor.call_at(item[0], self._send, item)
            return
        due.append(item)
        self.reactor.call_at(item[0], self._fire, direction)

    def _fire(self, direction: int) -> None:
        """Send every queued item of ``direction`` whose egress time has come; re-arm for the next."""
        if self._closed:
            return
        due = self._due[direction]
        now_ns = time.time_ns
        now = now_ns()
        late_ns = self.reactor.spin_ns
        packets = self._packets
        sent = nbytes = late = 0
        first = True
        try:
            while due:
                item = due[0]
                t_sched = item[0]
                if t_sched > now:
                    now = now_ns()
                    if t_sched > now:
                        break
                due.popleft()
                t_out = now_ns()
                n = self._transmit(item, t_out)
                if n < 0:
                    continue
                if not first and t_out - t_sched > late_ns:
                    late += 1
                first = False
                sent += packets(item)
                nbytes += n
        finally:
            if sent:
                self.link.counters.add(direction, DELIVERED, nbytes, sent)
            self.reactor.late_timers += late
        if due:
            self.reactor.call_at(due[0][0], self._fire, direction)

    def _send(self, item: tuple) -> None:
        """Send one item now (a pass-through one, or a reordered one on its own timer)."""
        if self._closed:
            return
        n = self._transmit(item, time.time_ns())
        if n >= 0:
            self.link.counters.add(item[self.DIRECTION_AT], DELIVERED, n, self._packets(item))

    def pending(self) -> int:
        """Items waiting for their egress time, both directions."""
        return len(self._due[0]) + len(self._due[1])
