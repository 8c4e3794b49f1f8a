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
chunks. It does not fragment: with zenoh 1.10 the largest message it
delivered was 65,479 B over ``udp/`` and 49,144 B over ``tcp/``, and anything
larger vanished without an error, so senders on it keep under
``LOWLATENCY_MAX_BYTES`` (raw point-cloud frames never use it). What it buys is
the pipeline's hand-off between threads, per CP message; ``ldt node bench``
measures it (docs/nodes.md, "Host figures the code cites").

Transmission queue: zenoh's default holds 2 batches (64 KiB each) per
priority, and a 256 KiB chunk reply is 5 of them, so the RSU's queryable
thread blocked in ``reply`` until the single transmission thread had written
the rest: the replies left in bursts, and the link relay's queue ran dry in
mid-download. Every session here queues up to ``TX_DATA_BATCHES`` (16,
zenoh's maximum) at its data priority, so a chunk reply is handed over whole
(the downloads' figures with 2 and with 16: docs/nodes.md).

The closed bus (the scenario's ``security.bus: closed``, the default): a run's endpoints take
only its own nodes, each only in its role. Every TCP endpoint is ``tls/`` with **mutual** TLS:
certificates of a CA made for the run (``testbed.nodes.pki``), so a client without one is
refused in the handshake; the link relays forward the TLS records as they forwarded TCP, so the
emulated link still shapes every byte. zenoh has no TLS for ``udp/`` (CP over Wi-Fi, and
``udp/...?rel=1``), and QUIC would bring its own loss recovery and congestion control into
what the link measures: there, and on every other session too, zenoh's user/password
authentication admits a node (``transport/auth/usrpwd``; a listener refuses an opener without a
valid password), and CP's integrity is per message (signed, as ETSI/IEEE 1609.2 CP is: not
encrypted). On top, each listening session (world peer, RSU peer, cloud router) enforces zenoh's
``access_control``, default deny, per node name (``access_control``). A process sets its
identity once (``use_identity``: ``runtime.NodeContext`` does it), so ``peer``, ``client_via``
and ``router`` callers do not change; without one (tests' helpers, ``ldt node bench``,
``security.bus: open``) sessions are plain, as before.

Ports: a plan's loopback ports are reserved host-wide (``reserve_ports``: a registry file under
an ``flock``, each port with its owner's pid), drawn outside the kernel's ephemeral range, and
given back when the run ends or its owner is dead. Binding port 0 and closing it, as this module
once did, let concurrent plans share a port (6 of 400 plans made at once did).

Key expressions (``<rsu>``, ``<cav>`` are scenario ids):

=====================================  =====================================================
``ldt/world/<rsu>/truth``              ground truth of one twin, 10 Hz (world bus, unimpaired)
``ldt/world/<rsu>/cavs``               the CAVs' poses in that twin (world bus)
``ldt/rsu/<rsu>/cp``                   CP object lists (Wi-Fi, UDP, best effort)
``ldt/rsu/<rsu>/cp/direct``            the same messages on a direct path (middleware cost)
``ldt/rsu/<rsu>/probe/<cav>/start``   query: start a saturating probe towards CAV ``<cav>``
``ldt/rsu/<rsu>/probe/<cav>``          the probe's datagrams
``ldt/rsu/<rsu>/agents/<cav>/...``     CAV ``<cav>``'s agent queries (``K.agents_for``), each of the
                                       store's paths below it:
``.../select``                         query ``?intersection=..;direction=..``: the agent's name
                                       (the store's answer; a run's CAVs choose from the signed TUF
                                       targets instead, ``Downloader.select``)
``.../tuf/<file>``                     query: TUF metadata (root, timestamp, snapshot, targets)
``.../<name>/index``                   query: the transfer index of a bundle
``.../<name>/chunk/<k>``               query: one chunk of its transfer image
``ldt/rsu/<rsu>/alive``                liveliness token of the RSU
``ldt/cloud/plan/<rsu>``               the cloud's plan for an RSU: which CAVs need which agent
``0/ldt/<cav>/odometry/...``           a CAV's ROS 2 topics (odometry, control, mode, agent_download)
                                       on rmw_zenoh's keys, on its world session
                                       (``testbed.messages.ego``, ``ros2_pub``)
``0/ldt/<rsu>/truth/...``              the world's ground truth as a ROS 2 topic (map frame)
``0/ldt/links/<link>/state/...``       a link's state at each change (links node, on the world of the
                                       link's RSU: ``K.link_state``, ``link_world``)
=====================================  =====================================================
"""

from __future__ import annotations

import base64
import dataclasses
import fcntl
import json
import os
import random
import socket
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from testbed.nodes import pki
from testbed.nodes.isolation import run_addresses
from testbed.nodes.pki import proc_start as _proc_start
from testbed.runs.plan import ROUTER_ADDR, Plan
from testbed.runs.scenario import LOWLATENCY_MAX_BYTES

__all__ = ["peer", "client_via", "router", "start_closing", "still_closing", "free_port", "free_udp_port",
           "reserve_ports", "release_ports", "endpoint", "K", "LOWLATENCY_MAX_BYTES", "Identity",
           "use_identity", "current_identity", "identity_for", "access_control", "stage_bus", "RX_MAX_MESSAGE_BYTES",
           "link_world"]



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
    def cp_ros2(rsu: str) -> str:
        """CP as ``cp.encoding: ros2`` puts it: rmw_zenoh's key expression of the topic
        ``/ldt/<rsu>/objects`` (``cp_message.ros2_keyexpr``), where a ROS 2 node on rmw_zenoh finds it."""
        from testbed.nodes.cp_message import ros2_keyexpr

        return ros2_keyexpr(rsu)

    @staticmethod
    def cp_for(rsu: str, encoding: str) -> str:
        """The key an RSU puts its CP on in ``encoding`` (ros2: :meth:`cp_ros2`; else :meth:`cp`)."""
        return K.cp_ros2(rsu) if encoding == "ros2" else K.cp(rsu)

    @staticmethod
    def probe(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/probe"

    @staticmethod
    def probe_data(rsu: str, cav: str) -> str:
        return f"ldt/rsu/{rsu}/probe/{cav}"

    @staticmethod
    def probe_start(rsu: str, cav: str) -> str:
        """Where CAV ``cav`` asks RSU ``rsu`` for a probe: a key of its own, so that the access control
        lets only that CAV's identity ask there and the RSU bounds probes per CAV (``nodes.limits``)."""
        return f"ldt/rsu/{rsu}/probe/{cav}/start"

    @staticmethod
    def agents(rsu: str) -> str:
        """The root of every agents key of RSU ``rsu`` (the store's own paths sit below
        :meth:`agents_for`; a store served outside a run, as the benches do, answers right below it)."""
        return f"ldt/rsu/{rsu}/agents"

    @staticmethod
    def agents_for(rsu: str, cav: str) -> str:
        """CAV ``cav``'s agent queries to RSU ``rsu`` (the store's paths below it): as
        :meth:`probe_start`, a key only that CAV's identity may query."""
        return f"ldt/rsu/{rsu}/agents/{cav}"

    @staticmethod
    def alive(rsu: str) -> str:
        return f"ldt/rsu/{rsu}/alive"

    @staticmethod
    def plan(rsu: str) -> str:
        return f"ldt/cloud/plan/{rsu}"

    @staticmethod
    def link_state(link: str) -> str:
        """A link's state as the links node puts it at each change: the ROS 2 topic
        ``/ldt/links/<link>/state`` (``ldt_msgs/LinkState``) on rmw_zenoh's key, on the world of the
        link's RSU (:func:`link_world`)."""
        from testbed.messages import ego

        return ego.keyexpr("link", link)


def link_world(plan: Plan, link: str) -> str | None:
    """The RSU whose world session carries ``link``'s state: a CAV's link (``<cav>.wifi``,
    ``.mmwave``, ``.cellular``) its CAV's RSU, an RSU's own (``<rsu>.backhaul``) that RSU; None in a
    plan without RSUs (a bench's links alone)."""
    spec = plan.link(link)
    owner = spec.follow_cav or link.rsplit(".", 1)[0]
    if owner in plan.cavs:
        return plan.cavs[owner].rsu
    if owner in plan.rsus:
        return owner
    return next(iter(plan.rsus), None)


#: batches of the transmission queue at the data priority (zenoh's maximum; its default is 2)
TX_DATA_BATCHES = 16

#: the largest message a CAV's client session reassembles (zenoh's ``transport/link/rx/max_message_size``,
#: its defragmentation buffer; default 1 GiB): a larger fragmented message is dropped by zenoh as its
#: fragments arrive, not buffered whole. It must exceed every legitimate reply or put a CAV receives: a
#: download chunk (``download.chunk_kib``, at most 16 MiB by the scenario's validation; 256 KiB by default)
#: and a raw point-cloud CP frame (``cp_message.MAX_RAW_MESSAGE_BYTES``, 16 MiB, plus its signature).
RX_MAX_MESSAGE_BYTES = 32 * 1024 * 1024


def _config(mode: str, listen: Iterable[str] = (), connect: Iterable[str] = (),
            lowlatency: bool = False) -> zenoh.Config:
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
    if _IDENTITY is not None:
        _secure(c, _IDENTITY, listening=mode != "client")
    return c


# ----------------------------------------------------------------------------- the closed bus


@dataclass(frozen=True)
class Identity:
    """Who this process is on a closed bus: its credentials, and the access control that its
    listening sessions (peers, the router) enforce on whoever connects."""

    credentials: pki.Credentials
    acl: Mapping[str, Any] | None = None


_IDENTITY: Identity | None = None


def use_identity(identity: Identity | None) -> None:
    """Every session this process opens from now on presents ``identity`` (None: plain, open
    sessions, as a test's helper or ``ldt node bench`` opens them). Set once per node process by
    ``runtime.NodeContext``, so that no caller of ``peer``/``client_via``/``router`` changes."""
    global _IDENTITY
    _IDENTITY = identity


def current_identity() -> Identity | None:
    return _IDENTITY


def identity_for(plan: Plan, role: str, node_id: str) -> Identity | None:
    """The identity of node (role, id) of the plan's run; None on an open bus."""
    if plan.bus.mode != "closed":
        return None
    return Identity(pki.load_credentials(plan, role, node_id), access_control(plan, role, node_id))


#: the memfd holding each identity's listener dictionary, by name (one per process and identity)
_DICTIONARIES: dict[tuple[str, bytes], int] = {}


def _dictionary_file(cr: pki.Credentials) -> str:
    """zenoh's ``usrpwd/dictionary_file`` for ``cr``'s listeners: zenoh reads it only from a path, so
    the lines go to a sealed ``memfd`` (memory, no file system) read at ``/proc/self/fd/<n>``, which no
    other process of the user can open once the node is non-dumpable (``pki.seal_process``)."""
    key = (cr.name, cr.dictionary)
    fd = _DICTIONARIES.get(key)
    if fd is None:
        flags = os.MFD_CLOEXEC | getattr(os, "MFD_ALLOW_SEALING", 0)
        fd = os.memfd_create(f"ldt-users-{cr.name}", flags)
        os.write(fd, cr.dictionary)
        try:  # F_SEAL_SEAL | F_SEAL_SHRINK | F_SEAL_GROW | F_SEAL_WRITE: it stays what was written
            fcntl.fcntl(fd, getattr(fcntl, "F_ADD_SEALS", 1033), 0x1 | 0x2 | 0x4 | 0x8)
        except OSError:
            pass
        _DICTIONARIES[key] = fd
    return f"/proc/self/fd/{fd}"


def _secure(c: zenoh.Config, ident: Identity, listening: bool) -> None:
    """Mutual TLS (the run CA; a peer without a certificate of it is refused in the handshake),
    user/password on every session (zenoh has no TLS for ``udp/``: there the password is what
    admits a node; a listener refuses an opener that has none), access control on listeners.
    Every secret goes to zenoh inline (its ``*_base64`` TLS settings, the password itself; the
    dictionary as a memfd): none is read from a file system (``pki``)."""
    cr = ident.credentials

    def b64(data: bytes) -> str:
        return base64.b64encode(data).decode("ascii")

    c.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate_base64": b64(cr.ca_pem), "enable_mtls": True, "verify_name_on_connect": True,
        "listen_private_key_base64": b64(cr.key_pem), "listen_certificate_base64": b64(cr.cert_pem),
        "connect_private_key_base64": b64(cr.key_pem), "connect_certificate_base64": b64(cr.cert_pem)}))
    usrpwd = {"user": cr.name, "password": cr.password}
    if listening:
        usrpwd["dictionary_file"] = _dictionary_file(cr)
    c.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if listening and ident.acl is not None:
        c.insert_json5("access_control", json.dumps(ident.acl))


#: zenoh's access-control message kinds
_MSG = {"put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"}


class _Acl:
    """Grants collected per subject, then written as zenoh's ``access_control`` (default deny).

    A subject is a node name; it is matched two ways, as zenoh knows it on a transport: by its user
    name (the opener of a session authenticates with its password: UDP and TLS) and by its
    certificate's CN (what the opener of a TLS session knows of the listener it reached: the RSU's
    session to the cloud router)."""

    def __init__(self) -> None:
        self.grants: list[tuple[str, str, tuple[str, ...], tuple[str, ...]]] = []

    def allow(self, who: str, flow: str, messages: Iterable[str], keys: Iterable[str]) -> None:
        messages, keys = tuple(messages), tuple(keys)
        assert flow in ("ingress", "egress") and set(messages) <= _MSG, (flow, messages)
        if keys:
            self.grants.append((who, flow, messages, keys))

    def config(self) -> dict[str, Any]:
        rules, subjects, policies, seen = [], [], [], {}
        for who, flow, messages, keys in self.grants:
            if who not in seen:
                seen[who] = [f"s{len(subjects)}", f"s{len(subjects) + 1}"]
                subjects += [{"id": seen[who][0], "usernames": [who]},
                             {"id": seen[who][1], "cert_common_names": [who]}]
            rid = f"r{len(rules)}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
                          "key_exprs": list(keys)})
            policies.append({"rules": [rid], "subjects": seen[who]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}


def _serve(acl: _Acl, who: str, pub: Iterable[str] = (), queryables: Iterable[str] = (),
           liveliness: Iterable[str] = ()) -> None:
    """``who`` may subscribe to ``pub`` (this side puts them), query ``queryables`` (this side
    replies), watch the liveliness tokens ``liveliness``."""
    pub, queryables, liveliness = list(pub), list(queryables), list(liveliness)
    acl.allow(who, "ingress", ["declare_subscriber"], pub)
    acl.allow(who, "egress", ["put", "delete"], pub)
    acl.allow(who, "ingress", ["query"], queryables)
    acl.allow(who, "egress", ["reply", "declare_queryable"], queryables)
    acl.allow(who, "ingress", ["declare_liveliness_subscriber", "liveliness_query"], liveliness)
    acl.allow(who, "egress", ["liveliness_token", "reply"], liveliness)


def _feed(acl: _Acl, who: str, puts: Iterable[str] = (), queryables: Iterable[str] = (),
          subscribes: Iterable[str] = ()) -> None:
    """``who`` may put ``puts`` to this side's subscribers, declare the queryables ``queryables``
    (and answer this side's queries there), receive this side's puts on ``subscribes``."""
    puts, queryables, subscribes = list(puts), list(queryables), list(subscribes)
    acl.allow(who, "ingress", ["put"], puts)
    acl.allow(who, "egress", ["declare_subscriber"], puts)
    acl.allow(who, "ingress", ["declare_queryable", "reply"], queryables)
    acl.allow(who, "egress", ["query"], queryables)
    acl.allow(who, "ingress", ["declare_subscriber"], subscribes)
    acl.allow(who, "egress", ["put"], subscribes)


def _world_grants(acl: _Acl, plan: Plan, rid: str) -> None:
    """What each node of the run may do on the world bus of RSU ``rid`` (at its world's peer, and at every
    namespace host's router): only the world publishes poses and truth, the links node only puts its link
    states, a CAV process subscribes and puts only its own CAVs' control and ego topics, the tap only
    subscribes."""
    name = pki.identity_name
    cav_procs = {pid: [plan.cavs[c] for c in ids] for pid, ids in plan.cav_processes.items()}
    _serve(acl, name("rsu", rid), pub=[K.truth(rid)])
    _serve(acl, name("links", "links"), pub=[K.cavs(rid)])
    # the links node's link states (links_node, link_states): its links of this twin, and their
    # ROS 2 tokens; only the links node may put there
    here = [ln.name for ln in plan.links if link_world(plan, ln.name) == rid]
    _feed(acl, name("links", "links"), puts=[K.link_state(n) for n in here])
    acl.allow(name("links", "links"), "ingress", ["liveliness_token"], [_ego_tokens_key(n) for n in here])
    for pid, cavs in cav_procs.items():
        mine = [c for c in cavs if c.rsu == rid]
        if mine:
            _serve(acl, name("cav", pid), pub=[K.truth(rid), K.cavs(rid)])
            _feed(acl, name("cav", pid), puts=[f"ldt/world/{rid}/control/{c.id}" for c in mine]
                  + [k for c in mine for k in _ego_keys(c.id)])
            # its ROS 2 node's liveliness tokens (ros2_pub): under its own node name only
            acl.allow(name("cav", pid), "ingress", ["liveliness_token"], [_ego_tokens_key(c.id) for c in mine])
    # the bus tap (tap_node): subscribes to all of this twin, the CAVs' ego topics, the ROS 2
    # tokens; it cannot put, reply or declare anything
    _serve(acl, name("tap", "tap"), pub=[K.truth(rid), K.cavs(rid), _ego_key("truth", rid),
                                         *[k for c in plan.cavs.values() if c.rsu == rid for k in _ego_keys(c.id)],
                                         *[K.link_state(n) for n in here]],
           liveliness=[_ros2_tokens_key()])


def _trusted(acl: _Acl, who: str) -> None:
    """``who`` may send and receive every kind of message on every key: a router of the run's hosts, or
    a world behind one (the infrastructure of the world bus, never a node that a hostile process can
    reach with another node's credentials: its certificate and password are its own)."""
    acl.allow(who, "ingress", sorted(_MSG), ["**"])
    acl.allow(who, "egress", sorted(_MSG), ["**"])


def _host_of(plan: Plan, node: str) -> str | None:
    """The namespace host that node process ``node`` is on (None: a run on one host)."""
    return next((h for h, hp in plan.hosts.items() if node in hp.nodes), None)


def access_control(plan: Plan, role: str, node_id: str) -> dict[str, Any] | None:
    """zenoh's ``access_control`` for the listening session of node (role, id), default deny: who
    of the run may do what there. Only the world publishes poses and truth, only an RSU publishes
    CP and answers agent and probe queries on its own keys, only the cloud publishes plans; a CAV
    subscribes and queries (and puts its own control to the world, in closed loop). A CAV process
    queries only the keys of the CAVs it hosts (``K.probe_start``, ``K.agents_for``), at the RSU and
    at the cloud: with one CAV's credentials nobody can ask in another CAV's name, so the RSU's
    bounds per CAV hold (``nodes.limits``). On namespace hosts (``Plan.hosts``) a host's ``router``
    enforces each world's grants on whoever attaches to it, and trusts only the other routers and its
    host's worlds (``_trusted``); a world trusts its host's router. None for the roles that only open
    clients (links, CAVs)."""
    name = pki.identity_name
    acl = _Acl()
    cav_procs = {pid: [plan.cavs[c] for c in ids] for pid, ids in plan.cav_processes.items()}
    if role == "world":
        rid = node_id.removeprefix("world-")
        _world_grants(acl, plan, rid)
        host = _host_of(plan, node_id)
        if host is not None:  # namespace hosts: the world's bus reaches it through its host's router
            _trusted(acl, name("router", host))
    elif role == "router":
        # a namespace host's router (testbed.nodes.hosts) carries every world's bus: whoever attaches to
        # it gets exactly the grants each world gives that node, so a rule holds at whichever router a
        # client reaches; the other routers and the worlds of this host are the bus's own infrastructure,
        # and what they forward was checked where it entered (at the router its sender attached to)
        if node_id not in plan.hosts:
            raise ValueError(f"router {node_id!r}: not a host of this run ({', '.join(plan.hosts) or 'none'})")
        for rid in plan.rsus:
            _world_grants(acl, plan, rid)
        for other in plan.hosts:
            if other != node_id:
                _trusted(acl, name("router", other))
        for rid in plan.rsus:
            if _host_of(plan, f"world-{rid}") == node_id:
                _trusted(acl, name("world", f"world-{rid}"))
    elif role == "rsu":
        rid = node_id
        agents = K.agents(rid) + "/**"
        for pid, cavs in cav_procs.items():
            mine = [c for c in cavs if c.rsu == rid]
            if mine:
                probes = [K.probe_data(rid, c.id) for c in mine]
                # cp.encoding ros2: CP on rmw_zenoh's key, and the RSU's ROS 2 liveliness tokens
                ros2 = plan.cp.encoding == "ros2"
                ros2_cp = [K.cp_ros2(rid)] if ros2 else []
                ros2_lv = [_ros2_tokens_key()] if ros2 else []
                # its own CAVs' keys only: a query in another CAV's name is denied here
                asks = [k for c in mine for k in (K.agents_for(rid, c.id) + "/**", K.probe_start(rid, c.id))]
                _serve(acl, name("cav", pid), pub=[K.cp(rid), K.cp_direct(rid), *ros2_cp, *probes],
                       queryables=asks, liveliness=[K.alive(rid), *ros2_lv])
        ros2 = plan.cp.encoding == "ros2"  # the bus tap (tap_node): this RSU's CP, subscribe only
        _serve(acl, name("tap", "tap"), pub=[K.cp_for(rid, plan.cp.encoding)],
               liveliness=[K.alive(rid), *([_ros2_tokens_key()] if ros2 else [])])
        # the session to the cloud router: agents for the CAVs' cellular fallback, the cloud's plans
        acl.allow(name("cloud", "cloud"), "egress", ["declare_queryable", "reply"], [agents])
        acl.allow(name("cloud", "cloud"), "ingress", ["query"], [agents])
        acl.allow(name("cloud", "cloud"), "ingress", ["put"], [K.plan(rid)])
        acl.allow(name("cloud", "cloud"), "egress", ["declare_subscriber"], [K.plan(rid)])
    elif role == "cloud":
        for rid in plan.rsus:
            _feed(acl, name("rsu", rid), queryables=[K.agents(rid) + "/**"], subscribes=[K.plan(rid)])
        for pid, cavs in cav_procs.items():
            _serve(acl, name("cav", pid), queryables=sorted({K.agents_for(c.rsu, c.id) + "/**" for c in cavs}))
    else:
        return None
    return acl.config()


def _ros2_tokens_key() -> str:
    from testbed.nodes.cp_message import ros2_tokens_key

    return ros2_tokens_key()


def _ego_key(kind: str, entity: str) -> str:
    """rmw_zenoh's key of a CAV's or world's ROS 2 topic (``testbed.messages.ego``)."""
    from testbed.messages import ego

    return ego.keyexpr(kind, entity)


def _ego_keys(cav: str) -> list[str]:
    from testbed.messages import ego

    return [ego.keyexpr(kind, cav) for kind in ego.CAV_TOPICS]


def _ego_tokens_key(cav: str) -> str:
    from testbed.messages import ego

    return ego.tokens_key(cav)


def stage_bus(plan: Plan, secrets: pki.RunSecrets | pki.MemorySecrets, valid_s: float,
              extra: Iterable[tuple[str, str]] = ()) -> Plan:
    """The plan with its secrets folder (none for ``pki.MemorySecrets``: the nodes get theirs over a
    socket) and, on a closed bus, every node's credentials issued (certificates to ``RUN/keys/bus``).
    ``extra``: more (role, id) identities (tests)."""
    plan = dataclasses.replace(plan, secrets_dir=None if secrets.dir is None else str(secrets.dir))
    if plan.bus.mode != "closed":
        return plan
    certs = Path(plan.run_dir) / "keys" / "bus"
    ids = pki.node_identities(plan) + list(extra)
    admits = {}
    for role, node_id in ids:
        acl = access_control(plan, role, node_id) or {"subjects": []}
        admits[pki.identity_name(role, node_id)] = {u for subj in acl["subjects"] for u in subj.get("usernames", ())}
    # a namespace host's router is reached at the router address of its LAN (its nodes), at its own LAN
    # address and at its backbone address (the other routers): its certificate alone names them
    routers = {pki.identity_name("router", h): _router_addresses(hp) for h, hp in plan.hosts.items()}
    pki.issue([pki.identity_name(r, i) for r, i in ids], secrets, certs, valid_s, admits,
              addresses=run_addresses(plan), own_addresses=routers)
    return dataclasses.replace(plan, bus=dataclasses.replace(plan.bus, certs=str(certs)))


def _router_addresses(hp) -> list[str]:  # noqa: ANN001 - a runs.plan.HostPlan
    return [ROUTER_ADDR, hp.router_addr, hp.backbone_addr]


def peer(listen: Iterable[str], connect: Iterable[str] = (), lowlatency: bool = False) -> zenoh.Session:
    """A peer that listens only where told, scouts nothing and gossips nothing.

    ``lowlatency``: offer the low-latency transport to the sessions that ask for it too."""
    return zenoh.open(_config("peer", listen, connect, lowlatency))


def router(listen: Iterable[str], connect: Iterable[str] = ()) -> zenoh.Session:
    """A router that listens where told; ``connect``: endpoints it keeps trying (other routers, a peer not
    up yet: every 0.1-0.5 s, so that a namespace host's router meets its world as soon as it listens)."""
    c = _config("router", listen, connect)
    if connect:
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                    "period_increase_factor": 1.5}))
    return zenoh.open(c)


def client_via(endpoint_: str, timeout_ms: int = 2000, lowlatency: bool = False,
               max_message_bytes: int = RX_MAX_MESSAGE_BYTES) -> zenoh.Session:
    """A client session whose only path is ``endpoint_`` (a link relay's listen address).

    ``lowlatency``: ask for the low-latency transport (messages up to ``LOWLATENCY_MAX_BYTES``).
    ``max_message_bytes``: the largest message it reassembles (``RX_MAX_MESSAGE_BYTES``): a reply
    padded to hundreds of MB is dropped fragment by fragment instead of filling the CAV's memory
    before the transport's own reply cap (``ZenohTransport.fetch``'s ``max_bytes``) sees its length.
    Raises zenoh.ZError when it cannot connect (the link is down or the far end is not up)."""
    c = _config("client", (), [endpoint_], lowlatency)
    c.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
    c.insert_json5("connect/timeout_ms", str(int(timeout_ms)))
    c.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(c)


def start_closing(sessions: Iterable[zenoh.Session], name: str = "session-close") -> list[threading.Thread]:
    """Close each session on a daemon thread of its own, now: a node's stop must not wait on one.

    zenoh 1.10's close of a session whose peer is frozen or gone blocks for ~10 s
    (eclipse-zenoh/zenoh#2675), longer than the orchestrator's grace before SIGTERM; and a
    SIGTERM that lands inside zenoh's runtime can abort the process. Join with ``still_closing``."""
    def close(session: zenoh.Session) -> None:
        try:
            session.close()
        except Exception:  # noqa: BLE001 - the stop goes on
            pass

    threads = [threading.Thread(target=close, args=(s,), daemon=True, name=f"{name}-{i}")
               for i, s in enumerate(sessions)]
    for t in threads:
        t.start()
    return threads


def still_closing(threads: Iterable[threading.Thread], deadline: float) -> list[str]:
    """Wait for ``start_closing``'s threads until ``deadline`` (``time.monotonic``); the names of those
    still closing then (the node ends its process without them: ``os._exit``)."""
    threads = list(threads)
    for t in threads:
        t.join(timeout=max(0.0, deadline - time.monotonic()))
    return [t.name for t in threads if t.is_alive()]


def datagram_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for a stream that is stale once late (CP, the capacity probe): best effort,
    express (not held for batching), dropped rather than queued when the transport is congested."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                     reliability=zenoh.Reliability.BEST_EFFORT, express=True)


def endpoint(proto: str, port: int, host: str = "127.0.0.1", reliable_udp: bool = False) -> str:
    """``tcp/127.0.0.1:7447``; ``reliable_udp`` gives zenoh's QUIC-based ``udp/...?rel=1``."""
    return f"{proto}/{host}:{port}" + ("?rel=1" if reliable_udp else "")


# ----------------------------------------------------------------------------- ports

#: ports are handed out from here when the kernel's ephemeral range leaves room below it (see ``port_range``)
_PORTS_BELOW_EPHEMERAL = (10_000, 32_767)
#: where ``ldt`` processes of this user reserve ports; LDT_PORTS_FILE overrides it (tests)
PORTS_FILE_ENV = "LDT_PORTS_FILE"
PORT_RANGE_ENV = "LDT_PORT_RANGE"


def ports_file() -> Path:
    """The registry of reserved ports, shared by every ``ldt`` process of this user on this host."""
    env = os.environ.get(PORTS_FILE_ENV)
    return Path(env) if env else Path(tempfile.gettempdir()) / f"ldt-ports-{os.getuid()}.txt"


def port_range() -> tuple[int, int]:
    """The ports a plan draws from (inclusive): outside the kernel's ephemeral range, so that neither
    ``bind(0)`` nor an outgoing connection of any process takes a planned port before its node binds
    it (planning and binding are seconds apart: the worlds start first). ``LDT_PORT_RANGE=LO-HI``
    overrides it."""
    env = os.environ.get(PORT_RANGE_ENV)
    if env:
        try:
            lo, hi = (int(x) for x in env.split("-"))
        except ValueError:
            raise ValueError(f"{PORT_RANGE_ENV}={env!r}: expected LO-HI, e.g. 20000-29999") from None
        if not 1024 <= lo < hi <= 65535:
            raise ValueError(f"{PORT_RANGE_ENV}={env!r}: allowed 1024 <= LO < HI <= 65535")
        return lo, hi
    try:
        eph_lo, eph_hi = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        eph_lo, eph_hi = 32_768, 60_999  # Linux's default
    lo, hi = _PORTS_BELOW_EPHEMERAL
    if eph_lo - 1 - lo >= 2_000:
        return lo, min(hi, eph_lo - 1)
    return eph_hi + 1, 65_535  # an ephemeral range that starts low: above it


def _owner_alive(pid: int, start: int, cache: dict[int, int | None]) -> bool:
    if pid not in cache:
        cache[pid] = _proc_start(pid)
    return cache[pid] == start


def _bindable(port: int) -> bool:
    """Nobody holds ``port`` on loopback, TCP or UDP (a plan uses each number once, for either);
    without SO_REUSEADDR, so a port in TIME_WAIT counts as taken too."""
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


class _Registry:
    """``pid start port port ...`` lines (one per owner) in ``ports_file()``, read and rewritten in
    place under an exclusive ``flock`` of the file: two processes never reserve the same port. Lines
    of dead owners are dropped on each pass, so a ``kill -9``'d run gives its ports back without
    anyone releasing them."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> dict[int, tuple[int, int]]:
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        entries: dict[int, tuple[int, int]] = {}
        alive: dict[int, int | None] = {}
        with os.fdopen(os.dup(self._fd), "rb") as fh:
            text = fh.read().decode("ascii", errors="replace")
        for line in text.splitlines():
            try:
                pid, start, *ports = (int(x) for x in line.split())
            except ValueError:
                continue
            if _owner_alive(pid, start, alive):
                entries.update(dict.fromkeys(ports, (pid, start)))
        self.entries = entries
        return entries

    def __exit__(self, exc_type, exc, tb) -> None:  # noqa: ANN001
        try:
            if exc_type is None:  # one write in place, under the lock: cheaper than a rename (docs/nodes.md)
                owners: dict[tuple[int, int], list[str]] = {}
                for port, owner in self.entries.items():
                    owners.setdefault(owner, []).append(str(port))
                data = "".join(f"{pid} {st} {' '.join(ps)}\n" for (pid, st), ps in owners.items()).encode()
                os.pwrite(self._fd, data, 0)
                os.ftruncate(self._fd, len(data))
        finally:
            os.close(self._fd)  # closing drops the lock


def reserve_ports(n: int) -> list[int]:
    """``n`` distinct loopback ports, each free now for TCP and UDP and reserved host-wide for this
    process until ``release_ports`` (or until it exits): concurrent plans, in any ``ldt`` process of
    this user, never share a port. Ports are drawn at random from ``port_range()``."""
    me = os.getpid()
    start = _proc_start(me)
    if start is None:  # no /proc: this process only, as well as it can (bind(0) and remember)
        return [_free_port_without_registry() for _ in range(n)]
    lo, hi = port_range()
    rng = random.Random(int.from_bytes(os.urandom(8), "little"))
    out: list[int] = []
    with _Registry(ports_file()) as entries:
        tries = 0
        while len(out) < n:
            tries += 1
            if tries > 20 * n + (hi - lo):
                raise OSError(f"no free loopback port in {lo}-{hi}: {len(entries)} are reserved "
                              f"({ports_file()})")
            port = rng.randint(lo, hi)
            if port in entries or not _bindable(port):
                continue
            entries[port] = (me, start)
            out.append(port)
    return out


def release_ports(ports: Iterable[int]) -> None:
    """Give back ports this process reserved (others' reservations are left as they are)."""
    ports = set(ports)
    if not ports or _proc_start(os.getpid()) is None:
        return
    me = os.getpid()
    with _Registry(ports_file()) as entries:
        for p in ports:
            if entries.get(p, (None,))[0] == me:
                del entries[p]


_HANDED_OUT: set[int] = set()


def _free_port_without_registry(kind: int = socket.SOCK_STREAM) -> int:
    for _ in range(1000):
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port
    raise OSError("no free loopback port found in 1000 tries")


_POOL: list[int] = []
#: ports ``free_port`` reserves per pass of the registry (a plan takes 10-20)
POOL_PORTS = 16


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """One loopback port, free for TCP and UDP now and reserved for this process (``reserve_ports``;
    ``POOL_PORTS`` at a time, each checked again when handed out).

    ``kind`` is kept for the callers that name it: every port is checked for both."""
    while True:
        if not _POOL:
            _POOL.extend(reserve_ports(POOL_PORTS))
        port = _POOL.pop()
        if _bindable(port):
            return port
        release_ports([port])  # taken since it was reserved (by something that is not ldt)


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)
