"""Bounds on what a client may ask of an RSU's services: the capacity probe and the queryables.

Why: before these bounds, six probe queries from one client each started a busy-waiting sender
thread for up to 30 s at up to 10 Gbit/s; together they took the GIL from the RSU's CP loop
(world-to-send p99 from 17 to 199 ms), and the threads outlived their ``seconds`` and the node's
stop. Here every request is admitted or refused at once, by a pure state machine with the clock
passed in:

* **concurrency**, per client and in total: a probe or query holds its slot (``Ticket``) until it
  ends (``Limiter.release``);
* **rate**, in total: a token bucket of ``burst`` tokens refilled at ``rate_per_s``; a request costs
  ``cost`` tokens (a probe: its seconds, so ``probe_duty`` is the share of time probes may run; a
  query: 1);
* **size**, per probe: ``parse_probe`` clamps ``seconds`` and ``mbps`` to the scenario's caps and
  refuses what is not a finite positive number or a CAV id that can be a key expression chunk.

Who is the client: zenoh 1.10's Python ``Query`` says nothing about the querier (``source_info`` is
None unless the querier chose to send one, and then it says what the querier chose). So the RSU
gives each of its CAVs keys of its own (``bus.K.probe_start(rsu, cav)``, ``bus.K.agents_for(rsu,
cav)/**``), one queryable per CAV, and the client of a request is the CAV whose key it reached. On
the closed bus zenoh's access control lets identity ``cav.<process>`` query only the keys of the
CAVs that process hosts (``bus.access_control``), so the key says who asks: a thief with one CAV's
credentials can take that CAV's slots only. Such a limiter (``Limiter(..., clients=..., shared=False)``)
knows its clients (any other name is a ``bad_request``) and gives each its own concurrency and its
own token bucket; there is no bound in total to exhaust, and the total is ``per_client`` times the
RSU's CAVs, fixed by the plan. On the open bus anyone may query any CAV's key, so the names are
forgeable again and the bounds also hold in total (``shared=True``: ``concurrent`` and one bucket
for all, as before the per-CAV keys). A limiter without ``clients`` (the store's own queryable in
tests and benches) takes what the query names itself (``cav=``, its ``source_info``, else one
anonymous client), remembers at most ``max_clients`` names, and the others share one overflow
client (``OVERFLOW``), so a flood of fresh names cannot grow its state.

A refusal is counted per (service, client, reason); ``Limiter.drain`` hands the counts out once
(the RSU writes them as ``rsu_refused`` rows).
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = ["ANONYMOUS", "OVERFLOW", "REASONS", "Limiter", "LimitsLike", "ProbeRequest", "Refused", "RsuServices",
           "ServiceBounds", "Ticket", "client_name", "parse_probe", "probe_due"]

ANONYMOUS = "-"
"""The client of a request that names none."""
OVERFLOW = "*"
"""The client every name beyond ``max_clients`` is counted as."""
INVALID = "?"
"""The client of a request whose name is not an id (``client_name``)."""

BAD_REQUEST = "bad_request"
DISABLED = "disabled"
TOTAL = "total"
PER_CLIENT = "per_client"
RATE = "rate"
STOPPING = "stopping"
REASONS = (BAD_REQUEST, DISABLED, TOTAL, PER_CLIENT, RATE, STOPPING)
"""Why a request was refused: its parameters; the service is off (a scenario without a probe); the
service's concurrency in total, or the client's; the service's rate; the node is stopping."""

_ID = re.compile(r"[A-Za-z0-9_-]{1,32}")


def client_name(raw: str | None) -> str:
    """The client a request names: an id of the scenario's kind (letters, digits, '-', '_', at most
    32), ``ANONYMOUS`` for none, ``INVALID`` for anything else (a key-expression wildcard, a slash,
    5,000 characters)."""
    if raw is None or raw == "":
        return ANONYMOUS
    return raw if _ID.fullmatch(raw) else INVALID


@dataclass(frozen=True)
class ServiceBounds:
    """One service's bounds (the scenario's ``security.limits``, resolved)."""

    concurrent: int
    """Requests running at once, all clients together (>= 1)."""
    per_client: int
    """Requests running at once for one client (>= 1, <= ``concurrent``)."""
    rate_per_s: float
    """Tokens refilled per second, all clients together (>= 0; 0: only the first ``burst``)."""
    burst: float
    """The bucket's size: the tokens at the start and the most it refills to (> 0)."""

    def __post_init__(self) -> None:
        if not (self.concurrent >= 1 and 1 <= self.per_client <= self.concurrent):
            raise ValueError(f"concurrent {self.concurrent}, per_client {self.per_client}: need 1 <= per_client "
                             "<= concurrent")
        if not (math.isfinite(self.rate_per_s) and self.rate_per_s >= 0 and math.isfinite(self.burst)
                and self.burst > 0):
            raise ValueError(f"rate_per_s {self.rate_per_s}, burst {self.burst}: need rate >= 0, burst > 0, finite")


@dataclass(frozen=True)
class Ticket:
    """An admitted request: its slot is held until ``Limiter.release``."""

    service: str
    client: str


@dataclass(frozen=True)
class Refused:
    """A refused request (the caller answers it with an error at once)."""

    service: str
    client: str
    reason: str
    detail: str = ""

    def message(self) -> str:
        """The error reply's text."""
        return f"refused ({self.reason}): {self.detail}" if self.detail else f"refused ({self.reason})"


class Limiter:
    """Admission for one service (``probe``, ``agents``): concurrency per client and in total, a
    total token bucket. Thread-safe (zenoh calls queryables from several threads)."""

    def __init__(self, service: str, bounds: ServiceBounds, now: float, max_clients: int = 64,
                 clients: Iterable[str] | None = None, shared: bool = True) -> None:
        """``clients``: the only clients there are (an RSU's CAVs, each on a key of its own); None: any
        name, at most ``max_clients`` of them. ``shared``: the bounds also hold in total (``concurrent``
        and one token bucket for all); False (only with ``clients``): each client has its own bucket
        and nothing is shared, so no client can use up another's."""
        if not shared and clients is None:
            raise ValueError(f"{service}: bounds per client only need a fixed set of clients")
        self.service = service
        self.bounds = bounds
        self.max_clients = max_clients
        self.shared = shared
        self._fixed = None if clients is None else frozenset(clients)
        self._lock = threading.Lock()
        self._running: dict[str, int] = {}
        self._total = 0
        self._tokens = bounds.burst
        self._t = now
        self._buckets: dict[str, list[float]] = {}  # not shared: per client [tokens, t]
        self._known: set[str] = set()
        self._refused: dict[tuple[str, str], int] = {}
        self._refused_total = 0
        self._closed = False

    def _client(self, client: str) -> str:
        if self._fixed is not None:
            return client if client in self._fixed else INVALID
        if client in self._known:
            return client
        if len(self._known) < self.max_clients:
            self._known.add(client)
            return client
        return OVERFLOW

    def _bucket(self, who: str, now: float) -> list[float]:
        """The token bucket ``who`` draws from (shared: the one of all), refilled to ``now``."""
        b = self.bounds
        if self.shared:
            self._tokens = min(b.burst, self._tokens + max(0.0, now - self._t) * b.rate_per_s)
            self._t = max(self._t, now)
            return [self._tokens, self._t]
        own = self._buckets.setdefault(who, [b.burst, now])
        own[0] = min(b.burst, own[0] + max(0.0, now - own[1]) * b.rate_per_s)
        own[1] = max(own[1], now)
        return own

    def admit(self, client: str, now: float, cost: float = 1.0) -> Ticket | Refused:
        """Admit one request of ``client`` costing ``cost`` tokens at time ``now`` (s, monotonic), or
        refuse it (counted)."""
        b = self.bounds
        with self._lock:
            who = self._client(client)
            bucket = self._bucket(who, now)
            if self._closed:
                return self._refuse(who, STOPPING, "the node is stopping")
            if who == INVALID and self._fixed is not None:
                return self._refuse(who, BAD_REQUEST, f"{str(client)[:40]!r} is no client of this {self.service}")
            if self.shared and self._total >= b.concurrent:
                return self._refuse(who, TOTAL, f"{self._total} running, at most {b.concurrent}")
            if self._running.get(who, 0) >= b.per_client:
                return self._refuse(who, PER_CLIENT, f"{self._running[who]} running for {who}, at most {b.per_client}")
            if cost > bucket[0] + 1e-9:
                whose = "" if self.shared else " for " + who
                return self._refuse(who, RATE, f"needs {cost:g}, {bucket[0]:.3g} left of {b.burst:g} "
                                               f"(refilled at {b.rate_per_s:g}/s{whose})")
            if self.shared:
                self._tokens -= cost
            else:
                bucket[0] -= cost
            self._total += 1
            self._running[who] = self._running.get(who, 0) + 1
            return Ticket(self.service, who)

    def refuse(self, client: str, reason: str, detail: str = "") -> Refused:
        """Count a refusal the caller decided (a bad request, a disabled service)."""
        with self._lock:
            return self._refuse(self._client(client), reason, detail)

    def _refuse(self, who: str, reason: str, detail: str) -> Refused:
        self._refused[(who, reason)] = self._refused.get((who, reason), 0) + 1
        self._refused_total += 1
        return Refused(self.service, who, reason, detail)

    def release(self, ticket: Ticket) -> None:
        """The request of ``ticket`` ended: its slot is free. Twice is a bug (ValueError)."""
        with self._lock:
            n = self._running.get(ticket.client, 0)
            if n <= 0 or self._total <= 0:
                raise ValueError(f"{self.service}: released a ticket of {ticket.client} that holds no slot")
            self._running[ticket.client] = n - 1
            self._total -= 1

    def close(self) -> None:
        """Refuse everything from now on (reason ``stopping``): the node is stopping."""
        with self._lock:
            self._closed = True

    @property
    def running(self) -> int:
        """Requests admitted and not yet released."""
        with self._lock:
            return self._total

    @property
    def refused(self) -> int:
        """Requests refused so far."""
        with self._lock:
            return self._refused_total

    def drain(self) -> list[tuple[str, str, int]]:
        """The refusals counted since the last drain: (client, reason, count), sorted."""
        with self._lock:
            out = sorted((c, r, n) for (c, r), n in self._refused.items())
            self._refused.clear()
            return out


@dataclass(frozen=True)
class ProbeRequest:
    """A probe query's parameters, within the scenario's caps."""

    cav: str
    seconds: float
    mbps: float
    clamped: bool
    """Whether it asked for more than the caps allow (it gets the caps)."""


def parse_probe(params: Mapping[str, str], max_s: float, max_mbps: float) -> ProbeRequest:
    """The probe a query's parameters ask for (``cav``, ``seconds``, ``mbps``), clamped to ``max_s``
    and ``max_mbps``; ValueError (its text is the error reply) for a CAV that is not an id (the
    probe's key ends with it: a wildcard would publish to every CAV) or a value that is not a
    finite positive number (``mbps=0`` divided by zero in the old sender, ``nan`` slipped past its
    ``min``)."""
    cav = client_name(params.get("cav"))
    if cav in (ANONYMOUS, INVALID):
        raise ValueError(f"cav {str(params.get('cav'))[:40]!r}: the probe needs the asking CAV's id")
    values = []
    for key, default in (("seconds", 1.0), ("mbps", 60.0)):
        raw = params.get(key)
        try:
            v = float(raw) if raw not in (None, "") else default
        except ValueError:
            raise ValueError(f"{key} {str(raw)[:40]!r}: not a number") from None
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"{key} {v!r}: need a finite number above 0")
        values.append(v)
    seconds, mbps = values
    clamped = seconds > max_s or mbps > max_mbps
    return ProbeRequest(cav=cav, seconds=min(seconds, max_s), mbps=min(mbps, max_mbps), clamped=clamped)


def probe_due(elapsed_s: float, gap_s: float, n: int) -> int:
    """Messages of a probe that are due ``elapsed_s`` after its start: message ``i`` is due at
    ``i * gap_s``; never more than ``n``. The sender puts the due ones, then sleeps a slot: it paces
    by time slots, without the busy wait that held the GIL."""
    if elapsed_s < 0:
        return 0
    return min(n, int(elapsed_s / gap_s) + 1)


class LimitsLike(Protocol):
    """The scenario's ``security.limits``, resolved (``testbed.runs.plan.LimitsPlan``)."""

    probe_concurrent: int
    probe_per_client: int
    probe_max_s: float
    probe_max_mbps: float
    probe_duty: float
    queries_concurrent: int
    queries_per_client: int
    queries_per_s: float
    queries_burst: int


PROBE = "probe"
AGENTS = "agents"


class RsuServices:
    """An RSU's two limiters, the probe's and the agents queryable's, as the RSU node uses them.

    ``clients``: the RSU's CAVs, each asking on keys of its own (the key names the client, not the
    query's ``cav=``); ``shared``: the bounds hold in total too (the open bus, where anyone may ask
    on any CAV's key). Without ``clients``: the client is what the query names, bounded in total."""

    def __init__(self, limits: LimitsLike, now: float, max_clients: int = 64, clients: Iterable[str] | None = None,
                 shared: bool = True) -> None:
        self.limits = limits
        clients = None if clients is None else tuple(clients)
        self.probe = Limiter(PROBE, ServiceBounds(limits.probe_concurrent, limits.probe_per_client, limits.probe_duty,
                                                  max(limits.probe_max_s, 1e-6)), now, max_clients, clients, shared)
        self.agents = Limiter(AGENTS, ServiceBounds(limits.queries_concurrent, limits.queries_per_client,
                                                    limits.queries_per_s, float(limits.queries_burst)), now,
                              max_clients, clients, shared)

    def admit_probe(self, params: Mapping[str, str], now: float,
                    cav: str | None = None) -> tuple[ProbeRequest, Ticket] | Refused:
        """A probe query's admission: its request within the caps and the slot it holds, or why not.
        Its cost is its seconds: ``probe_duty`` is the share of the time probes may run. ``cav``: the
        CAV whose key the query reached (the probe is for it, whatever ``cav=`` says); None: ``cav=``."""
        lim = self.limits
        if cav is not None:  # zenoh's Parameters is no Mapping: the values the probe reads, copied
            params = {"cav": cav, **{k: v for k in ("seconds", "mbps") if (v := params.get(k)) is not None}}
        if lim.probe_max_s <= 0:
            return self.probe.refuse(client_name(params.get("cav")), DISABLED, "this scenario has no probe")
        try:
            req = parse_probe(params, lim.probe_max_s, lim.probe_max_mbps)
        except ValueError as exc:
            return self.probe.refuse(client_name(params.get("cav")), BAD_REQUEST, str(exc))
        got = self.probe.admit(req.cav, now, cost=req.seconds)
        return got if isinstance(got, Refused) else (req, got)

    def admit_query(self, params: Mapping[str, str], source: str | None, now: float,
                    cav: str | None = None) -> Ticket | Refused:
        """An agents query's admission: the client is ``cav`` (the CAV whose key the query reached),
        else its ``cav=``, else the session id it sent as its source (``source``), else the anonymous one."""
        if cav is not None:
            return self.agents.admit(cav, now)
        named = params.get("cav")
        client = client_name(named) if named else client_name(source[:32] if source else None)
        return self.agents.admit(client, now)

    def close(self) -> None:
        """The node stops: every request from now on is refused."""
        self.probe.close()
        self.agents.close()

    def rows(self, t_ns: int) -> list[dict[str, Any]]:
        """The ``rsu_refused`` rows of the refusals since the last call: one per service, client, reason."""
        return [{"t_ns": t_ns, "service": lim.service, "client": client, "reason": reason, "refused": n}
                for lim in (self.probe, self.agents) for client, reason, n in lim.drain()]
