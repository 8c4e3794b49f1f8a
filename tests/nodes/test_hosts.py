"""A run's nodes across namespace hosts (testbed.nodes.hosts): the scenario's ``hosts`` validated on load, the
plan's LANs, routers and backbone, the NTP-style clock offset, and (``-m slow``) one real run over two hosts.

The pure tests make nothing. The run test needs root, /dev/net/tun and namespaces (skipped with the reason
where missing) and is a real-time run of its own (~40-60 s here): it is marked slow, deselected by default.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import re
import socket
import time
from pathlib import Path

import pytest

from testbed.errors import UserError
from testbed.nodes import bus, hosts, isolation, netns_plan
from testbed.nodes.orchestrator import make_plan, plan_ports, run_scenario
from testbed.runs.plan import ROUTER_ADDR, Plan
from testbed.runs.scenario import parse_scenario

BASE = {"name": "x", "rsus": [{"id": "rsu-1", "intersection": 1}],
        "cavs": [{"id": "cav-1", "rsu": "rsu-1", "direction": "right"},
                 {"id": "cav-2", "rsu": "rsu-1", "direction": "right"}],
        "security": {"bus": "open"}}


def test_hosts_are_read_from_the_scenario_and_bad_ones_refused_naming_the_key() -> None:
    scn = parse_scenario({**BASE, "hosts": {"a": ["world-rsu-1", "rsu-1"], "b": ["cav-2"]}})
    assert scn.hosts == {"a": ("world-rsu-1", "rsu-1"), "b": ("cav-2",)}
    assert scn.isolation == "netns"  # hosts are namespaces: netns without being asked
    assert parse_scenario(BASE).hosts == {}
    bad = [({"a": ["cav-9"]}, "cav-9"), ({"a": ["cav-1"], "b": ["cav-1"]}, "already"),
           ({"Host_A": []}, "lowercase"), ({"toolongname": []}, "lowercase"), ([], "mapping"),
           ({"a": "cav-1"}, "list")]
    for value, word in bad:
        with pytest.raises(UserError, match=word) as err:
            parse_scenario({**BASE, "hosts": value}, "s.yaml")
        assert "s.yaml" in str(err.value) and "hosts" in str(err.value)
    with pytest.raises(UserError, match="isolation: netns"):
        parse_scenario({**BASE, "isolation": "relays", "hosts": {"a": []}}, "s.yaml")
    closed = {k: v for k, v in BASE.items() if k != "security"}  # the closed bus (the default) takes hosts too
    assert parse_scenario({**closed, "hosts": {"a": []}}, "s.yaml").bus == "closed"


def _plan(tmp_path: Path, data: dict) -> Plan:
    scn = parse_scenario(data)
    plan = make_plan(scn, tmp_path / "run")
    bus.release_ports(plan_ports(plan))
    return isolation.isolate_plan(plan, hosts=scn.hosts)


def test_a_plan_over_two_hosts_puts_each_node_on_its_hosts_lan_and_the_world_bus_on_the_routers(tmp_path) -> None:
    """cav-2 on host b, the rest (not named) on host a: each node has an address of its host's /24, every
    world session goes to the router address, router a connects to the world and router b to router a,
    and the CAV's links still end in its RSU's (and the cloud's) namespace: the link is at the CAV's side."""
    plan = _plan(tmp_path, {**BASE, "hosts": {"a": [], "b": ["cav-2"]}})
    a, b = plan.hosts["a"], plan.hosts["b"]
    assert list(plan.hosts) == ["a", "b"]
    assert set(b.nodes) == {"cav-2"} and set(a.nodes) == set(plan.namespaces) - {"cav-2"}
    for hp in (a, b):
        lan = ipaddress.IPv4Network(hp.lan)
        assert all(ipaddress.IPv4Address(plan.namespaces[n]) in lan for n in hp.nodes)
        assert ipaddress.IPv4Address(hp.router_addr) in lan
        assert ipaddress.IPv4Address(hp.backbone_addr) in netns_plan.BACKBONE_SPACE
    assert a.lan != b.lan and len(set(plan.namespaces.values())) == len(plan.namespaces)
    rsu = plan.rsus["rsu-1"]
    world_port = rsu.world_listen.rsplit(":", 1)[1]
    assert rsu.world_connect == f"tcp/{ROUTER_ADDR}:{world_port}"
    assert a.worlds == (f"tcp/{plan.namespaces['world-rsu-1']}:{world_port}",) and b.worlds == ()
    assert a.connect == () and b.connect == (f"tcp/{a.backbone_addr}:{netns_plan.BACKBONE_PORT}",)
    assert f"tcp/0.0.0.0:{world_port}" in b.listen
    wifi = plan.link("cav-2.wifi").tun
    assert (wifi.inside_ns, wifi.outside_ns) == ("cav-2", "rsu-1")
    assert plan.link("cav-2.cellular").tun.outside_ns == "cloud"
    assert Plan.from_json(plan.to_json()) == plan
    # without hosts: one harness bridge and no router, as before
    one = _plan(tmp_path / "one", BASE)
    assert one.hosts == {} and one.rsus["rsu-1"].world_connect.startswith(f"tcp/{one.namespaces['world-rsu-1']}:")


def test_cavs_of_one_process_must_share_a_host(tmp_path) -> None:
    with pytest.raises(UserError, match="share"):
        _plan(tmp_path, {**BASE, "cavs_per_process": 2, "hosts": {"a": ["cav-1"], "b": ["cav-2"]}})
    plan = _plan(tmp_path / "ok", {**BASE, "cavs_per_process": 2, "hosts": {"a": [], "b": ["cav-1", "cav-2"]}})
    assert plan.hosts["b"].nodes == ("cavs-1",)


def test_a_run_with_hosts_but_socket_relays_is_refused_in_one_line(tmp_path) -> None:
    scn = dataclasses.replace(parse_scenario({**BASE, "hosts": {"a": []}}), isolation="relays")
    with pytest.raises(UserError, match="--isolation netns") as err:
        run_scenario(scn, tmp_path / "run", progress=False)
    assert "\n" not in str(err.value) and not (tmp_path / "run").exists()


def test_the_clock_offset_is_ntps_estimate_from_the_least_round_trip() -> None:
    """The far clock 5 ms ahead; round trips of 3, 1 (asymmetric: 0.8 out, 0.2 back) and 2 ms: the 1 ms sample
    is taken, its offset off by its asymmetry (0.3 ms) and within its uncertainty (half of 1 ms)."""
    ms = 1_000_000
    ahead = 5 * ms
    samples = [(0, 1 * ms + ahead, 3 * ms), (10 * ms, 10 * ms + ms * 8 // 10 + ahead, 11 * ms),
               (20 * ms, 21 * ms + ahead, 22 * ms)]
    est = hosts.clock_offset(samples)
    assert est["rtt_min_ns"] == ms and est["uncertainty_ns"] == ms // 2 and est["samples"] == 3
    assert est["offset_ns"] == ahead + 3 * ms // 10
    assert abs(est["offset_ns"] - ahead) <= est["uncertainty_ns"]
    assert est["rtt_p50_ns"] == 2 * ms
    symmetric = hosts.clock_offset([(0, ms // 2 - 7 * ms, ms)])  # the far clock 7 ms behind, no asymmetry
    assert symmetric["offset_ns"] == -7 * ms
    with pytest.raises(ValueError):
        hosts.clock_offset([])


def test_a_router_of_a_later_host_measures_its_clock_offset_to_the_first_over_zenoh() -> None:
    """Two routers on loopback (no namespace needed): the second probes the first's clock queryable; one
    machine's clock, so the offset is 0 within the uncertainty the method gives."""
    import time as _t

    p1, p2 = bus.free_port(), bus.free_port()
    first = bus.router([f"tcp/127.0.0.1:{p1}"])
    second = None
    try:
        q = first.declare_queryable(hosts.clock_key("a"), lambda q: q.reply(q.key_expr, str(_t.time_ns())))
        second = bus.router([f"tcp/127.0.0.1:{p2}"], connect=[f"tcp/127.0.0.1:{p1}"])
        samples = hosts._probe(second, "a", 8)
        est = hosts.clock_offset(samples)
        assert est["samples"] == 8
        assert abs(est["offset_ns"]) <= est["uncertainty_ns"] + 1
        q.undeclare()
    finally:
        for s in (second, first):
            if s is not None:
                s.close()
        bus.release_ports([p1, p2])


# ----------------------------------------------------------------------------- the real run

from tests.net.test_shell_namespaces import needs_netns  # noqa: E402 - the same probe as the link shell's


@needs_netns
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["closed", "open"])
def test_nodes_split_over_two_namespace_hosts_complete_the_default_scenario(tmp_path, mode) -> None:
    """The default scenario (10 s of drive; the closed bus, the default, and the open one) with cav-1 on host b
    and the rest on host a: it completes (on the closed bus every router has its own identity: the backbone and
    the nodes' world sessions are mutual TLS, each router enforces the worlds' access control);
    the world bus went over the backbone (host b's wire carried bytes), the clock offset of host b is in
    run.json within its uncertainty of 0; CP arrived and every CP byte crossed the CAV's Wi-Fi link (what the
    CAV's device received is at most what the link delivered, and the backbone carried less than the CP);
    the agent came down the mmWave link; afterwards no namespace, device or router is left."""
    from testbed.config import read_yaml, resolve_profile
    from testbed.net.shell.namespaces import namespaces_alive
    from testbed.runs.reader import open_run

    data = read_yaml(resolve_profile("default", "scenarios", "scenario"))
    data.update(duration_s=10.0, warmup_s=10.0, hosts={"a": [], "b": ["cav-1"]})
    data.setdefault("security", {})["bus"] = mode
    scn = parse_scenario(data, "default.yaml over two hosts")
    assert scn.bus == mode
    before = {n for _, n in socket.if_nameindex()}
    result = run_scenario(scn, tmp_path / "run", progress=False)
    run_dir = result.run_dir
    meta = json.loads((run_dir / "run.json").read_text())
    assert result.status == "completed", result.error
    assert set(meta["hosts"]["hosts"]) == {"a", "b"} and meta["hosts"]["hosts"]["b"]["nodes"] == ["cav-1"]
    clock = meta["hosts"]["clock"]
    assert clock["shared"] is True and clock["offsets"]["b"]["samples"] == hosts.PROBES
    if mode == "closed":  # the routers' certificates are public, in the run folder; their keys never were
        assert {"router.a.pem", "router.b.pem"} <= {p.name for p in (run_dir / "keys" / "bus").iterdir()}
        assert not [p for p in run_dir.rglob("*") if p.is_file() and b"PRIVATE KEY" in p.read_bytes()]
    assert abs(clock["offsets"]["b"]["offset_ns"]) <= clock["offsets"]["b"]["uncertainty_ns"] + 1
    end = meta["isolation"]["at_end_of_drive"]["namespaces"]
    links = meta["isolation"]["links"]
    counters = json.loads((run_dir / "links" / "counters.json").read_text())
    wifi = end["cav-1"]["devices"][links["cav-1.wifi"]["inside_dev"]]
    down = counters["cav-1.wifi"]["down"]["delivered"]
    assert 0 < wifi["rx_bytes"] <= down["bytes"] and wifi["rx_packets"] >= 0.9 * down["packets"]
    backbone_b = end["host-b"]["devices"][netns_plan.BACKBONE_DEVICE]
    assert backbone_b["rx_bytes"] > 0  # the world bus came over the backbone
    assert backbone_b["rx_bytes"] < down["bytes"]  # and CP did not
    run = open_run(run_dir)
    assert len(run.table("cp_rx")) > 0
    downloads = run.table("downloads")
    assert len(downloads) >= 1 and bool(downloads["ok"].all()), downloads.to_dict("records")
    assert counters["cav-1.mmwave"]["down"]["delivered"]["bytes"] >= int(downloads["bytes_mmwave"].sum()) > 0
    time.sleep(0.2)
    assert namespaces_alive(meta["isolation"]["namespace_inodes"]) == {}
    # (a link shell of another process may come and go meanwhile: ``ldt<pid>o``; this run makes none of those)
    shells = re.compile(r"^ldt\d+[io]$")
    assert not [n for _, n in socket.if_nameindex() if n not in before and not shells.match(n)]
    leftovers = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and "testbed.nodes.hosts" in (entry / "cmdline").read_text() \
                    and str(run_dir) in (entry / "cmdline").read_text():
                leftovers.append(entry.name)
        except OSError:
            pass
    assert leftovers == []


def test_three_hosts_form_a_mesh_of_routers_and_the_bench_deals_cav_processes_out_to_them(tmp_path) -> None:
    """Host c's router connects to a's and b's; the bench puts the infrastructure on a and each CAV process,
    whole, on b or c in turn (a process's CAVs share a namespace)."""
    from testbed.nodes.bench_hosts import scenario_data

    data = scenario_data(10, 3, 10.0, per_process=5, spacing_s=1.0)
    assert data["hosts"]["a"] == [] and len(data["hosts"]["b"]) == len(data["hosts"]["c"]) == 5
    plan = _plan(tmp_path, data)
    a, b, c = (plan.hosts[h] for h in "abc")
    # the bench's bus is closed by default: the backbone is mutual TLS
    assert c.connect == tuple(f"tls/{h.backbone_addr}:{netns_plan.BACKBONE_PORT}" for h in (a, b))
    assert scenario_data(1, 2, 10.0, per_process=5, spacing_s=1.0, bus="open")["security"]["bus"] == "open"
    assert b.nodes == ("cavs-1",) and c.nodes == ("cavs-2",) and "rsu-1" in a.nodes
    assert len({a.lan, b.lan, c.lan}) == 3
