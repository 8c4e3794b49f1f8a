"""The links node's link states: a row of ``tables/link_state`` and a message on the bus at every change.

A link is up when it is in range (its CAV's distance, ``testbed.net.range.in_range``) and not in an
outage (a time fault the orchestrator sends, or a byte fault the links node fires itself). Every
change is a row of ``tables/link_state`` (as before) and, on the world of the link's RSU
(``bus.link_world``), an ``ldt_msgs/LinkState`` on the link's ROS 2 topic ``/ldt/links/<link>/state``
(``bus.K.link_state``: rmw_zenoh's key, attachment and liveliness tokens, as ``ros2_pub`` puts a
CAV's), so that the bus tap and a ROS 2 user hear every change the links node makes, the outages
fired after N bytes included. Only the links node may put there (``bus.access_control``).

A message is encoded and put only while zenoh reports a subscriber (a run nobody watches does the
work it did before), and a new subscriber gets each link's current state once (:meth:`LinkStates.poll`):
the tap starts after the links node, so the changes made before it listened would be lost.

Stamps: the message's header is the run clock (0 before the drive), estimated from the world's
newest frame (its ``run_t`` at its ``wall_ns``); ``link_time_ns`` is the links node's own clock at
the change (the table's ``t_ns``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from testbed.messages import ego, rmw_zenoh

#: how often :meth:`LinkStates.poll` looks for a new subscriber (s)
MATCH_POLL_S = 0.1


class LinkStates:
    """Each link's state, its table rows and its bus messages.

    ``table``: the ``link_state`` table (``add(**row)``); ``sessions``: per link, the session of its
    world (None: no bus, the table only); ``clock_ns``: the wall clock. Thread-safe: the pose
    callback, the command thread and the node's loop all change states."""

    def __init__(self, table: Any, names: Sequence[str], sessions: Mapping[str, Any] | None = None,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.table = table
        self.clock_ns = clock_ns
        self._lock = threading.Lock()
        self.in_range = {n: True for n in names}
        self.outage = {n: False for n in names}
        self.distance: dict[str, float | None] = {n: None for n in names}
        self.cause = {n: "start" for n in names}
        self.since_ns = {n: 0 for n in names}
        self._run_clock: tuple[float, int] | None = None  # (run_t, wall_ns) of the world's newest frame
        self._pubs: dict[str, Any] = {}
        self._gids: dict[str, bytes] = {}
        self._tokens: list[Any] = []
        self._seq = {n: 0 for n in names}
        self._matching = {n: False for n in names}
        self._last_poll = 0.0
        self.sent = {n: 0 for n in names}
        """Messages put per link."""
        for name, session in (sessions or {}).items():
            if session is None:
                continue
            token_names, gids = ego.tokens(name, ["link"], str(session.zid()))
            self._tokens += [session.liveliness().declare_token(t) for t in token_names]
            self._gids[name] = gids["link"]
            self._pubs[name] = session.declare_publisher(ego.keyexpr("link", name))

    # ---- changes
    def start(self) -> None:
        """Every link up at the start (no pose yet): one ``start`` row each."""
        t_ns = self.clock_ns()
        with self._lock:
            for name in self.in_range:
                self.since_ns[name] = t_ns
                self._row(name, t_ns)
                self._put(name)

    def set_range(self, name: str, in_range: bool, distance_m: float, t_ns: int) -> bool:
        """The CAV of ``name`` is ``distance_m`` away (the frame's ``wall_ns``): a change of its range
        is a row and a message; whether it changed."""
        with self._lock:
            self.distance[name] = float(distance_m)
            if in_range == self.in_range[name]:
                return False
            self.in_range[name] = in_range
            self.cause[name], self.since_ns[name] = "range", int(t_ns)
            self._row(name, t_ns, distance_m=float(distance_m))
            self._put(name)
            return True

    def set_outage(self, name: str, on: bool, cause: str | None = None) -> None:
        """An outage starts or ends (``cause``: what the bus says of it; default ``outage on|off``)."""
        t_ns = self.clock_ns()
        with self._lock:
            self.outage[name] = bool(on)
            self.cause[name], self.since_ns[name] = cause or f"outage {'on' if on else 'off'}", t_ns
            self._row(name, t_ns, why=f"outage {'on' if on else 'off'}")
            self._put(name)

    def note_frame(self, run_t: float, wall_ns: int) -> None:
        """The world's newest frame: where the run clock stands (the messages' stamps)."""
        self._run_clock = (float(run_t), int(wall_ns))

    def up(self, name: str) -> bool:
        return self.in_range[name] and not self.outage[name]

    # ---- the bus
    def poll(self, now: Callable[[], float] = time.monotonic) -> None:
        """Each link's current state once to a subscriber that came since the last poll."""
        t = now()
        if not self._pubs or t - self._last_poll < MATCH_POLL_S:
            return
        self._last_poll = t
        with self._lock:
            for name in self._pubs:
                was, self._matching[name] = self._matching[name], self._is_matching(name)
                if self._matching[name] and not was:
                    self._put(name, checked=True)

    def close(self) -> None:
        for h in [*self._pubs.values(), *self._tokens]:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001 - its session may be closing
                pass
        self._pubs, self._tokens = {}, []

    def run_t(self, t_ns: int) -> float:
        """The run clock at wall time ``t_ns`` (0 before the drive, or before the first frame)."""
        if self._run_clock is None:
            return 0.0
        run_t, wall_ns = self._run_clock
        return max(0.0, run_t + (int(t_ns) - wall_ns) * 1e-9)

    def _row(self, name: str, t_ns: int, distance_m: float | None = None, why: str | None = None) -> None:
        self.table.add(t_ns=int(t_ns), link=name, in_range=self.in_range[name], up=self.up(name),
                       distance_m=distance_m, why=why or self.cause[name])

    def _is_matching(self, name: str) -> bool:
        try:
            return bool(self._pubs[name].matching_status.matching)
        except Exception:  # noqa: BLE001 - zenoh.ZError, or a session closing
            return False

    def _put(self, name: str, checked: bool = False) -> None:
        pub = self._pubs.get(name)
        if pub is None or not (checked or self._is_matching(name)):
            return
        self._matching[name] = True  # this subscriber has the state: poll need not send it again
        since = self.since_ns[name]
        payload = ego.encode_link(self.run_t(since), name, self.up(name), self.distance[name],
                                  in_range=self.in_range[name], outage=self.outage[name], cause=self.cause[name],
                                  link_time_ns=since)
        self._seq[name] += 1
        try:
            pub.put(payload, attachment=rmw_zenoh.encode_attachment(self._seq[name], time.time_ns(),
                                                                     self._gids[name]))
            self.sent[name] += 1
        except Exception:  # noqa: BLE001 - a closing session: the table has the row
            pass
