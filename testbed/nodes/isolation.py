"""``ldt run --isolation netns``: every node in a network namespace of its own, every radio a real interface.

With the default isolation (``relays``) the nodes share the host's loopback and reach each other
through the links process's socket relays (``testbed.net.runtime``). With ``netns`` each node
process (each world, the links process, the cloud, each RSU, each CAV process) runs in a network
namespace of its own, made by the orchestrator (``testbed.net.shell.namespaces``), and:

* each emulated link is a pair of TUN devices, one in each namespace it joins: a CAV's ``wifi``,
  ``mmwave`` and ``cellular`` in the CAV's namespace, their far ends (``<cav>-wifi``, ...) in the
  RSU's or the cloud's; an RSU's ``backhaul`` to the cloud. The links process holds the devices'
  descriptors and moves every IP packet between them through the link's model
  (``testbed.net.shell.forwarder``, the same ``testbed.net.link.Link`` as the relays), following the
  CAV's distance and the outages as it does for the relays; per-packet log, pcap and
  ``link_timing`` rows as for the relays. zenoh's UDP and TCP then meet the emulated loss, queue
  and rate in the kernel, and TCP recovers from a loss as TCP does (docs/links.md, "Real TCP
  under loss": the relays' TCP model does not);
* the devices are point to point, a /30 of ``LINK_SPACE`` per link (far end .1, CAV end .2): a CAV
  reaches its RSU's CP and agents only at its wifi or mmwave link's far end, and the cloud only at
  its cellular link's; no namespace has a default route, so a flow has no path around its link;
* a harness network (``HARNESS_SPACE``, veth wires on a bridge in the namespace ``hub``) carries
  what is not V2I traffic: the world bus (every node reads the simulator there) and the first
  CAV's direct mirror (``cp.direct_mirror``, the unemulated reference path, by design around the
  link), and the bus tap's subscriptions (``ldt run --mcap``: the tap has a namespace on the
  harness and no link). Each node has one harness address;
* with the scenario's ``hosts`` the nodes are on a few namespace hosts instead of one harness
  bridge: each host's LAN, its zenoh router, the routers on a backbone, the world bus through them
  (``testbed.nodes.hosts``); the links stay where they are, at each CAV's side;
* servers listen on ``0.0.0.0`` (a reply leaves by the route to its client: the link it came in on);
  on a closed bus every certificate also names the run's addresses (``bus.stage_bus``).

Nothing outlives ``ldt run``, even after a ``kill -9``: the namespaces are held only by the
orchestrator's descriptors and by the node processes in them (which die with it), the TUN devices
only by the links process's descriptors, and no device is made in the host's own namespace.
TUN offloads are off (``OFFLOAD``): every packet the kernel hands over is one row of the link's
log, so the devices' own counters can be held against the log (the test does).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

from testbed.errors import UserError
from testbed.nodes.netns_plan import HARNESS_SPACE, make_network, plan_hosts
from testbed.runs.plan import ROUTER_ADDR, LinkPlan, Plan, TunPlan

__all__ = ["ISOLATION_MODES", "isolate_plan", "NetnsRun", "TUN_FDS_ENV", "missing_privileges", "tun_fds",
           "harness_endpoint"]

#: ``ldt run --isolation``: socket relays on loopback (default, no root) or network namespaces (root)
ISOLATION_MODES = ("relays", "netns")
#: the links' point-to-point blocks, a /30 each
LINK_SPACE = ipaddress.IPv4Network("10.202.0.0/16")
HUB = "hub"
#: the harness device in every node namespace
HARNESS_DEVICE = "h0"
#: TSO/checksum offload on the run's TUN devices: off, so that a packet the kernel sends is a row of the log
OFFLOAD = False
#: the links process finds its TUN descriptors here: JSON {link: [inside fd, outside fd]}
TUN_FDS_ENV = "LDT_LINK_TUN_FDS"
_ENDPOINT = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>[^:/]+):(?P<port>\d+)(?P<rest>.*)$")


def missing_privileges() -> str | None:
    """Why ``--isolation netns`` cannot run here, in one line; None when it can."""
    from testbed.net.shell.namespaces import missing_privileges as why

    reason = why()
    return None if reason is None else f"--isolation netns: {reason}"


def node_ids(plan: Plan, tap: bool = False) -> list[str]:
    """Every node process of the plan, in the orchestrator's start order: each gets a namespace
    (``tap``: the bus tap too, last, so that the others' harness addresses stay as they are)."""
    return [*(f"world-{rid}" for rid in plan.rsus), "links", "cloud", *plan.rsus, *plan.cav_processes,
            *(["tap"] if tap else [])]


def harness_endpoint(plan: Plan, node: str, ep: str) -> str:
    """``ep`` (a server's endpoint, e.g. one it listens on at 0.0.0.0) at ``node``'s harness address:
    how a node that has no link to it reaches it around the emulated links (the bus tap, the world bus)."""
    return _endpoint(ep, plan.namespaces[node])


def _endpoint(ep: str, host: str | None = None, port: int | None = None) -> str:
    m = _ENDPOINT.match(ep)
    if m is None:
        raise ValueError(f"endpoint {ep!r}: not proto/host:port")
    return f"{m['proto']}/{host or m['host']}:{port if port is not None else m['port']}{m['rest']}"


def _port(ep: str) -> int:
    m = _ENDPOINT.match(ep)
    if m is None:
        raise ValueError(f"endpoint {ep!r}: not proto/host:port")
    return int(m["port"])


#: a role's short name, where ``<owner>-<role>`` is longer than a device name may be
_SHORT = {"wifi": "wifi", "mmwave": "mmw", "cellular": "cell", "backhaul": "bh"}


def _device(owner: str | None, role: str, fallback: str) -> str:
    """``role`` alone (``owner`` None), else ``<owner>-<role>``, else ``<owner>-<short role>``, else
    ``fallback``: the first that fits IFNAMSIZ."""
    names = [role] if owner is None else [f"{owner}-{role}", f"{owner}-{_SHORT.get(role, role)}"]
    return next((n for n in names if len(n) <= 15), fallback)


def isolate_plan(plan: Plan, tap: bool = False, hosts: Mapping[str, tuple[str, ...]] | None = None) -> Plan:
    """The plan for ``--isolation netns`` (pure: nothing is made here): each link's TUN devices and
    addresses (``LinkPlan.tun``), each node's harness address (``Plan.namespaces``), and every
    endpoint moved off loopback: a client connects to its link's far end at the server's own port
    (what the relay targeted), a server listens on 0.0.0.0, the world bus and the direct mirror
    are on the harness. ``tap``: the run has a bus tap (``ldt run --mcap``), which gets a namespace
    on the harness and no link (``tap_node.rsu_endpoint``). ``hosts`` (the scenario's): the nodes on
    namespace hosts (``Plan.hosts``), each node's world session to its own host's router
    (``testbed.nodes.hosts``)."""
    ids = node_ids(plan, tap)
    host_plans: dict = {}
    if hosts:
        host_plans, harness = plan_hosts(hosts, ids, plan.cav_processes, list(plan.rsus),
                                         {rid: _endpoint(r.world_listen, "0.0.0.0") for rid, r in plan.rsus.items()})
    else:
        if len(ids) + 1 >= HARNESS_SPACE.num_addresses - 2:
            raise UserError(f"--isolation netns: {len(ids)} nodes do not fit {HARNESS_SPACE}")
        harness = {node: str(HARNESS_SPACE.network_address + 1 + k) for k, node in enumerate(ids)}
    process_of = {cav: pid for pid, cavs in plan.cav_processes.items() for cav in cavs}
    blocks = LINK_SPACE.subnets(new_prefix=30)
    links: list[LinkPlan] = []
    #: a relay's listen port -> (its link's far end, the server port it targeted)
    moved: dict[int, tuple[str, int]] = {}
    for k, lk in enumerate(plan.links):
        block = next(blocks, None)
        if block is None:
            raise UserError(f"--isolation netns: {len(plan.links)} links do not fit {LINK_SPACE}")
        owner, role = lk.name.rsplit(".", 1)
        if role == "backhaul":
            inside_ns, outside_ns = owner, "cloud"
        else:
            inside_ns = process_of[owner]
            outside_ns = "cloud" if role == "cellular" else plan.cavs[owner].rsu
        shared = role != "backhaul" and len(plan.cav_processes[inside_ns]) > 1
        inside_dev = _device(owner if shared else None, role, f"l{k}i")
        outside_dev = _device(owner, role, f"l{k}o")
        tun = TunPlan(inside_ns=inside_ns, outside_ns=outside_ns, inside_dev=inside_dev, outside_dev=outside_dev,
                      inside_addr=str(block.network_address + 2), outside_addr=str(block.network_address + 1))
        links.append(dataclasses.replace(lk, tun=tun))
        for listen, target in (*lk.udp, *lk.tcp):
            moved[int(listen.rsplit(":", 1)[1])] = (tun.outside_addr, int(target.rsplit(":", 1)[1]))

    def client(ep: str) -> str:
        far, port = moved[_port(ep)]
        return _endpoint(ep, far, port)

    rsus = {}
    for rid, r in plan.rsus.items():
        if host_plans:  # every node's world session goes to its own host's router, at the world's port
            world = _endpoint(r.world_connect, ROUTER_ADDR)
        else:
            world = _endpoint(r.world_connect, harness[f"world-{rid}"])
        rsus[rid] = dataclasses.replace(
            r, world_listen=_endpoint(r.world_listen, "0.0.0.0"), world_connect=world,
            cp_listen=_endpoint(r.cp_listen, "0.0.0.0"), agents_listen=_endpoint(r.agents_listen, "0.0.0.0"),
            direct_listen=_endpoint(r.direct_listen, "0.0.0.0"),
            quic_listen=_endpoint(r.quic_listen, "0.0.0.0") if r.quic_listen else None,
            backhaul_connect=client(r.backhaul_connect))
    cavs = {}
    for cid, c in plan.cavs.items():
        direct = None
        if c.direct_connect:
            direct = _endpoint(c.direct_connect, harness[c.rsu])
        cavs[cid] = dataclasses.replace(
            c, wifi_connect=client(c.wifi_connect), wifi_tcp_connect=client(c.wifi_tcp_connect),
            mmwave_connect=client(c.mmwave_connect), cellular_connect=client(c.cellular_connect),
            direct_connect=direct)
    return dataclasses.replace(plan, rsus=rsus, cavs=cavs, links=tuple(links),
                               cloud_listen=_endpoint(plan.cloud_listen, "0.0.0.0"), isolation="netns",
                               namespaces=harness, hosts=host_plans)


def run_addresses(plan: Plan) -> list[str]:
    """The addresses the run's servers are reached at (a closed bus's certificates name them)."""
    out = set(plan.namespaces.values())
    for lk in plan.links:
        if lk.tun is not None:
            out.add(lk.tun.outside_addr)
    return sorted(out, key=ipaddress.IPv4Address)


@dataclass
class NetnsRun:
    """The namespaces, harness and TUN devices of one isolated run, made from its plan (``make``)."""

    plan: Plan
    ns: object = None
    pairs: dict = field(default_factory=dict)

    @classmethod
    def make(cls, plan: Plan) -> NetnsRun:
        """Every namespace, the harness and each link's TUN pair. On any failure what was made goes."""
        from testbed.net.shell.namespaces import NamespaceSet

        why = missing_privileges()
        if why:
            raise UserError(why)
        run = cls(plan, NamespaceSet())
        try:
            for node in plan.namespaces:
                run.ns.add(node)
            if plan.hosts:  # a LAN per namespace host, its router's namespace, the backbone between them
                make_network(run.ns, plan.hosts, plan.namespaces, HARNESS_DEVICE)
            else:
                run.ns.bridge(HUB, {n: a for n, a in plan.namespaces.items()}, HARNESS_SPACE.prefixlen,
                              HARNESS_DEVICE)
            for lk in plan.links:
                t = lk.tun
                profile = plan.link_profile(lk.name)
                run.pairs[lk.name] = run.ns.tun_pair(
                    lk.name, t.inside_ns, t.outside_ns, t.inside_dev, t.outside_dev,
                    ipaddress.IPv4Network(f"{t.outside_addr}/30", strict=False),
                    mtu=(profile.up.mtu, profile.down.mtu), offload=OFFLOAD)
        except BaseException:
            run.close()
            raise
        return run

    def argv(self, node_id: str, argv: list[str]) -> tuple[list[str], tuple[int, ...], dict[str, str]]:
        """Node ``node_id``'s command line in its namespace, the descriptors it must get (``pass_fds``)
        and its extra environment (the links process: its TUN descriptors)."""
        wrapped, ns_fd = self.ns.enter_argv(node_id, argv)
        if node_id != "links":
            return wrapped, (ns_fd,), {}
        fds = {name: [p.inside_fd, p.outside_fd] for name, p in self.pairs.items()}
        return wrapped, (ns_fd, *(fd for pair in fds.values() for fd in pair)), {TUN_FDS_ENV: json.dumps(fds)}

    def handed_over(self) -> None:
        """The links process holds the TUN devices now: the orchestrator's copies close (the devices
        then go with that process)."""
        self.ns.handed_over([fd for p in self.pairs.values() for fd in (p.inside_fd, p.outside_fd)])

    def snapshot(self) -> dict:
        """Each namespace's devices with their counters and its routes (run.json's ``isolation``); with
        namespace hosts, each host's namespace too (its backbone wire's counters)."""
        out = {}
        for node in [*self.plan.namespaces, *(hp.namespace for hp in self.plan.hosts.values())]:
            try:
                out[node] = {"devices": self.ns.devices(node), "routes": self.ns.routes(node)}
            except OSError as exc:
                out[node] = {"error": str(exc)}
        return out

    def meta(self) -> dict:
        """run.json's ``isolation``: the mode, each node's harness address and namespace inode, the links'
        devices and addresses."""
        return {"mode": "netns", "harness": dict(self.plan.namespaces),
                "namespace_inodes": self.ns.inodes(),
                "links": {lk.name: dataclasses.asdict(lk.tun) for lk in self.plan.links}}

    def close(self) -> None:
        if self.ns is not None:
            self.ns.close()


def tun_fds(environ: dict[str, str] | os._Environ = os.environ) -> dict[str, tuple[int, int]]:
    """The links process's TUN descriptors per link (``TUN_FDS_ENV``); {} with the socket relays."""
    text = environ.get(TUN_FDS_ENV, "")
    if not text:
        return {}
    try:
        data = json.loads(text)
        return {str(name): (int(fds[0]), int(fds[1])) for name, fds in data.items()}
    except (ValueError, TypeError, KeyError, IndexError) as exc:
        raise UserError(f"${TUN_FDS_ENV}: not {{link: [fd, fd]}} ({exc})") from None


def tun_link(spec: LinkPlan, profile, links_dir, reactor, pcap: bool):
    """The links process's side of link ``spec`` under ``--isolation netns``: its TUN pair (the
    descriptors ``ldt run`` handed over) forwarded through the link's model on the shared reactor,
    with its packet log and pcap as a relay has them; it stands where a ``LinkRelay`` stands
    (``start``, ``link``, ``counters``, ``timing_rows``, ``LinkRelay.stop_all``)."""
    from testbed.net.shell.forwarder import ShellLink

    fds = tun_fds()
    if spec.name not in fds:
        raise UserError(f"link {spec.name}: planned on TUN devices, but ldt run handed this process none "
                        f"(${TUN_FDS_ENV})")
    inside, outside = fds[spec.name]
    return ShellLink(profile, inside, outside, seed=spec.seed, log_path=links_dir / f"{spec.name}.parquet",
                     pcap_path=links_dir / f"{spec.name}.pcap" if pcap else None, reactor=reactor, vnet=OFFLOAD)
