"""The addresses of an ``--isolation netns`` run: the harness, the namespace hosts' LANs, the backbone.

Pure planning, apart from ``make_network``, which wires what was planned into a namespace set: no bus,
no process. ``testbed.nodes.isolation`` plans a run's namespaces with it, ``testbed.nodes.hosts`` starts
the routers on what it planned; keeping the plan here lets both import it at the top (``hosts`` imports
the bus, and the bus asks ``isolation`` for the servers' addresses).
"""

from __future__ import annotations

import ipaddress
from collections.abc import Mapping

from testbed.errors import UserError
from testbed.runs.plan import ROUTER_ADDR, HostPlan

__all__ = ["HARNESS_SPACE", "BACKBONE_SPACE", "BACKBONE_NS", "BACKBONE_DEVICE", "BACKBONE_PORT", "MAX_HOSTS",
           "host_namespace", "lan", "plan_hosts", "make_network"]

#: the harness network: one address per node namespace (on the bridge in the namespace ``hub``), or,
#: with namespace hosts, one /24 of it per host's LAN
HARNESS_SPACE = ipaddress.IPv4Network("10.201.0.0/16")
#: the backbone between the hosts' namespaces
BACKBONE_SPACE = ipaddress.IPv4Network("10.203.0.0/24")
BACKBONE_NS = "backbone"
BACKBONE_DEVICE = "bb0"
#: the port the routers meet on over the backbone (inside the namespaces: no host port is taken)
BACKBONE_PORT = 7447
MAX_HOSTS = 16


def host_namespace(host: str) -> str:
    return f"host-{host}"


def lan(k: int) -> ipaddress.IPv4Network:
    """Host number ``k`` (0-based)'s LAN: 10.201.(k+1).0/24."""
    return ipaddress.IPv4Network(f"{HARNESS_SPACE.network_address + 256 * (k + 1)}/24")


def plan_hosts(hosts: Mapping[str, tuple[str, ...]], node_ids: list[str], cav_processes: Mapping[str, tuple[str, ...]],
               rsu_ids: list[str], world_listen: Mapping[str, str]) -> tuple[dict[str, HostPlan], dict[str, str]]:
    """Each host's plan and each node's harness address (pure). ``hosts``: host -> the scenario's names
    of its nodes (``world-<rsu>``, ``links``, ``cloud``, an RSU id, a CAV id; the rest go to the first
    host); ``world_listen``: RSU id -> its world's listen endpoint (``proto/0.0.0.0:port``).
    A CAV process's CAVs must share a host (they share a namespace)."""
    names = list(hosts)
    if not names:
        raise ValueError("no hosts")
    if len(names) > MAX_HOSTS:
        raise UserError(f"hosts: {len(names)} hosts; at most {MAX_HOSTS}")
    process_of = {cav: pid for pid, cavs in cav_processes.items() for cav in cavs}
    place: dict[str, str] = {}
    for h in names:
        for n in hosts[h]:
            node = process_of.get(n, n)
            if node not in node_ids:
                raise UserError(f"hosts.{h}: {n!r} is not a node of this run (one of world-<rsu>, links, cloud, "
                                f"an RSU id, a CAV id)")
            if place.get(node, h) != h:
                raise UserError(f"hosts.{h}: {n!r} shares the process {node} with a CAV on host {place[node]} "
                                f"(cavs_per_process); put them on one host")
            place[node] = h
    for node in node_ids:
        place.setdefault(node, names[0])
    out: dict[str, HostPlan] = {}
    addresses: dict[str, str] = {}
    world_ports = {rid: world_listen[rid].split("/", 1)[0] + ":" + world_listen[rid].rsplit(":", 1)[1]
                   for rid in rsu_ids}
    # the backbone speaks what the world bus speaks: tls/ on a closed bus (mutual TLS, as every TCP
    # endpoint of it), tcp/ on an open one
    stream = next((pp.split(":")[0] for pp in world_ports.values()), "tcp")
    for k, h in enumerate(names):
        net = lan(k)
        mine = [n for n in node_ids if place[n] == h]
        if len(mine) > net.num_addresses - 3:
            raise UserError(f"hosts.{h}: {len(mine)} nodes do not fit its LAN {net}")
        for i, n in enumerate(mine):
            addresses[n] = str(net.network_address + 1 + i)
        router = str(net.broadcast_address - 1)
        backbone = str(BACKBONE_SPACE.network_address + 1 + k)
        listen = [f"{stream}/0.0.0.0:{BACKBONE_PORT}"]
        listen += [f"{pp.split(':')[0]}/0.0.0.0:{pp.split(':')[1]}" for pp in world_ports.values()]
        connect = [f"{stream}/{BACKBONE_SPACE.network_address + 1 + j}:{BACKBONE_PORT}" for j in range(k)]
        # the router of a world's host connects to that world's peer, at the world's address on the LAN
        worlds = [rid for rid in rsu_ids if place[f"world-{rid}"] == h]
        out[h] = HostPlan(nodes=tuple(mine), namespace=host_namespace(h), lan=str(net), router_addr=router,
                          backbone_addr=backbone, listen=tuple(listen), connect=tuple(connect),
                          worlds=tuple(f"{world_ports[rid].split(':')[0]}/{addresses[f'world-{rid}']}:"
                                       f"{world_ports[rid].split(':')[1]}" for rid in worlds))
    return out, addresses


def make_network(ns, hosts: Mapping[str, HostPlan], harness: Mapping[str, str], device: str) -> None:
    """In the namespace set ``ns`` (the node namespaces made already): each host's namespace with its
    LAN bridge to its nodes (their ``device``), the router address, IP forwarding and the routes to the
    other hosts' LANs over the backbone; the backbone bridge to every host's namespace."""
    for hp in hosts.values():
        net = ipaddress.IPv4Network(hp.lan)
        ns.add(hp.namespace)
        ns.bridge(hp.namespace, {n: harness[n] for n in hp.nodes}, net.prefixlen, device)
        ns.address(hp.namespace, "br0", hp.router_addr, net.prefixlen)
        ns.address(hp.namespace, "br0", ROUTER_ADDR, 32)
        ns.forwarding(hp.namespace)
        for n in hp.nodes:  # the other hosts' LANs and the router address: through this host's router
            ns.add_route(n, str(HARNESS_SPACE), device, gateway=hp.router_addr)
    ns.bridge(BACKBONE_NS, {hp.namespace: hp.backbone_addr for hp in hosts.values()}, BACKBONE_SPACE.prefixlen,
              BACKBONE_DEVICE)
    for h, hp in hosts.items():
        for other, op in hosts.items():
            if other != h:
                ns.add_route(hp.namespace, op.lan, BACKBONE_DEVICE, gateway=op.backbone_addr)
