"""``ldt node bench --isolation netns``: the V2I bench's CP and download figures with kernel UDP/TCP on TUN links.

The bench of ``testbed.nodes.bench`` runs zenoh through socket relays: zenoh's UDP datagrams are
relayed one by one, its TCP ends at the relay, and a loss there costs a retransmission delay
(docs/links.md). Here the same measurements run as ``ldt run --isolation netns`` runs
(``testbed.nodes.isolation``): the bench's CAV sessions in a network namespace of their own (this
process's threads, moved there before zenoh opens anything), its RSU (``testbed.nodes.bench_rsu``)
in another, a Wi-Fi and an mmWave link between them as TUN pairs forwarded by the links process
(``ldt node links``, the same model and profiles), and a harness wire for the direct session.

* **CP**: 1 CAV, 10 Hz, k objects per message, for ``seconds``: latency p50/p99 at the CAV against
  the delay the link applied to the same datagrams (its packet log), and a direct session on the
  harness (no link) for the middleware's own cost.
* **Download**: the paper-size bundle (11.8 MB, signed index) over the mmWave link's TCP, ``repeat``
  times one after another: time to the last byte against what the link's trace offered in that very
  window (``bench.download_window_ms``, from the link's clock origin), and against size / mean rate.

``security``: ``off`` (open ``tcp/`` and ``udp/``, plain CP, the signed index) or ``on`` (issue 17's, as
``ldt node bench --security on``: the closed bus's TLS and mTLS, signed CP checked at the CAV, the download
over TUF with its selection step). On, the bus certificates also name the TUN links' far ends and the
harness addresses (``netns_security_plan``): zenoh's TLS verifies the name it connected to, and under
netns that is a namespace's address, not 127.0.0.1. The socket-relay figures to hold these against come
from ``ldt node bench`` with the same profiles and security (``run_relay_side`` runs it in a process of
its own: this process's zenoh lives in the CAV's namespace once the netns part has begun).
"""

from __future__ import annotations

import ipaddress
import json
import math
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from testbed.errors import UserError

__all__ = ["REPEAT", "format_netns_table", "run_netns_bench", "run_relay_side"]

WIFI_BLOCK = ipaddress.IPv4Network("10.202.0.0/30")
MMWAVE_BLOCK = ipaddress.IPv4Network("10.202.0.4/30")
HARNESS = {"cav": "10.201.0.1", "rsu": "10.201.0.2"}
#: downloads of the paper-size bundle per mode, one after another
REPEAT = 3


def _child(bench, what: str, argv: list[str], stderr_path: Path, stop_line: str, pass_fds=(), env=None):
    """A helper process speaking the bench's line protocol (``bench._Child``), started with descriptors."""

    class Spawned(bench._Child):
        def __init__(self) -> None:  # bench._Child.__init__ with pass_fds and an environment
            self.what, self.stderr_path, self.stop_line = what, stderr_path, stop_line
            self._stderr = open(stderr_path, "wb")
            self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
                                         text=True, pass_fds=tuple(pass_fds), env=env)
            self._lines = queue.Queue()
            threading.Thread(target=self._read, daemon=True, name=f"bench-{what}-stdout").start()
            try:
                while True:
                    msg = self._next(60.0, "while starting")
                    if msg.get("event") == "ready":
                        self.ready = msg
                        return
            except BaseException:
                self.stop(grace_s=1.0)
                raise

    return Spawned()


def namespace_tcp_cc(ns_fd: int, home_fd: int, name: str | None = None) -> str:
    """Set (``name``) and read the TCP congestion control of the network namespace ``ns_fd``: the
    calling thread enters it and goes back to ``home_fd`` (/proc/sys/net is the thread's namespace's)."""
    from testbed.net.shell import netns

    path = Path("/proc/sys/net/ipv4/tcp_congestion_control")
    netns.setns(ns_fd, netns.CLONE_NEWNET)
    try:
        if name is not None:
            try:
                path.write_text(name)
            except OSError as exc:
                # a namespace other than the host's may take only an algorithm the host allows to all
                allowed = Path("/proc/sys/net/ipv4/tcp_allowed_congestion_control").read_text().split()
                raise UserError(f"--tcp-cc {name!r}: {exc.strerror}; a namespace may take one of the host's "
                                f"net.ipv4.tcp_allowed_congestion_control: {', '.join(allowed)}") from None
        return path.read_text().strip()
    finally:
        netns.setns(home_fd, netns.CLONE_NEWNET)


def netns_security_plan(run_dir: Path, links: list, cav_ids: list[str]):
    """The bench's closed-bus plan (``bench.security_plan``) with its TUN links and harness addresses: the
    certificates ``bus.stage_bus`` issues from it name every address a CAV session connects to here
    (``isolation.run_addresses``: each link's far end, each namespace's harness address)."""
    import dataclasses

    from testbed.nodes import bench

    return dataclasses.replace(bench.security_plan(run_dir, cav_ids), links=tuple(links), namespaces=dict(HARNESS))


def run_netns_bench(object_counts=(1, 25), seconds: float = 5.0, repeat: int = 3, wifi: str = "wifi-5ghz",
                    mmwave: str = "mmwave-60ghz", chunk_kib: int = 256, depth: int = 6,
                    echo=lambda s: None, security: str = "off", tcp_cc: str | None = None) -> dict[str, Any]:
    """The bench (module doc) with ``security`` ``off`` or ``on``; needs root. ``tcp_cc``: the TCP
    congestion control of both namespaces (their ``net.ipv4.tcp_congestion_control``; None: what a new
    namespace inherits from the host, which may be BBR, which takes little notice of random loss).
    Returns ``{"cp": [...], "downloads": [...], "tcp_cc": {namespace: name}, ...}``."""
    from testbed.bundles.signing import generate_key, load_private_key
    from testbed.net.shell import netns
    from testbed.net.shell.namespaces import NamespaceSet
    from testbed.nodes import bench, bus, isolation, pki
    from testbed.nodes import cp_message as cpm
    from testbed.nodes.bench_rsu import RSU_ID
    from testbed.nodes.download import Downloader
    from testbed.nodes.transport import ZenohTransport
    from testbed.runs.measure import link_packets
    from testbed.runs.plan import LinkPlan, TunPlan, resolve_link_profile

    if security not in ("on", "off"):
        raise UserError(f"security {security!r}: allowed on, off")
    why = isolation.missing_privileges()
    if why:
        raise UserError(why)
    sys.setswitchinterval(0.0005)
    result: dict[str, Any] = {"cp": [], "downloads": [], "wifi": wifi, "mmwave": mmwave, "seconds": seconds,
                              "isolation": "netns", "security": security}
    home = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)
    with tempfile.TemporaryDirectory(prefix="ldt-node-bench-netns-") as tmp_s, NamespaceSet() as ns, \
            pki.RunSecrets.create("node-bench-netns") as secrets:
        tmp = Path(tmp_s)
        keys = generate_key(tmp / "op.key", tmp / "op.pub")
        store_dir = tmp / "store"
        store_dir.mkdir()
        operator_key = load_private_key(keys.private)
        bundle = bench.paper_size_bundle(store_dir, operator_key)
        size = sum(p.stat().st_size for p in bundle.iterdir())
        for name in ("cav", "rsu"):
            ns.add(name)
        result["tcp_cc"] = {name: namespace_tcp_cc(ns.fd(name), home, tcp_cc) for name in ("cav", "rsu")}
        ns.bridge("hub", HARNESS, 24)
        wifi_p, mm_p = resolve_link_profile(wifi), resolve_link_profile(mmwave)
        links, pairs = [], {}
        for name, role, profile, block, seed in (("cav-1.wifi", "wifi", wifi_p, WIFI_BLOCK, 100),
                                                 ("cav-1.mmwave", "mmwave", mm_p, MMWAVE_BLOCK, 200)):
            built = profile.build()
            pairs[name] = p = ns.tun_pair(name, "cav", "rsu", role, f"cav-{role}", block,
                                          mtu=(built.up.mtu, built.down.mtu), offload=isolation.OFFLOAD)
            links.append(LinkPlan(name=name, role=role, profile=profile, seed=seed, udp=(), tcp=(),
                                  tun=TunPlan("cav", "rsu", role, f"cav-{role}", p.inside_addr, p.outside_addr)))
        if security == "on":
            sec = bench.stage_security(tmp, secrets, store_dir, operator_key, chunk_kib, ["cav-1"],
                                       plan=netns_security_plan(tmp, links, ["cav-1"]))
        else:
            sec = bench.Security("off", trust=keys.public)
        side = bench._Side(sec, 1)  # its CP receipt bookkeeping and checks; its loopback ports are not used here
        dl_spec = bench.DownloadSpec()
        plan_path = bench.links_only_plan(tmp, links).write(tmp)
        fds = {n: [p.inside_fd, p.outside_fd] for n, p in pairs.items()}
        lp = _child(bench, "links", [sys.executable, "-m", "testbed.cli", "node", "links", "--plan", str(plan_path),
                                     "--id", "links"], tmp / "links.stderr", "stop\n",
                    pass_fds=[fd for v in fds.values() for fd in v],
                    env=dict(os.environ, **{isolation.TUN_FDS_ENV: json.dumps(fds)}))
        ns.handed_over([fd for v in fds.values() for fd in v])
        epochs = {k: int(v) for k, v in lp.ready.get("epochs_ns", {}).items()}
        cp_port, tcp_port, direct_port = 7450, 7451, 7452  # the RSU's own namespace: no other listener there
        rsu_argv = [sys.executable, "-m", "testbed.nodes.bench_rsu", "--store", str(store_dir), "--chunk-kib",
                    str(chunk_kib), "--lowlatency", "--listen", f"udp/0.0.0.0:{cp_port}",
                    "--listen", f"{sec.tcp}/0.0.0.0:{tcp_port}", "--listen", f"{sec.tcp}/0.0.0.0:{direct_port}",
                    *sec.rsu_args]
        argv, ns_fd = ns.enter_argv("rsu", rsu_argv)
        rsu = _child(bench, "RSU", argv, tmp / "rsu.stderr", json.dumps({"op": "stop"}) + "\n", pass_fds=[ns_fd])
        side.rsu = rsu
        sessions = []
        netns.setns(ns.fd("cav"), netns.CLONE_NEWNET)  # from here on, this process's zenoh is the CAV's
        try:
            with bench._as(sec.cav_identity):
                direct = bus.client_via(f"{sec.tcp}/{HARNESS['rsu']}:{direct_port}", lowlatency=True)
            sessions.append(direct)
            direct.declare_subscriber(bus.K.cp_direct(RSU_ID), side.on_cp(-1))
            cav = None
            for _attempt in range(6):  # the handshake is best-effort datagrams over a lossy link
                try:
                    with bench._as(sec.cav_identity):
                        s = bus.client_via(f"udp/{pairs['cav-1.wifi'].outside_addr}:{cp_port}", timeout_ms=1000,
                                           lowlatency=True)
                except Exception:  # noqa: BLE001 - zenoh.ZError: try again
                    continue
                s.declare_subscriber(bus.K.cp(RSU_ID), side.on_cp(0))
                for _ in range(8):
                    time.sleep(0.05)
                    rsu.ask({"op": "hello"}, timeout_s=10.0)
                time.sleep(0.1)
                if side.recv[0]:
                    cav = s
                    break
                s.close()
            if cav is None:
                raise RuntimeError("no working CP session through the Wi-Fi link after 6 tries")
            sessions.append(cav)
            echo("netns: CAV session up through its Wi-Fi TUN link")
            for k in object_counts:
                for v in side.recv.values():
                    v.clear()
                side.refused = 0
                m = max(1, int(round(seconds * bench.CP_RATE_HZ)))
                t0 = time.time_ns()
                sent = rsu.ask({"op": "cp", "objects": k, "rate_hz": bench.CP_RATE_HZ, "messages": m},
                               timeout_s=seconds + 30.0)
                time.sleep(0.3)
                t1 = time.time_ns()
                rows = [r for r in side.recv[0] if r[0] >= sent["first_seq"]]
                lat = [(r[2] - r[1]) / 1e6 for r in rows]
                dlat = [(r[2] - r[1]) / 1e6 for r in side.recv[-1] if r[0] >= sent["first_seq"]]
                result["cp"].append({"objects": k, "messages": m, "bytes": sent["bytes"],
                                     "pdr": len({r[0] for r in rows}) / m, "refused": side.refused,
                                     "latency_p50_ms": bench._pct(lat, 50), "latency_p99_ms": bench._pct(lat, 99),
                                     "direct_p50_ms": bench._pct(dlat, 50), "t0_ns": t0, "t1_ns": t1,
                                     "_messages": sorted((r[1], r[2]) for r in rows)})
                echo(f"netns CP x {k} objects: p50 {result['cp'][-1]['latency_p50_ms']} ms")
            wprof = mm_p.build()
            r_spec = wprof.down.rate
            rate = (math.inf if r_spec is None else r_spec.mbps if r_spec.mbps is not None
                    else r_spec.trace.mean_mbps(wprof.down.mtu))
            delay_ms = wprof.down.delay.base_ms if wprof.down.delay else 0.0
            expected_ms = size * 8 / (rate * 1e6) * 1e3 + delay_ms
            for i in range(repeat):
                with bench._as(sec.cav_identity):
                    session = bus.client_via(f"{sec.tcp}/{pairs['cav-1.mmwave'].outside_addr}:{tcp_port}",
                                             timeout_ms=3000)
                try:
                    tr = ZenohTransport("mmwave", lambda _t, s=session: s, bus.K.agents(RSU_ID), depth=depth)
                    res = _download(Downloader, tr, sec, tmp / f"dl-{i}", dl_spec)
                finally:
                    session.close()
                window = bench.download_window_ms(wprof, size, epochs["cav-1.mmwave"], res.t_request_ns) \
                    if res.ok else None
                result["downloads"].append({"ok": bool(res.ok), "reason": str(res.reason or ""), "bytes": size,
                                            "ms": res.latency_to_last_byte_ms if res.ok else None,
                                            "window_ms": window, "expected_ms": expected_ms,
                                            "x_window": res.latency_to_last_byte_ms / window if window else None,
                                            "rate_mbps": res.rate_mbps if res.ok else None})
                echo(f"netns download {i + 1}/{repeat}: {result['downloads'][-1]['ms']} ms "
                     f"(window {window} ms, mean rate {expected_ms:.1f} ms)")
        finally:
            netns.setns(home, netns.CLONE_NEWNET)
            os.close(home)
            for s in sessions:
                try:
                    s.close()
                except Exception:  # noqa: BLE001
                    pass
            rsu.stop()
            lp.stop()
        counters = json.loads((tmp / "links" / "counters.json").read_text())
        result["link_counters"] = {n: {d: {f: c[d][f] for f in ("delivered",) if f in c[d]} for d in ("up", "down")}
                                   for n, c in counters.items()}
        for row in result["cp"]:
            window = [(row.pop("t0_ns"), row.pop("t1_ns"))]
            pk = link_packets(tmp, "cav-1.wifi", window, min_bytes=cpm.HEADER_BYTES)
            ingress, egress = pk["ingress_ns"].to_numpy(np.int64), pk["egress_ns"].to_numpy(np.int64)
            d = (egress - ingress) / 1e6
            row["link_delay_p50_ms"] = bench._pct(d, 50)
            row["link_delay_p99_ms"] = bench._pct(d, 99)
            added = bench.paired_excess_ms(row.pop("_messages"), ingress, egress)
            row["added_p50_ms"] = bench._pct(added, 50)
            row["added_matched"] = int(len(added))
    return result


def _download(downloader, transport, sec, where: Path, dl_spec):
    """The paper-size bundle over ``transport``, as ``ldt node bench`` takes it: over TUF with the CAV's route,
    limits and selection step first (security on; the latency runs from the image request), else over the
    signed index. A selection that fails or picks another target is the result's reason."""
    if isinstance(sec.trust, (str, Path)):
        return downloader([transport], sec.trust, out_dir=where, chunk_timeout_s=10.0).download("paper-size")
    d = downloader([transport], sec.trust, out_dir=where, route=(1, "right"), state_dir=where / "state",
                   chunk_timeout_s=10.0, deadline_s=dl_spec.deadline_s, min_rate_kbps=dl_spec.min_rate_kbps or None,
                   min_rate_after_s=dl_spec.min_rate_after_s)
    sel = d.select()
    if not sel.ok or sel.name != "paper-size":
        raise RuntimeError(f"TUF selection through the netns link failed: {sel}")
    return d.download("paper-size")


def run_relay_side(object_counts=(1, 25), seconds: float = 5.0, repeat: int = 3,
                   mmwave: str = "mmwave-60ghz", security: tuple[str, ...] = ("off",)) -> dict[str, Any]:
    """The socket-relay figures of the same cases (``bench.run_bench`` with the same ``security`` modes,
    1 CAV, the TCP download ``repeat`` times one at a time, over the same ``mmwave`` profile), in a process
    of its own."""
    code = ("import json, sys; from testbed.nodes.bench import run_bench; "
            "a = json.loads(sys.argv[1]); print(json.dumps(run_bench(**a)))")
    kwargs = {"cav_counts": [1], "object_counts": list(object_counts), "seconds": seconds,
              "download_counts": [1] * max(1, repeat), "transports": ["tcp"], "mmwave": mmwave,
              "warm_probe_hz": None, "security": list(security)}
    out = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], capture_output=True, text=True,
                         timeout=900)
    if out.returncode != 0:
        raise RuntimeError(f"the socket-relay bench failed: {out.stderr[-1000:]}")
    data = json.loads(out.stdout.strip().splitlines()[-1])
    return {"cp": data["cp"], "downloads": [r for r in data["downloads"] if r["transport"] == "tcp"]}


def _f(x, fmt=".2f") -> str:
    return "-" if x is None else format(x, fmt)


def _same_security(rows: list[dict[str, Any]], mode: str) -> list[dict[str, Any]]:
    """The relay rows of one security mode (a row without the key is security off, as before it had one)."""
    return [row for row in rows if row.get("security", "off") in (mode, None)]


def format_netns_table(r: dict[str, Any], relays: dict[str, Any] | None = None) -> str:
    """The netns figures of one security mode, and the socket relays' of the same mode beside them."""
    mode = r.get("security", "off")
    by_k = {row["objects"]: row for row in _same_security((relays or {}).get("cp", []), mode)}
    lines = [f"CP, 1 CAV, 10 Hz, over {r['wifi']} (security {mode}); ms",
             f"{'objects':>7} {'mode':>7} {'p50':>7} {'p99':>7} {'link p50':>8} {'over link':>9} {'added p50':>9} "
             f"{'direct':>7} {'PDR':>6}"]
    for row in r["cp"]:
        over = None if row["latency_p50_ms"] is None or row["link_delay_p50_ms"] is None else \
            row["latency_p50_ms"] - row["link_delay_p50_ms"]
        lines.append(f"{row['objects']:>7} {'netns':>7} {_f(row['latency_p50_ms']):>7} {_f(row['latency_p99_ms']):>7} "
                     f"{_f(row['link_delay_p50_ms']):>8} {_f(over):>9} {_f(row['added_p50_ms']):>9} "
                     f"{_f(row['direct_p50_ms']):>7} {row['pdr']:>6.3f}"
                     + (f"  {row['refused']} refused" if row.get("refused") else ""))
        rel = by_k.get(row["objects"])
        if rel is not None:
            over = None if rel["latency_p50_ms"] is None or rel.get("link_delay_p50_ms") is None else \
                rel["latency_p50_ms"] - rel["link_delay_p50_ms"]
            lines.append(f"{'':>7} {'relays':>7} {_f(rel['latency_p50_ms']):>7} {_f(rel['latency_p99_ms']):>7} "
                         f"{_f(rel.get('link_delay_p50_ms')):>8} {_f(over):>9} {_f(rel.get('added_p50_ms')):>9} "
                         f"{_f(rel.get('direct_p50_ms')):>7} {rel['pdr_mean']:>6.3f}")
    cc = ", ".join(sorted(set((r.get("tcp_cc") or {}).values()))) or "the host's"
    lines += ["", f"download of the paper-size bundle over {r['mmwave']} TCP ({cc} in the namespaces), 1 CAV "
              f"(security {mode}); ms",
              f"{'mode':>7} {'MB':>6} {'to last byte':>12} {'trace window':>12} {'x window':>8} {'mean-rate':>9}"]
    for row in r["downloads"]:
        lines.append(f"{'netns':>7} {row['bytes'] / 1e6:>6.2f} {_f(row['ms'], '.1f'):>12} "
                     f"{_f(row['window_ms'], '.1f'):>12} {_f(row['x_window']):>8} {_f(row['expected_ms'], '.1f'):>9}"
                     + ("" if row["ok"] else f"  failed: {row['reason']}"))
    for row in _same_security((relays or {}).get("downloads", []), mode):
        lines.append(f"{'relays':>7} {row['bytes'] / 1e6:>6.2f} {_f(row['mean_ms'], '.1f'):>12} "
                     f"{_f(row['window_expected_ms'], '.1f'):>12} {_f(row['x_window_mean']):>8} "
                     f"{_f(row['expected_ms'], '.1f'):>9}"
                     + (f"  failed: {', '.join(row['failed'])}" if row.get("failed") else ""))
    return "\n".join(lines)
