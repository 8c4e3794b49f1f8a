"""Scale and fidelity of the V2I services: CP and agent download against the configured links.

``ldt node bench`` measures, in one run on the host it runs on:

* **CP vs CAVs and objects**: one RSU (a process of its own,
  ``testbed.nodes.bench_rsu``: a zenoh peer serving what ``ldt run``'s RSU
  serves) sends CP messages at 10 Hz to N CAV client sessions (N = 1, 5, 10, 20),
  each through its own Wi-Fi link (``wifi-5ghz``: a relay of its own, in a
  separate links process, the same code ``ldt run`` uses), with k objects per
  message (k = 1 .. 50). Per (N, k): CP latency p50 / p99 over all CAVs, PDR
  (mean and worst CAV), and the delay the links themselves applied to the
  same datagrams (from their packet logs): CP latency minus link delay is
  what the relay, zenoh and Python add, read two ways: the difference of the
  two p50s ("over link"), and message by message ("added": p50 of each
  message's latency less the delay its own datagram got, ``paired_excess_ms``).
  A direct client session (no relay) receives the same messages on the
  RSU's mirror key, put right after the CAVs' key as the RSU node does (on
  the CAVs' own key it took its turn in zenoh's fan-out before them and
  delayed their CP): the middleware's own cost, in the same run.
* **CP with the host awake** (``warm_probe_hz``, default 200 Hz): the first
  row again, 1 CAV, at a message rate that keeps the CPUs from idling. At
  10 Hz the relay's datagram and the subscriber's wake-up each find an idle
  CPU, and on a virtual machine without guest halt-polling (a Firecracker
  microVM, for one) that wake-up is a VM exit, which costs zenoh's direct
  path more at 10 Hz than at 1 kHz (figures: docs/nodes.md). The difference
  is the host's, not the link emulator's; the targets are judged on the
  10 Hz rows.
* **Download vs CAVs**: N CAVs download a paper-sized bundle (a 36-1700-1700-3
  actor, 11.8 MB, signed) at the same time, each over its own mmWave link
  (``mmwave-60ghz``), with the chunked, verified downloader of the CAVs, once
  over zenoh/TCP through the TCP relay and once over zenoh's reliable UDP
  (QUIC, ``?rel=1``) through the UDP relay, and once on a direct session
  (no link: what zenoh, Python and the downloader cost). Per N: time to the last byte
  (mean, max) against ``size / rate + delay`` of the link (delay: the profile's
  base one-way delay), with the rate read two ways: the capacity trace's
  long-run mean ("expected"), and what the trace offered during that very
  download ("window": the bundle, as full-size TCP segments with their
  headers, pushed through an idle copy of the link's trace server, at the
  link's clock origin, from the request on). The
  mmWave trace has two body blockages per 5 s at ~60 % capacity, so a
  download that meets one takes longer than the mean says, by design of the
  profile; the window figure is the one that tells the emulator's fidelity.
* **Raw TCP** (transport ``raw``, once, 1 CAV): the same number of bytes as a
  plain TCP request and reply through one more mmWave relay, no middleware
  (``raw_tcp_transfer``): what the link emulator alone costs a transfer,
  against the same window yardstick.

Three processes, as in ``ldt run``: the links (every relay, one reactor),
the RSU, and this one with every CAV session and downloader (their GIL is
shared, and all three share the host's cores), so the numbers are what this
testbed achieves on that host, not what the radio could; the table says so.
With the RSU in this process too, the relay's queue ran dry for milliseconds
at a time in mid-download while the CAV side held the GIL, and the link's
trace offered capacity that went unused (read from the packet logs against
an idle copy of the link's rate server; the figures: docs/nodes.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from testbed.bundles.signing import generate_key, load_private_key, sign_bundle
from testbed.net.realtime import DEFAULT_PRESET
from testbed.net.realtime import load_config as load_realtime
from testbed.nodes import bus
from testbed.nodes import cp_message as cpm
from testbed.nodes.bench_rsu import RSU_ID
from testbed.nodes.summary import link_packets
from testbed.runs.plan import CpPlan, DownloadPlan, DrivePlan, LinkPlan, Plan, resolve_link_profile
from testbed.runs.scenario import CpSpec, DownloadSpec, DriveSpec

__all__ = ["run_bench", "format_table", "paper_size_bundle", "CP_RATE_HZ"]

CP_RATE_HZ = 10.0  # the RSU's CP rate, the rate the fidelity target is judged at


def paper_size_bundle(directory: Path, private_key, hidden: int = 1700) -> Path:
    """An untrained agent of the paper's size (11-13 MB), saved and signed as a real bundle."""
    from testbed.rl.bundle import save_bundle
    from testbed.rl.td3bc import TD3BC, Normalizer, TD3BCConfig

    cfg = TD3BCConfig(hidden_sizes=(hidden, hidden))
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, cfg.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(256, cfg.act_dim)).astype(np.float32)
    agent = TD3BC(cfg, Normalizer.fit(obs, act, cfg), seed=0)
    path = save_bundle(directory / "paper-size", agent, {"intersection": "intersection-1", "direction": "right"})
    sign_bundle(path, private_key)
    return path


class _Child:
    """A helper process of the bench: says ``{"event": "ready", ...}`` on a stdout line, then
    answers each command line on stdin with one JSON line; its stderr goes to a file."""

    def __init__(self, what: str, argv: list[str], stderr_path: Path, stop_line: str,
                 ready_timeout_s: float = 60.0) -> None:
        self.what, self.stderr_path, self.stop_line = what, stderr_path, stop_line
        self._stderr = open(stderr_path, "wb")
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
                                     text=True)
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True, name=f"bench-{what}-stdout").start()
        try:
            while True:
                msg = self._next(ready_timeout_s, "while starting")
                if msg.get("event") == "ready":
                    self.ready = msg
                    return
        except BaseException:
            self.stop(grace_s=1.0)
            raise

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self._lines.put(line)
        self._lines.put(None)

    def _next(self, timeout_s: float, doing: str) -> dict[str, Any]:
        """The next JSON line; RuntimeError with the stderr's tail if the child died or said nothing."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"the bench's {self.what} process said nothing for {timeout_s:g} s {doing}; "
                                   f"its stderr ends: {self._tail()}") from None
            if line is None:
                self._lines.put(None)  # the end stays the end for the next reader
                raise RuntimeError(f"the bench's {self.what} process exited {doing} (rc {self.proc.wait()}); "
                                   f"its stderr ends: {self._tail()}")
            try:
                msg = json.loads(line)
            except ValueError:
                continue  # not a protocol line
            if isinstance(msg, dict):
                return msg

    def _tail(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")[-2000:]

    def ask(self, command: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        """Send one command, return its answer; RuntimeError if refused, silent or dead."""
        try:
            self.proc.stdin.write(json.dumps(command) + "\n")  # type: ignore[union-attr]
            self.proc.stdin.flush()  # type: ignore[union-attr]
        except OSError:
            pass  # it died: _next says so
        answer = self._next(timeout_s, f"after {command.get('op')!r}")
        if "error" in answer:
            raise RuntimeError(f"the bench's {self.what} process refused {command}: {answer['error']}")
        return answer

    def stop(self, grace_s: float = 20.0) -> None:
        """Ask it to stop (its stop line, then the end of stdin); killed after ``grace_s``."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(self.stop_line)  # type: ignore[union-attr]
                self.proc.stdin.close()  # type: ignore[union-attr]
            except OSError:
                pass
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()


class LinksProcess(_Child):
    """The links of a bench in a separate process (``ldt node links``), so relays do not share our GIL."""

    def __init__(self, run_dir: Path, links: list[LinkPlan]) -> None:
        self.run_dir = run_dir
        self.plan_path = links_only_plan(run_dir, links).write(run_dir)
        super().__init__("links", [sys.executable, "-m", "testbed.cli", "node", "links", "--plan",
                                   str(self.plan_path), "--id", "links"], run_dir / "links.stderr", "stop\n")
        # link name -> its clock origin (the trace's time 0)
        self.epochs_ns: dict[str, int] = {k: int(v) for k, v in self.ready.get("epochs_ns", {}).items()}


def links_only_plan(run_dir: Path, links: list[LinkPlan]) -> Plan:
    """A plan with links and no node (what the links process needs): the bench's own CAVs and RSU
    are not planned nodes. The scenario blocks take the scenario's defaults; nothing reads them."""
    download = DownloadSpec()
    return Plan(run_dir=str(run_dir), scenario="node-bench", seed=0, duration_s=0.0, warmup_s=0.0, cloud_listen="",
                trust="", cp=CpPlan(**dataclasses.asdict(CpSpec())),
                download=DownloadPlan(**{**dataclasses.asdict(download), "prefer": tuple(download.prefer)}),
                drive=DrivePlan(**dataclasses.asdict(DriveSpec())), rsus={}, cavs={}, links=tuple(links),
                cav_processes={}, faults=(), links_realtime=load_realtime(DEFAULT_PRESET))


class RsuProcess(_Child):
    """The bench's RSU in a separate process (``testbed.nodes.bench_rsu``): CP publisher and agent store."""

    def __init__(self, run_dir: Path, store_dir: Path, chunk_kib: int, listen: list[str]) -> None:
        argv = [sys.executable, "-m", "testbed.nodes.bench_rsu", "--store", str(store_dir), "--chunk-kib",
                str(chunk_kib), "--lowlatency"]
        for ep in listen:
            argv += ["--listen", ep]
        super().__init__("RSU", argv, run_dir / "rsu.stderr", json.dumps({"op": "stop"}) + "\n")


def paired_excess_ms(messages: list[tuple[int, int]], ingress_ns: np.ndarray, egress_ns: np.ndarray,
                     match_ns: int = 3_000_000) -> np.ndarray:
    """Per message, how much later than the link's own delay it reached the application (ms):
    (receive - send) - (link egress - link ingress) of the datagram that carried it.

    ``messages``: (send ns, receive ns) of the received messages; ``ingress_ns``/``egress_ns``: the
    link's delivered datagrams, sorted by ingress. A message's datagram is the first one that
    entered the link within ``match_ns`` after its send and left before its receipt (messages are
    100 ms apart at 10 Hz, 5 ms at 200 Hz). Why paired: p50(latency) - p50(link delay) mixes the
    shape of the link's delay distribution (jitter, fragments, capacity ticks) into the figure;
    this is the relay, zenoh and Python alone, message by message."""
    out = []
    for send, recv in messages:
        j = int(np.searchsorted(ingress_ns, send, side="left"))
        if j < len(ingress_ns) and ingress_ns[j] - send < match_ns and egress_ns[j] <= recv:
            out.append(((recv - send) - (egress_ns[j] - ingress_ns[j])) / 1e6)
    return np.asarray(out, dtype=float)


def _pct(a, q) -> float | None:
    return float(np.percentile(a, q)) if len(a) else None


def raw_tcp_transfer(via_port: int, server: socket.socket, payload: bytes, timeout_s: float = 30.0) -> tuple[int, int]:
    """A plain TCP request and reply through a link relay listening on ``via_port`` whose target
    is ``server`` (a listening socket of this process): 1 byte up, ``payload`` down. Returns
    (request sent, last byte received) in ns. No middleware, no hashing: what the link emulator
    alone costs a transfer, beside what zenoh and the downloader add to the same bytes."""
    done: dict[str, BaseException] = {}

    def serve() -> None:
        try:
            conn, _ = server.accept()
            with conn:
                conn.settimeout(timeout_s)
                conn.recv(1)
                view = memoryview(payload)
                for o in range(0, len(payload), 1 << 16):  # 64 KiB writes, as zenoh writes its batches:
                    conn.sendall(view[o:o + (1 << 16)])  # one huge write is first copied, then sent
        except BaseException as exc:  # noqa: BLE001 - reported by the caller
            done["error"] = exc

    server.settimeout(timeout_s)
    th = threading.Thread(target=serve, daemon=True, name="bench-raw-server")
    th.start()
    with socket.create_connection(("127.0.0.1", via_port), timeout=timeout_s) as c:
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        time.sleep(0.2)  # the relay opens its upstream connection
        t0 = time.time_ns()
        c.sendall(b"?")
        got = 0
        while got < len(payload):
            n = len(c.recv(1 << 20))
            if n == 0:
                break
            got += n
        t1 = time.time_ns()
    th.join(timeout_s)
    if "error" in done or got < len(payload):
        raise RuntimeError(f"raw TCP transfer through the relay: {got} of {len(payload)} B ({done.get('error')!r})")
    return t0, t1


def run_bench(cav_counts=(1, 5, 10, 20), object_counts=(1, 10, 25, 50), seconds: float = 5.0,
              download_counts=(1, 5, 10, 20), transports=("tcp", "quic", "direct", "raw"), wifi: str = "wifi-5ghz",
              mmwave: str = "mmwave-60ghz", chunk_kib: int = 256, depth: int = 6, warm_probe_hz: float | None = 200.0,
              progress=None) -> dict[str, Any]:
    from testbed.nodes.download import Downloader
    from testbed.nodes.transport import ZenohTransport

    sys.setswitchinterval(0.0005)
    say = progress or (lambda s: None)
    nmax = max(max(cav_counts), max(download_counts) if download_counts else 0)
    result: dict[str, Any] = {"cp": [], "cp_warm": [], "downloads": [], "wifi": wifi, "mmwave": mmwave,
                              "seconds": seconds, "warm_probe_hz": warm_probe_hz}
    with tempfile.TemporaryDirectory(prefix="ldt-node-bench-") as tmp:
        tmp = Path(tmp)
        keys = generate_key(tmp / "op.key", tmp / "op.pub")
        store_dir = tmp / "store"
        store_dir.mkdir()
        bundle = paper_size_bundle(store_dir, load_private_key(keys.private))
        size = sum(p.stat().st_size for p in bundle.iterdir())
        cp_port, tcp_port = bus.free_udp_port(), bus.free_port()
        quic_port, direct_port = bus.free_udp_port(), bus.free_port()
        links: list[LinkPlan] = []
        ports = []
        wifi_profile, mmwave_profile = resolve_link_profile(wifi), resolve_link_profile(mmwave)
        for i in range(nmax):
            w, m, q = bus.free_udp_port(), bus.free_port(), bus.free_udp_port()
            ports.append((w, m, q))
            links.append(LinkPlan(name=f"cav-{i + 1}.wifi", role="wifi", profile=wifi_profile, seed=100 + i,
                                  udp=((f"127.0.0.1:{w}", f"127.0.0.1:{cp_port}"),), tcp=()))
            links.append(LinkPlan(name=f"cav-{i + 1}.mmwave", role="mmwave", profile=mmwave_profile, seed=200 + i,
                                  udp=((f"127.0.0.1:{q}", f"127.0.0.1:{quic_port}"),),
                                  tcp=((f"127.0.0.1:{m}", f"127.0.0.1:{tcp_port}"),)))
        raw_server = raw_port = None
        if "raw" in transports:  # one more mmWave link, as CAV 1's, in front of a plain TCP server
            raw_server = socket.create_server(("127.0.0.1", 0))
            raw_port = bus.free_port()
            links.append(LinkPlan(name="raw.mmwave", role="mmwave", profile=mmwave_profile, seed=200, udp=(),
                                  tcp=((f"127.0.0.1:{raw_port}", f"127.0.0.1:{raw_server.getsockname()[1]}"),)))
        try:
            lp = LinksProcess(tmp, links)
        except BaseException:
            if raw_server is not None:
                raw_server.close()
            raise
        sessions: list[zenoh.Session] = []
        rsu: RsuProcess | None = None
        try:
            # as ldt run's object-mode RSU and CAVs: the CP sessions on zenoh's low-latency transport,
            # the download clients on the normal one (bus module doc)
            rsu = RsuProcess(tmp, store_dir, chunk_kib, [
                bus.endpoint("udp", cp_port), bus.endpoint("tcp", tcp_port),
                bus.endpoint("udp", quic_port, reliable_udp=True), bus.endpoint("tcp", direct_port)])
            say(f"links up: {len(links)} relays; RSU up; bundle {size / 1e6:.2f} MB")
            # ---- CP
            recv: dict[int, list[tuple[int, int, int]]] = {i: [] for i in range(-1, nmax)}

            def on(i):
                def cb(sample):
                    t = time.time_ns()
                    b = sample.payload.to_bytes()
                    recv[i].append((int.from_bytes(b[12:16], "little"),
                                    int.from_bytes(b[cpm.SEND_TIME_OFFSET:cpm.SEND_TIME_OFFSET + 8], "little"), t))
                return cb

            direct = bus.client_via(bus.endpoint("tcp", direct_port), lowlatency=True)
            sessions.append(direct)
            direct.declare_subscriber(bus.K.cp_direct(RSU_ID), on(-1))  # the RSU's mirror, put after the CAVs'
            cav_sessions: list[zenoh.Session] = []

            def open_cav(i: int) -> zenoh.Session:
                # the handshake and the first declarations are best-effort datagrams over a lossy link:
                # a session that did not open, or opened deaf, is opened again (as ldt run's CAVs do)
                for _attempt in range(6):
                    try:
                        s = bus.client_via(bus.endpoint("udp", ports[i][0]), timeout_ms=1000, lowlatency=True)
                    except zenoh.ZError:
                        continue
                    s.declare_subscriber(bus.K.cp(RSU_ID), on(i))
                    recv[i].clear()
                    for _ in range(8):
                        time.sleep(0.05)
                        rsu.ask({"op": "hello"}, timeout_s=10.0)
                    time.sleep(0.1)
                    if recv[i]:
                        return s
                    s.close()
                raise RuntimeError(f"CAV {i + 1}: no working session through its Wi-Fi link after 6 tries")

            def cp_row(n: int, k: int, rate_hz: float, duration_s: float) -> dict[str, Any]:
                for v in recv.values():
                    v.clear()
                m = max(1, int(round(duration_s * rate_hz)))
                t0 = time.time_ns()
                sent = rsu.ask({"op": "cp", "objects": k, "rate_hz": rate_hz, "messages": m},
                               timeout_s=duration_s + 30.0)
                first_seq = sent["first_seq"]
                time.sleep(0.3)
                t1 = time.time_ns()
                lat, pdrs, msgs = [], [], {}
                for i in range(n):
                    rows = [r for r in recv[i] if r[0] >= first_seq]
                    pdrs.append(len({r[0] for r in rows}) / m)
                    lat.extend((r[2] - r[1]) / 1e6 for r in rows)
                    msgs[i] = sorted((r[1], r[2]) for r in rows)
                dlat = [(r[2] - r[1]) / 1e6 for r in recv[-1] if r[0] >= first_seq]
                return {
                    "cavs": n, "objects": k, "rate_hz": rate_hz, "bytes": sent["bytes"], "messages": m,
                    "latency_p50_ms": _pct(lat, 50), "latency_p99_ms": _pct(lat, 99),
                    "pdr_mean": float(np.mean(pdrs)), "pdr_min": float(np.min(pdrs)),
                    "direct_p50_ms": _pct(dlat, 50), "direct_p99_ms": _pct(dlat, 99),
                    "t0_ns": t0, "t1_ns": t1, "_messages": msgs}

            for n in cav_counts:
                while len(cav_sessions) < n:
                    s = open_cav(len(cav_sessions))
                    cav_sessions.append(s)
                    sessions.append(s)
                time.sleep(0.5)
                for k in object_counts:
                    row = cp_row(n, k, CP_RATE_HZ, seconds)
                    result["cp"].append(row)
                    say(f"CP {n} CAVs x {k} objects: p50 {row['latency_p50_ms']:.2f} ms, PDR {row['pdr_mean']:.3f}")
                if warm_probe_hz and n == cav_counts[0]:
                    # the same path with the host kept awake by the message rate itself: the
                    # difference to the 10 Hz row is what waking idle CPUs costs on the host
                    row = cp_row(n, object_counts[0], warm_probe_hz, min(seconds, 3.0))
                    result["cp_warm"].append(row)
                    say(f"CP {n} CAVs at {warm_probe_hz:g} Hz: p50 {row['latency_p50_ms']:.2f} ms")
            for s in cav_sessions:
                s.close()
                sessions.remove(s)
            # ---- downloads
            wprof = mmwave_profile.build()  # the profile the links process runs, as planned
            r_spec = wprof.down.rate
            rate = (math.inf if r_spec is None else r_spec.mbps if r_spec.mbps is not None
                    else r_spec.trace.mean_mbps(wprof.down.mtu))
            delay_ms = wprof.down.delay.base_ms if wprof.down.delay else 0.0
            expected_ms = size * 8 / (rate * 1e6) * 1e3 + delay_ms

            def window_expected_ms(link: str, t0_ns: int) -> float:
                epoch = lp.epochs_ns.get(link)
                return expected_ms if epoch is None else download_window_ms(wprof, size, epoch, t0_ns)

            def row_of(transport: str, n: int, times: list[float], windows: list[float], **more) -> dict[str, Any]:
                x = [t / w for t, w in zip(times, windows)]
                return {"transport": transport, "cavs": n, "ok": len(times), "bytes": size,
                        "expected_ms": expected_ms, "mean_ms": float(np.mean(times)) if times else None,
                        "window_expected_ms": float(np.mean(windows)) if windows else None,
                        "x_window_mean": float(np.mean(x)) if x else None,
                        "x_window_max": float(np.max(x)) if x else None,
                        "max_ms": float(np.max(times)) if times else None, **more}

            def download_into(results: list, i: int, session: zenoh.Session, transport: str, n: int) -> None:
                """Download the paper-size bundle over one CAV session into results[i] (one thread each)."""
                tr = ZenohTransport("mmwave", lambda _t: session, bus.K.agents(RSU_ID), depth=depth)
                d = Downloader([tr], keys.public, out_dir=tmp / f"dl-{transport}-{n}-{i}", chunk_timeout_s=10.0)
                results[i] = d.download("paper-size")

            for transport in transports:
                if transport == "raw":
                    payload = b"".join((bundle / f).read_bytes() for f in sorted(p.name for p in bundle.iterdir()))
                    t0, t1 = raw_tcp_transfer(raw_port, raw_server, payload)  # type: ignore[arg-type]
                    ms = (t1 - t0) / 1e6
                    result["downloads"].append(row_of("raw", 1, [ms], [window_expected_ms("raw.mmwave", t0)],
                                                      loaded_mean_ms=None, rate_mbps_mean=size * 8 / (ms * 1e3),
                                                      retries=0))
                    say(f"raw TCP through the relay: {ms:.1f} ms (expected {expected_ms:.1f})")
                    continue
                for n in download_counts:
                    dl_sessions = []
                    for i in range(n):
                        ep = {"tcp": bus.endpoint("tcp", ports[i][1]),
                              "quic": bus.endpoint("udp", ports[i][2], reliable_udp=True),
                              "direct": bus.endpoint("tcp", direct_port)}[transport]
                        dl_sessions.append(bus.client_via(ep, timeout_ms=3000))
                    results: list = [None] * n
                    ths = [threading.Thread(target=download_into, args=(results, i, dl_sessions[i], transport, n))
                           for i in range(n)]
                    [t.start() for t in ths]
                    [t.join() for t in ths]
                    for s in dl_sessions:
                        s.close()
                    ok_at = [i for i, r in enumerate(results) if r is not None and r.ok]
                    ok = [results[i] for i in ok_at]
                    times = [r.latency_to_last_byte_ms for r in ok]
                    # the direct session has no link: the mean-rate figure is its only yardstick
                    windows = [window_expected_ms(f"cav-{i + 1}.mmwave", results[i].t_request_ns)
                               if transport != "direct" else expected_ms for i in ok_at]
                    row = row_of(transport, n, times, windows,
                                 loaded_mean_ms=float(np.mean([r.latency_to_loaded_ms for r in ok])) if ok else None,
                                 rate_mbps_mean=float(np.mean([r.rate_mbps for r in ok])) if ok else None,
                                 retries=int(sum(r.retries for r in results if r is not None)))
                    result["downloads"].append(row)
                    say(f"download {transport} x {n}: mean {row['mean_ms']} ms (expected {expected_ms:.1f})")
        finally:
            for s in sessions:
                s.close()
            if rsu is not None:
                rsu.stop()
            lp.stop()
            if raw_server is not None:
                raw_server.close()
        # link delays from the packet logs (written when the links process stopped)
        for row in result["cp"] + result["cp_warm"]:
            window = [(row.pop("t0_ns"), row.pop("t1_ns"))]
            messages = row.pop("_messages")
            delays, added = [], []
            for i in range(row["cavs"]):
                pk = link_packets(tmp, f"cav-{i + 1}.wifi", window, min_bytes=cpm.HEADER_BYTES)
                ingress, egress = pk["ingress_ns"].to_numpy(np.int64), pk["egress_ns"].to_numpy(np.int64)
                delays.append((egress - ingress) / 1e6)
                added.append(paired_excess_ms(messages[i], ingress, egress))
            d = np.concatenate(delays)
            row["link_delay_p50_ms"] = _pct(d, 50)
            row["link_delay_p99_ms"] = _pct(d, 99)
            a = np.concatenate(added)
            row["added_p50_ms"] = _pct(a, 50)
            row["added_matched"] = int(len(a))
    return result


def download_window_ms(profile, nbytes: int, epoch_ns: int, t0_ns: int) -> float:
    """Milliseconds the link's down direction needs for a TCP stream of ``nbytes`` asked for at
    ``t0_ns``: its IP packets (full-size segments of MTU - 40 B payload, plus their 40 B of
    TCP/IPv4 headers, as the TCP relay counts them) through an idle copy of its rate server at
    the link's clock origin ``epoch_ns`` (so a capacity trace is read from the same instant the
    relay was at), plus the base one-way delay. What the link offered that transfer, where
    ``size / mean rate`` is what it offers on average."""
    from testbed.net.impairments.shaper import ConstantRateServer, TraceServer
    from testbed.net.profile import TCP_IPV4_OVERHEAD_BYTES

    down = profile.down
    delay_ms = down.delay.base_ms if down.delay else 0.0
    if down.rate is None:
        return delay_ms
    wire = nbytes + TCP_IPV4_OVERHEAD_BYTES * math.ceil(nbytes / (down.mtu - TCP_IPV4_OVERHEAD_BYTES))
    if down.rate.trace is not None:
        server = TraceServer(down.rate.trace, down.mtu, wire, epoch_ns)
    else:
        server = ConstantRateServer(down.rate.mbps, wire, epoch_ns)
    return (server.admit(t0_ns, wire) - t0_ns) / 1e6 + delay_ms


def _f(x, fmt=".2f") -> str:
    return "-" if x is None else format(x, fmt)


def format_table(r: dict[str, Any]) -> str:
    lines = [f"CP over {r['wifi']} ({CP_RATE_HZ:g} Hz, {r['seconds']:g} s per row); link = delay the links applied to "
             "the same datagrams; over link = p50 latency - p50 link delay; added = p50 over messages of latency - "
             "the delay the link applied to that message; direct = a session with no link (middleware + Python "
             "only)", "",
             f"{'CAVs':>4} {'objects':>7} {'Hz':>5} {'bytes':>6} {'p50 ms':>7} {'p99 ms':>7} {'link p50':>8} "
             f"{'over link':>9} {'added':>6} {'direct p50':>10} {'direct p99':>10} {'PDR mean':>8} {'PDR min':>7}"]
    for c in r["cp"] + r.get("cp_warm", []):
        over = (c["latency_p50_ms"] - c["link_delay_p50_ms"]) if c["latency_p50_ms"] is not None and \
            c["link_delay_p50_ms"] is not None else None
        lines.append(f"{c['cavs']:>4} {c['objects']:>7} {c.get('rate_hz', CP_RATE_HZ):>5g} {c['bytes']:>6} "
                     f"{_f(c['latency_p50_ms']):>7} {_f(c['latency_p99_ms']):>7} {_f(c['link_delay_p50_ms']):>8} "
                     f"{_f(over, '+.2f'):>9} {_f(c.get('added_p50_ms'), '+.2f'):>6} "
                     f"{_f(c['direct_p50_ms'], '.3f'):>10} {_f(c['direct_p99_ms'], '.3f'):>10} "
                     f"{c['pdr_mean']:>8.3f} {c['pdr_min']:>7.3f}")
    if r.get("cp_warm"):
        lines.append(f"(the {r['warm_probe_hz']:g} Hz row: the same path while the message rate keeps the host's CPUs "
                     f"awake; at {CP_RATE_HZ:g} Hz every message wakes an idle CPU first, which on a virtual machine "
                     "costs a VM exit; the target is judged on the 10 Hz rows)")
    lines += ["", f"agent download over {r['mmwave']}: expected = size / mean rate (IP bytes) + base delay; "
              "window = the bundle as TCP/IP packets through the link's capacity trace from each download's "
              "request on + base delay (what the link offered then: a blockage in the trace makes it longer)", "",
              f"{'transport':>9} {'CAVs':>4} {'ok':>3} {'MB':>6} {'expected':>8} {'window':>7} {'mean ms':>8} "
              f"{'max ms':>8} {'x expected':>10} {'x window':>8} {'loaded ms':>9} {'Mbps':>7} {'retries':>7}"]
    for d in r["downloads"]:
        ratio = d["mean_ms"] / d["expected_ms"] if d["mean_ms"] else None
        lines.append(f"{d['transport']:>9} {d['cavs']:>4} {d['ok']:>3} {d['bytes'] / 1e6:>6.2f} "
                     f"{d['expected_ms']:>8.1f} {_f(d.get('window_expected_ms'), '.1f'):>7} "
                     f"{_f(d['mean_ms'], '.1f'):>8} {_f(d['max_ms'], '.1f'):>8} "
                     f"{_f(ratio):>10} {_f(d.get('x_window_mean')):>8} {_f(d['loaded_mean_ms'], '.1f'):>9} "
                     f"{_f(d['rate_mbps_mean'], '.0f'):>7} {d['retries']:>7}")
    lines.append("")
    lines.append("The CAVs and their downloads share one process (GIL); the RSU and the links run in two others; "
                 "all share the host's cores: the figures are this testbed's, not the radio's.")
    return "\n".join(lines)
