"""Zenoh sessions that stay on the path they were given, and the key expressions of the testbed.

The trap this module exists for: a zenoh *peer* listens on a random default
port and learns other peers by gossip, so two peer sessions of one CAV that
were connected through two different link relays also connect to each other,
and traffic can take that direct path around the relays. So:

* every CAV radio session is a **client** with exactly one connect endpoint,
  its link relay's address (``client_via``); a client never accepts or
  gossips connections, so all its traffic crosses that relay;
* RSUs and worlds are **peers** with multicast scouting and gossip off and
  explicit listen endpoints only (``peer``); the cloud is a **router**
  (``router``) the RSUs reach through their backhaul relay and the CAVs
  through their cellular relay.

The second trap: zenoh 1.x carries messages of 3 KiB and more between two
processes of one host through **shared memory** (on by default), and only a
reference crosses the link; every session here has shared memory off.

``tests/nodes/test_bus.py`` proves both: with a link in outage nothing
arrives, and a 32 KiB reply takes the shaped link's time and its bytes.

Low latency: the CP flow's sessions (the RSU's peer and the CAVs' Wi-Fi and
direct clients) ask for zenoh's **low-latency transport** (``lowlatency``:
no transmission pipeline, the message goes to the socket from the calling
thread; QoS priorities off, which it requires). Zenoh picks it per transport
only when both ends ask, so the same RSU session still gives the download
clients, which do not ask, the normal transport that fragments 256 KiB
chunks. It does not fragment: measured with zenoh 1.10 here, the largest
message it delivered was 65,479 B over ``udp/`` and 49,144 B over ``tcp/``,
anything larger vanished without an error, so senders on it keep under
``LOWLATENCY_MAX_BYTES`` (raw point-cloud frames never use it). Measured in
``ldt node bench``: CP p50 over the link's delay went from +0.38..0.55 ms to
+0.21..0.44 ms on this host (docs/nodes.md).

Transmission queue: zenoh's default holds 2 batches (64 KiB each) per
priority, and a 256 KiB chunk reply is 5 of them, so the RSU's queryable
thread blocked in ``reply`` until the single transmission thread had written
the rest: the replies left in bursts, 0.2-2 ms per chunk, and the link
relay's queue ran dry in mid-download. Every session here queues up to
``TX_DATA_BATCHES`` (16, zenoh's maximum) at its data priority; over the
mmWave link 12 downloads took 1.03-1.08x what the link's trace offered them,
against 1.03-1.18x with the default (2 cores, the same hour).

Key expressions (``<rsu>``, ``<cav>`` are scenario ids):

=====================================  =====================================================
``ldt/world/<rsu>/truth``              ground truth of one twin, 10 Hz (world bus, unimpaired)
``ldt/world/<rsu>/cavs``               the CAVs' poses in that twin (world bus)
``ldt/rsu/<rsu>/cp``                   CP object lists (Wi-Fi, UDP, best effort)
``ldt/rsu/<rsu>/cp/direct``            the same messages on a direct path (middleware cost)
``ldt/rsu/<rsu>/probe``                query: start a saturating probe towards the asking CAV
``ldt/rsu/<rsu>/probe/<cav>``          the probe's datagrams
``ldt/rsu/<rsu>/agents/select``        query ``?intersection=..;direction=..``: the agent's name
``ldt/rsu/<rsu>/agents/<name>/index``  query: the transfer index of a bundle
``ldt/rsu/<rsu>/agents/<name>/chunk/<k>``  query: one chunk of its transfer image
``ldt/rsu/<rsu>/alive``                liveliness token of the RSU
``ldt/cloud/plan/<rsu>``               the cloud's plan for an RSU: which CAVs need which agent
=====================================  =====================================================
"""

from __future__ import annotations

import json
import socket
from typing import Iterable

import zenoh

__all__ = ["peer", "client_via", "router", "free_port", "free_udp_port", "endpoint", "K", "LOWLATENCY_MAX_BYTES"]

#: Largest message a sender puts on a low-latency session: under what zenoh 1.10's low-latency
#: transport delivered over tcp/ here (49,144 B), with room for a longer key expression.
LOWLATENCY_MAX_BYTES = 48_000


class K:
    """Key expressions (see the module docstring)."""

    @staticmethod
    def truth(rsu: str) -> str:
        return f"ldt/world/{rsu}/truth"

    @staticmethod
    def cavs(rsu: str) -> str:
        return f"ldt/world/{rsu}/cavs"

    @staticmethod
    def cp(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/cp"

    @staticmethod
    def cp_direct(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/cp/direct"

    @staticmethod
    def probe(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/probe"

    @staticmethod
    def probe_data(rsu: str, cav: str) -> str:
        return f"ldt/rsu/{rsu}/probe/{cav}"

    @staticmethod
    def agents(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/agents"

    @staticmethod
    def alive(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/alive"

    @staticmethod
    def plan(rsu: str) -> str:
        return f"ldt/cloud/plan/{rsu}"


#: batches of the transmission queue at the data priority (zenoh's maximum; its default is 2)
TX_DATA_BATCHES = 16


def _config(mode: str, listen: Iterable[str] = (), connect: Iterable[str] = (), lowlatency: bool = False) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    # zenoh 1.x moves puts, queries and replies of >= 3 KiB between processes of one host through
    # shared memory ("transport_optimization", on by default): only a 56 B reference would cross the
    # link relay. Every byte of a flow must cross its emulated link, so shared memory is off.
    c.insert_json5("transport/shared_memory/enabled", "false")
    # a lost link is noticed within ~1 s instead of zenoh's default 10 s lease
    c.insert_json5("transport/link/tx/lease", "1000")
    c.insert_json5("transport/link/tx/keep_alive", "4")
    c.insert_json5("transport/link/tx/queue/size/data", str(TX_DATA_BATCHES))
    if lowlatency:  # see the module docstring; the transport needs QoS off
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    return c


def peer(listen: Iterable[str], connect: Iterable[str] = (), lowlatency: bool = False) -> zenoh.Session:
    """A peer that listens only where told, scouts nothing and gossips nothing.

    ``lowlatency``: offer the low-latency transport to the sessions that ask for it too."""
    return zenoh.open(_config("peer", listen, connect, lowlatency))


def router(listen: Iterable[str]) -> zenoh.Session:
    return zenoh.open(_config("router", listen))


def client_via(endpoint_: str, timeout_ms: int = 2000, lowlatency: bool = False) -> zenoh.Session:
    """A client session whose only path is ``endpoint_`` (a link relay's listen address).

    ``lowlatency``: ask for the low-latency transport (messages up to ``LOWLATENCY_MAX_BYTES``).
    Raises zenoh.ZError when it cannot connect (the link is down or the far end is not up)."""
    c = _config("client", (), [endpoint_], lowlatency)
    c.insert_json5("connect/timeout_ms", str(int(timeout_ms)))
    c.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(c)


def datagram_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for a stream that is stale once late (CP, the capacity probe): best effort,
    express (not held for batching), dropped rather than queued when the transport is congested."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                     reliability=zenoh.Reliability.BEST_EFFORT, express=True)


def endpoint(proto: str, port: int, host: str = "127.0.0.1", reliable_udp: bool = False) -> str:
    """``tcp/127.0.0.1:7447``; ``reliable_udp`` gives zenoh's QUIC-based ``udp/...?rel=1``."""
    return f"{proto}/{host}:{port}" + ("?rel=1" if reliable_udp else "")


_HANDED_OUT: set[int] = set()


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port the OS says is free now (bound and released: the caller binds it soon).

    The OS may offer a just-released port again, so a port this process has handed out before
    (TCP or UDP: a plan uses each number once) is never handed out twice."""
    for _ in range(1000):
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port
    raise OSError("no free loopback port found in 1000 tries")


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)
