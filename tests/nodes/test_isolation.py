"""``ldt run --isolation netns`` (testbed.nodes.isolation): the plan's endpoints and links in namespaces, the
one-line refusal without root, and one real run whose every V2I byte crossed its link.

The run test needs root, /dev/net/tun and namespaces; it is skipped with the reason where they are
missing. It is a real-time run of its own (~45-60 s on this loaded host: the start and stop of every node, 9 s of
drive): the suite's shared run is a socket-relay run, and what is checked here exists only in netns.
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
from testbed.nodes import bus, isolation
from testbed.nodes.orchestrator import make_plan, plan_ports, run_scenario
from testbed.runs.plan import Plan
from testbed.runs.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[2]


def _plan(tmp_path: Path, **changes) -> Plan:
    scn = dataclasses.replace(load_scenario("default"), **changes)
    plan = make_plan(scn, tmp_path / "run")
    bus.release_ports(plan_ports(plan))
    return plan


def _host_port(ep: str) -> tuple[str, int]:
    m = re.match(r"^[a-z]+/([^:]+):(\d+)", ep)
    assert m, ep
    return m[1], int(m[2])


def test_an_isolated_plan_reaches_each_server_only_at_its_links_far_end(tmp_path) -> None:
    """Each CAV client connects to its own link's far end at the port the relay targeted, servers listen
    on 0.0.0.0, the world bus and the direct mirror are on the harness, no endpoint is left on loopback,
    every link has its own /30, and the plan reads back as it was written."""
    relays = _plan(tmp_path)
    plan = isolation.isolate_plan(relays)
    assert plan.isolation == "netns" and relays.isolation == "relays"
    assert set(plan.namespaces) == {"world-rsu-1", "links", "cloud", "rsu-1", "cav-1"}
    tun = {lk.name: lk.tun for lk in plan.links}
    target = {lk.name: int((lk.udp or lk.tcp)[0][1].rsplit(":", 1)[1]) for lk in relays.links}
    cav, old = plan.cavs["cav-1"], relays.cavs["cav-1"]
    for field_, link in (("wifi_connect", "cav-1.wifi"), ("mmwave_connect", "cav-1.mmwave"),
                         ("cellular_connect", "cav-1.cellular")):
        host, port = _host_port(getattr(cav, field_))
        assert host == tun[link].outside_addr and port == target[link], field_
        assert getattr(cav, field_).split("/")[0] == getattr(old, field_).split("/")[0]  # same transport
    assert _host_port(cav.wifi_tcp_connect) == (tun["cav-1.wifi"].outside_addr, _host_port(relays.rsus["rsu-1"]
                                                                                            .agents_listen)[1])
    rsu = plan.rsus["rsu-1"]
    assert _host_port(rsu.backhaul_connect)[0] == tun["rsu-1.backhaul"].outside_addr
    assert tun["rsu-1.backhaul"].inside_ns == "rsu-1" and tun["rsu-1.backhaul"].outside_ns == "cloud"
    assert (tun["cav-1.wifi"].inside_ns, tun["cav-1.wifi"].outside_ns, tun["cav-1.wifi"].inside_dev) == \
        ("cav-1", "rsu-1", "wifi")
    assert tun["cav-1.cellular"].outside_ns == "cloud"
    for ep in (rsu.cp_listen, rsu.agents_listen, rsu.direct_listen, rsu.world_listen, plan.cloud_listen):
        assert _host_port(ep)[0] == "0.0.0.0"
    assert _host_port(rsu.world_connect)[0] == plan.namespaces["world-rsu-1"]
    assert _host_port(cav.direct_connect)[0] == plan.namespaces["rsu-1"]
    blocks = [ipaddress.IPv4Network(f"{t.outside_addr}/30", strict=False) for t in tun.values()]
    assert len(set(blocks)) == len(blocks) == 4
    endpoints = [v for r in plan.rsus.values() for k, v in dataclasses.asdict(r).items()
                 if k.endswith(("_listen", "_connect")) and v]
    endpoints += [v for k, v in dataclasses.asdict(cav).items() if k.endswith("_connect") and v]
    assert endpoints and not [e for e in endpoints if "127.0.0.1" in e]
    assert Plan.from_json(plan.to_json()) == plan
    assert isolation.run_addresses(relays) == []
    assert set(isolation.run_addresses(plan)) == set(plan.namespaces.values()) | {t.outside_addr for t in tun.values()}


def test_a_tapped_plan_gives_the_tap_a_harness_address_and_the_rsus_there(tmp_path) -> None:
    """``--mcap`` under netns: the tap's namespace comes last (every other address as without it), and the
    tap reaches each RSU at the RSU's harness address, the world at the world's: no link, no loopback."""
    from testbed.nodes.tap_node import rsu_endpoint

    relays = _plan(tmp_path)
    plain, tapped = isolation.isolate_plan(relays), isolation.isolate_plan(relays, tap=True)
    assert {k: v for k, v in tapped.namespaces.items() if k != "tap"} == dict(plain.namespaces)
    assert ipaddress.IPv4Address(tapped.namespaces["tap"]) in isolation.HARNESS_SPACE
    host, port = _host_port(rsu_endpoint(tapped, "rsu-1"))
    assert (host, port) == (tapped.namespaces["rsu-1"], _host_port(relays.rsus["rsu-1"].agents_listen)[1])
    assert rsu_endpoint(relays, "rsu-1") == relays.rsus["rsu-1"].agents_listen
    assert _host_port(tapped.rsus["rsu-1"].world_connect)[0] == tapped.namespaces["world-rsu-1"]


def test_cavs_sharing_a_process_get_their_own_devices(tmp_path) -> None:
    scn = load_scenario("default")
    two = dataclasses.replace(scn, cavs=(scn.cavs[0], dataclasses.replace(scn.cavs[0], id="cav-2")),
                              cavs_per_process=2)
    plan = isolation.isolate_plan(_plan(tmp_path, cavs=two.cavs, cavs_per_process=2))
    devs = [(lk.tun.inside_ns, lk.tun.inside_dev) for lk in plan.links]
    assert len(set(devs)) == len(devs)
    assert ("cavs-1", "cav-2-mmwave") in devs
    assert all(len(d) <= 15 for _, d in devs)
    # a longer CAV id: the role's short name, then a numbered name, never over IFNAMSIZ
    long = isolation.isolate_plan(_plan(tmp_path / "b", cavs=(dataclasses.replace(scn.cavs[0], id="cav-1-1"),)))
    assert long.link("cav-1-1.cellular").tun.outside_dev == "cav-1-1-cell"
    longer = isolation.isolate_plan(_plan(tmp_path / "c", cavs=(dataclasses.replace(scn.cavs[0], id="a" * 14),)))
    assert longer.link(f"{'a' * 14}.wifi").tun.outside_dev == "l1o"  # link 0 is the backhaul


def test_the_scenario_says_which_isolation_and_refuses_others() -> None:
    data = {"name": "x", "rsus": [{"id": "rsu-1", "intersection": 1}],
            "cavs": [{"id": "cav-1", "rsu": "rsu-1", "direction": "right"}]}
    assert parse_scenario(data).isolation == "relays"
    assert parse_scenario({**data, "isolation": "netns"}).isolation == "netns"
    with pytest.raises(UserError, match="isolation"):
        parse_scenario({**data, "isolation": "docker"}, "s.yaml")


def test_without_root_netns_is_refused_in_one_line_before_anything_is_made(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    scn = dataclasses.replace(load_scenario("default"), isolation="netns")
    with pytest.raises(UserError) as err:
        run_scenario(scn, tmp_path / "run", progress=False)
    assert "need root" in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- the real run

from tests.net.test_shell_namespaces import needs_netns  # noqa: E402 - the same probe as the link shell's

#: the Wi-Fi outage of the run test, seconds after the drive's start. Half a second, with 3 s of drive
#: after it: zenoh's TCP over the link recovers only at its next retransmission, and Linux's RTO
#: backoff (0.2, 0.4, 0.8, 1.6 s) put that past the end of a 9 s drive after a 1 s outage on a busy CI host
OUTAGE = (6.5, 7.0)


def _counters(run_dir: Path) -> dict:
    return json.loads((run_dir / "links" / "counters.json").read_text())


@needs_netns
def test_an_isolated_run_sends_every_v2i_byte_through_its_link(tmp_path) -> None:
    """``ldt run --isolation netns --pcap`` on the default scenario (10 s of drive after a 10 s warm-up, a 0.5 s Wi-Fi
    outage): it completes, run.json says netns;
    the CAV's namespace has no default route and reaches each link's far end only through that link's
    device; what the CAV's kernel sent on each radio device is what its link took in, and what the
    device received is what the link delivered (every byte crossed the link); CP arrived, but none while
    the Wi-Fi link was out; the agent came down over mmWave; the pcap holds the real IP packets;
    afterwards no namespace, device or node process is left. The bus tap records it (``--mcap``, in a
    namespace of its own on the harness): its MCAP opens and holds every CP message the RSU sent."""
    from testbed.config import read_yaml, resolve_profile
    from testbed.net.shell.namespaces import namespaces_alive
    from testbed.runs.reader import open_run

    data = read_yaml(resolve_profile("default", "scenarios", "scenario"))
    # the CAV is in range from ~5.3 s on: half a second of Wi-Fi outage in the middle of its CP
    data.update(isolation="netns", duration_s=10.0, warmup_s=10.0,
                faults=[{"kind": "outage", "at_s": OUTAGE[0], "cav": "cav-1", "link": "wifi",
                         "duration_s": OUTAGE[1] - OUTAGE[0]}])
    scn = parse_scenario(data, "default.yaml + a Wi-Fi outage")
    before = {n for _, n in socket.if_nameindex()}
    mcap = tmp_path / "run.mcap"
    result = run_scenario(scn, tmp_path / "run", progress=False, pcap=True, tap=[("mcap", str(mcap))])
    run_dir = result.run_dir
    meta = json.loads((run_dir / "run.json").read_text())
    assert result.status == "completed", result.error
    assert meta["isolation"]["mode"] == "netns"
    inodes = meta["isolation"]["namespace_inodes"]
    assert set(inodes) >= {"cav-1", "rsu-1", "cloud", "links", "world-rsu-1", "hub", "tap"}
    end = meta["isolation"]["at_end_of_drive"]["namespaces"]
    links = meta["isolation"]["links"]
    routes = [tuple(r) for r in end["cav-1"]["routes"]]
    assert not [r for r in routes if r[0] == "0.0.0.0/0"]
    for name in ("cav-1.wifi", "cav-1.mmwave", "cav-1.cellular"):
        far = links[name]["outside_addr"]
        assert [r for r in routes if r[0].startswith(far + "/") or r[0] == f"{far}/32"] == \
            [(f"{far}/32", links[name]["inside_dev"])], name
    # the harness reaches no link address: 10.202.0.0/16 is routed only per link device
    assert not [r for r in routes if r[1] == isolation.HARNESS_DEVICE and r[0].startswith("10.202.")]
    counters = _counters(run_dir)
    devices = end["cav-1"]["devices"]
    for name in ("cav-1.wifi", "cav-1.mmwave"):
        dev = devices[links[name]["inside_dev"]]
        up, down = counters[name]["up"], counters[name]["down"]
        entered_up = sum(v["packets"] for v in up.values())
        delivered_down = down["delivered"]["packets"]
        assert entered_up > 0 and delivered_down > 0, name
        # the snapshot is taken at the end of the drive, the counters at the links' stop a few seconds later:
        # the device's counts up to the snapshot are at most the link's, and within what the stop added
        assert dev["tx_packets"] <= entered_up + dev["tx_dropped"], name
        assert dev["rx_packets"] <= delivered_down, name
        assert dev["tx_packets"] >= 0.9 * entered_up and dev["rx_packets"] >= 0.9 * delivered_down, name
        assert dev["tx_bytes"] <= sum(v["bytes"] for v in up.values()), name
        assert dev["rx_bytes"] <= down["delivered"]["bytes"], name
    run = open_run(run_dir)
    cp = run.table("cp_rx")
    t = (cp["recv_ns"].to_numpy() - meta["go_ns"]) / 1e9
    assert (t < OUTAGE[0]).sum() > 0 and (t > OUTAGE[1] + 0.05).sum() > 0, t
    # with the Wi-Fi link out nothing arrived: the RSU's CP met the outage, and took no other path
    assert ((t > OUTAGE[0] + 0.05) & (t < OUTAGE[1])).sum() == 0, t
    assert counters["cav-1.wifi"]["down"]["outage"]["packets"] > 0
    # the pcap holds the real IP packets the link delivered (LINKTYPE_RAW), one record per delivered packet
    raw = (run_dir / "links" / "cav-1.wifi.pcap").read_bytes()
    order = "little" if raw[:4] in (b"\xd4\xc3\xb2\xa1", b"\x4d\x3c\xb2\xa1") else "big"
    assert int.from_bytes(raw[20:24], order) in (101, 228)
    records, off = [], 24
    while off + 16 <= len(raw):
        n = int.from_bytes(raw[off + 8:off + 12], order)
        records.append(raw[off + 16:off + 16 + n])
        off += 16 + n
    # (counters.json is read before the stop's drain, the log and the pcap after it: they are held to each other)
    from testbed.net.packet_log import read_packet_log

    log = read_packet_log(run_dir / "links" / "cav-1.wifi.parquet")
    delivered = log[log["fate"] == "delivered"]
    assert len(records) == len(delivered) > 0
    assert sorted(len(r) for r in records) == sorted(delivered["bytes"].tolist())
    assert all(r[0] >> 4 == 4 for r in records)
    # the tap's recording: every CP message the RSU sent, and the links node's own link states
    from testbed.messages import ego
    from testbed.messages.recording import read_counts
    from testbed.nodes.cp_message import ros2_topic

    counts = read_counts(mcap)
    cp_tx = run.table("cp_tx")
    assert counts[ros2_topic("rsu-1")] == int(((cp_tx["node"] == "rsu-1") & cp_tx["sent"]).sum()) > 0
    tap = json.loads((run_dir / "tap.json").read_text())
    assert tap["rejected"] == {} and tap["link_sources"]["cav-1.wifi"].get("links", 0) > 0, tap
    assert counts[ego.topic("link", "cav-1.wifi")] > 0
    downloads = run.table("downloads")
    assert len(downloads) >= 1 and bool(downloads["ok"].all()), downloads.to_dict("records")
    # the agent's bytes came down the mmWave link: it delivered at least as many IP bytes
    assert counters["cav-1.mmwave"]["down"]["delivered"]["bytes"] >= int(downloads["bytes_mmwave"].sum()) > 0
    time.sleep(0.2)
    assert namespaces_alive(inodes) == {}
    # (a link shell of another process may come and go meanwhile: ``ldt<pid>o``; this run makes none of those)
    assert not [n for _, n in socket.if_nameindex() if n not in before and not re.match(r"^ldt\d+[io]$", n)]


@needs_netns
def test_a_kill_9_of_an_isolated_run_leaves_no_namespace_device_or_node(tmp_path) -> None:
    """``kill -9`` of ``ldt run --isolation netns`` once its namespaces and devices exist and its nodes are
    started: the kernel takes it all (the namespaces were held by its descriptors and its nodes, which die
    with it; the TUN devices by the links process). No namespace, device or node process is left."""
    import os
    import signal
    import subprocess
    import sys

    from testbed.net.shell.namespaces import namespaces_alive

    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "run", "--isolation", "netns", "--duration", "5",
                             "--out", str(run_dir), "--no-progress"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    inodes: dict = {}
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                meta = json.loads((run_dir / "run.json").read_text())
            except (OSError, ValueError):
                meta = {}
            inodes = meta.get("isolation", {}).get("namespace_inodes", {})
            logs = run_dir / "logs"
            if inodes and logs.is_dir() and (logs / "cav-1.stderr").exists():
                break
            time.sleep(0.1)
        assert inodes and proc.poll() is None, "the run never made its namespaces"
        time.sleep(0.5)  # the nodes are in their namespaces, loading their code
        assert namespaces_alive(inodes)  # the probe sees them while they live
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 20
    while namespaces_alive(inodes) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert namespaces_alive(inodes) == {}
    orphans = []
    for entry in os.listdir("/proc"):
        try:
            if entry.isdigit() and str(run_dir) in Path(f"/proc/{entry}/cmdline").read_text():
                orphans.append(entry)
        except OSError:
            pass
    assert orphans == []


def test_quic_downloads_go_to_the_rsus_quic_port_through_the_mmwave_link(tmp_path) -> None:
    scn = load_scenario("default")
    relays = _plan(tmp_path, download=dataclasses.replace(scn.download, transport="quic"))
    plan = isolation.isolate_plan(relays)
    rsu, cav = plan.rsus["rsu-1"], plan.cavs["cav-1"]
    mm = plan.link("cav-1.mmwave").tun
    assert cav.mmwave_connect == f"udp/{mm.outside_addr}:{_host_port(rsu.quic_listen)[1]}?rel=1"
    assert rsu.quic_listen.startswith("udp/0.0.0.0:") and rsu.quic_listen.endswith("?rel=1")


def test_a_viewed_or_live_world_run_is_refused_under_netns(tmp_path) -> None:
    """The view's server and a user's TraCI client would be inside a namespace, out of the user's reach:
    one line, nothing made (``--mcap`` is allowed: the tap has a namespace on the harness)."""
    if isolation.missing_privileges() is not None:
        pytest.skip(isolation.missing_privileges())
    scn = dataclasses.replace(load_scenario("default"), isolation="netns")
    for kwargs, word in (({"tap": [("mcap", str(tmp_path / "x.mcap")), ("view", "8765")]}, "--view"),
                         ({"live_world": 9000}, "--live-world")):
        with pytest.raises(UserError, match=word):
            run_scenario(scn, tmp_path / "run", progress=False, **kwargs)
        assert not (tmp_path / "run").exists()


def test_the_netns_bench_table_puts_each_mode_beside_the_other() -> None:
    from testbed.nodes.bench_netns import format_netns_table

    netns = {"wifi": "wifi-5ghz", "mmwave": "mmwave-60ghz",
             "cp": [{"objects": 1, "latency_p50_ms": 6.7, "latency_p99_ms": 8.2, "link_delay_p50_ms": 6.2,
                     "added_p50_ms": 0.43, "direct_p50_ms": 0.68, "pdr": 0.96}],
             "downloads": [{"ok": True, "reason": "", "bytes": 11_840_000, "ms": 145.6, "window_ms": 73.2,
                            "x_window": 1.99, "expected_ms": 76.9},
                           {"ok": False, "reason": "deadline", "bytes": 11_840_000, "ms": None, "window_ms": None,
                            "x_window": None, "expected_ms": 76.9}]}
    relays = {"cp": [{"objects": 1, "latency_p50_ms": 7.1, "latency_p99_ms": 11.7, "link_delay_p50_ms": 6.8,
                      "added_p50_ms": 0.29, "direct_p50_ms": 0.35, "pdr_mean": 0.96}],
              "downloads": [{"bytes": 11_840_000, "mean_ms": 280.8, "window_expected_ms": 71.7,
                             "x_window_mean": 3.92, "expected_ms": 76.9}]}
    lines = format_netns_table(netns, relays).splitlines()
    cp = [ln.split() for ln in lines if ln.strip().split()[:1] in (["1"], ["relays"]) and "." in ln]
    assert cp[0][:6] == ["1", "netns", "6.70", "8.20", "6.20", "0.50"]  # over link: 6.7 - 6.2
    assert cp[1][:5] == ["relays", "7.10", "11.70", "6.80", "0.30"]
    dl = [ln.split() for ln in lines if ln.split()[:1] in (["netns"], ["relays"]) and "11.84" in ln]
    assert dl[0][2:5] == ["145.6", "73.2", "1.99"] and dl[2][2:5] == ["280.8", "71.7", "3.92"]
    assert any("failed: deadline" in ln for ln in lines)


def test_the_netns_bench_is_refused_in_one_line_without_root(monkeypatch, capsys) -> None:
    from testbed.cli import main

    monkeypatch.setattr("os.geteuid", lambda: 1000)
    assert main(["node", "bench", "--isolation", "netns"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "need root" in err[0]


@needs_netns
@pytest.mark.bench
def test_the_netns_bench_measures_cp_over_the_link_and_the_download_against_its_window() -> None:
    """A short ``ldt node bench --isolation netns`` half (root; ~25 s, so with ``-m bench``): CP crossed the
    Wi-Fi TUN link (its delay is in the latency) and the 11.8 MB came down the mmWave link's TCP."""
    from testbed.nodes.bench_netns import run_netns_bench

    r = run_netns_bench(object_counts=(1,), seconds=1.0, repeat=1)
    cp = r["cp"][0]
    assert cp["pdr"] > 0.5 and cp["link_delay_p50_ms"] > 1.0
    assert cp["latency_p50_ms"] >= cp["link_delay_p50_ms"]
    dl = r["downloads"][0]
    assert dl["ok"] and dl["bytes"] > 11_000_000 and dl["ms"] >= dl["window_ms"] * 0.9
    assert r["link_counters"]["cav-1.mmwave"]["down"]["delivered"]["bytes"] > dl["bytes"]
