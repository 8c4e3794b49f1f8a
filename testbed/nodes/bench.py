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

* **Security on and off, side by side** (``security``, default both): each
  case above runs in each mode, interleaved row by row (on, off; then off,
  on), over links of the same profiles and seeds. *On* is issue 17's
  security as ``ldt run`` has it by default: the closed bus (a CA of the
  bench's own, ``bus.stage_bus``; mutual TLS on the TCP endpoints, a
  password on every session, the RSU's access control of
  ``bus.access_control``), CP signed by the RSU (``cp_auth.CpSigner``) and
  verified by each CAV session (``cp_auth.CpVerifier``), and the agent
  download over TUF (``tuf_repo.publish_store``; the CAV's route, deadline
  and minimum rate). *Off*: open ``tcp/``/``udp/`` sessions, plain CP (the
  CAV's checks without a signature), the signed-index download. A CAV's CP
  latency runs to its receipt, as ``ldt run``'s ``cp_rx`` (the CAV checks a
  message after it); the checks' own time and the latency to the accepted
  message are given beside it, and a refused message counts as lost (and in
  the ``refused`` column). Each mode has its
  RSU process; its private keys and passwords live in a secrets folder
  outside the bench's temporary folder (``pki.RunSecrets``), deleted at the
  end.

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

import contextlib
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
from testbed.nodes import bus, pki
from testbed.nodes import cp_message as cpm
from testbed.nodes.bench_rsu import RSU_ID, RSU_NUMERIC_ID
from testbed.nodes.cp_auth import CpRejected, CpVerifier, VerifierConfig, load_certs, stage_cp_pki
from testbed.nodes.runtime import GcWatch
from testbed.nodes.summary import link_packets
from testbed.runs.plan import (
    BusPlan,
    CavPlan,
    CpPlan,
    DownloadPlan,
    DrivePlan,
    LinkPlan,
    Plan,
    RsuPlan,
    resolve_link_profile,
)
from testbed.runs.scenario import CpSpec, DownloadSpec, DriveSpec

__all__ = ["run_bench", "format_table", "paper_size_bundle", "CP_RATE_HZ", "SECURITY_MODES", "interleave",
           "security_plan"]

CP_RATE_HZ = 10.0  # the RSU's CP rate, the rate the fidelity target is judged at
CP_TARGET_MS = 0.5  # CP p50 over the link's delay at CP_RATE_HZ (issue 5; issue 17: with security on)
DOWNLOAD_TARGET_X = 1.10  # a download over a link: time to the last byte / what the link offered ("window")
SECURITY_MODES = ("on", "off")  # issue 17's security: all of it, none of it
CAV_PROCESS = "bench-cavs"  # the bench's CAV sessions, one CAV process on the closed bus
BENCH_RANGE_M = 60.0  # the plausibility range the CAVs check: objects_message puts objects within 30 m a side
CREDENTIALS_VALID_S = 6 * 3600.0  # the bench's CA and CP certificates (a 20-CAV bench takes minutes)

#: Seconds the bench's parts take on a busy 2-core host (``--cavs 1,5 --objects 1,25 --seconds 2
#: --downloads 1,5``, both security modes, at load 4-8: 68 s in all, 24 s of it the start): the start
#: (keys, the paper-size bundle, the links and RSU processes), each CAV session opened through its
#: lossy Wi-Fi link, what a CP row adds to its own seconds, a download row (n downloads at once) and
#: the end (stopping, reading the packet logs). They weigh the progress display's steps
#: (``planned_s``), so its estimate holds from the first row on; only the shares matter.
PLAN_S = {"start": 20.0, "session": 0.9, "cp_row_extra": 0.3, "download": 0.4, "download_per_cav": 0.5,
          "raw": 0.5, "end": 1.0, "end_per_cp_row": 0.1}


def planned_s(cav_counts, object_counts, seconds: float, download_counts, transports, security,
              warm_probe_hz: float | None) -> dict[str, float]:
    """The expected seconds of each kind of the bench's parts, in all (``PLAN_S``): ``start``,
    ``sessions``, ``cp``, ``downloads``, ``end`` and ``total``, as ``run_bench`` reports them."""
    modes = len(security)
    cp_rows = len(cav_counts) * len(object_counts) * modes
    warm_rows = modes if warm_probe_hz else 0
    dl = [t for t in transports if t != "raw"]
    out = {"start": PLAN_S["start"],
           "sessions": PLAN_S["session"] * max(cav_counts) * modes,
           "cp": cp_rows * (seconds + PLAN_S["cp_row_extra"])
           + warm_rows * (min(seconds, 3.0) + PLAN_S["cp_row_extra"]),
           "downloads": len(dl) * modes * sum(download_s(n) for n in download_counts)
           + (PLAN_S["raw"] if "raw" in transports else 0.0),
           "end": PLAN_S["end"] + PLAN_S["end_per_cp_row"] * (cp_rows + warm_rows)}
    out["total"] = sum(out.values())
    return out


def download_s(n: int) -> float:
    """The expected seconds of a download row of ``n`` CAVs downloading at once."""
    return PLAN_S["download"] + PLAN_S["download_per_cav"] * n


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


def interleave(modes: tuple[str, ...], row: int) -> tuple[str, ...]:
    """The order the security modes take for the ``row``-th case: on, off; then off, on; ... so that
    neither always goes first (onto a host the other one has just loaded, or into caches it warmed)."""
    return tuple(modes) if row % 2 == 0 else tuple(reversed(modes))


def _record(cls, **given):
    """A plan record with ``given`` and None elsewhere (fields no reader of the bench's plan uses)."""
    return cls(**{f.name: None for f in dataclasses.fields(cls)} | given)


def security_plan(run_dir: Path, cav_ids: list[str]) -> Plan:
    """The bench as the closed bus sees it: one RSU (``RSU_ID``) and the bench's CAV sessions as one
    CAV process (``CAV_PROCESS``) of that RSU. ``bus.stage_bus`` issues the credentials from it and
    ``bus.access_control`` grants what ``ldt run``'s RSU grants its CAVs; only the ids are real, the
    bench starts no node from it."""
    return dataclasses.replace(
        links_only_plan(run_dir, []), bus=BusPlan(mode="closed"),
        rsus={RSU_ID: _record(RsuPlan, id=RSU_ID, numeric_id=RSU_NUMERIC_ID)},
        cavs={c: _record(CavPlan, id=c, rsu=RSU_ID) for c in cav_ids}, cav_processes={CAV_PROCESS: tuple(cav_ids)})


@dataclasses.dataclass
class Security:
    """What one security mode of the bench gives its RSU and its CAV sessions."""

    mode: str
    cav_identity: bus.Identity | None = None
    """The CAV sessions' credentials on the closed bus; None: open sessions."""
    rsu_args: tuple[str, ...] = ()
    """The RSU process's credentials and CP signing key (``bench_rsu``'s options)."""
    cp_certs: dict = dataclasses.field(default_factory=dict)
    """The RSU certificates that chain to the CP root (signed CP); empty: plain CP."""
    trust: Any = None
    """The downloader's trust: a ``download.TufRoot`` (TUF), else the operator's public key (signed index)."""

    @property
    def tcp(self) -> str:
        """The TCP endpoints' protocol: ``tls`` on the closed bus."""
        return "tls" if self.cav_identity is not None else "tcp"

    def verifier(self) -> CpVerifier:
        """A CAV session's CP checks (its own replay window), as ``cp_auth.verifier_for`` makes them."""
        return CpVerifier(VerifierConfig(rsu=RSU_ID, numeric_id=RSU_NUMERIC_ID, signed=bool(self.cp_certs),
                                         origin_xy=(0.0, 0.0), range_m=BENCH_RANGE_M,
                                         max_bytes=cpm.MAX_OBJECT_MESSAGE_BYTES + cpm.TRAILER_BYTES),
                          dict(self.cp_certs))


def store_acl(acl: dict[str, Any], cav_ids: list[str]) -> dict[str, Any]:
    """The RSU's access control with each CAV's agents keys (``K.agents_for(rsu, cav)/**``, where a run's
    RSU serves that CAV's store) moved to where the bench's RSU serves its one store: right below
    ``K.agents(rsu)`` (``bench_rsu``). The same CAV identity, the same messages; nothing else changes."""
    own = {bus.K.agents_for(RSU_ID, c) + "/**" for c in cav_ids}
    out = json.loads(json.dumps(acl))
    for rule in out.get("rules", []):
        rule["key_exprs"] = [bus.K.agents(RSU_ID) + "/**" if k in own else k for k in rule["key_exprs"]]
    return out


def stage_security(tmp: Path, secrets: pki.RunSecrets, store_dir: Path, operator_key, chunk_kib: int,
                   cav_ids: list[str], plan: Plan | None = None) -> Security:
    """Issue 17's security for the bench, staged as ``ldt run`` stages it: the closed bus's
    credentials (certificates to ``tmp/keys/bus``, keys and passwords to ``secrets``), the RSU's CP
    key and certificate, and the store's TUF metadata signed by ``operator_key``. ``plan``: the
    bench's plan to issue the certificates from (default ``security_plan``; the netns bench's names
    its TUN and harness addresses)."""
    from testbed.bundles.tuf_repo import TufKeys, publish_store
    from testbed.nodes.download import TufRoot

    plan = bus.stage_bus(plan or security_plan(tmp, cav_ids), secrets, valid_s=CREDENTIALS_VALID_S)
    acl = tmp / "rsu-acl.json"
    acl.write_text(json.dumps(store_acl(bus.access_control(plan, "rsu", RSU_ID), cav_ids)), encoding="utf-8")
    now = time.time()
    cp = stage_cp_pki({RSU_ID: RSU_NUMERIC_ID}, tmp / "keys" / "cp", secrets.write, now, CREDENTIALS_VALID_S)
    files = publish_store(store_dir, TufKeys.generate(operator_key), chunk_size=chunk_kib * 1024)
    certs = Path(plan.bus.certs)  # type: ignore[arg-type]
    return Security(
        "on", bus.Identity(pki.credentials(secrets, certs, pki.identity_name("cav", CAV_PROCESS))),
        ("--bus-certs", str(certs), "--secrets", str(secrets.dir), "--acl", str(acl),
         "--cp-key", str(cp.keys[RSU_ID]), "--cp-cert", str(cp.certs[RSU_ID])),
        load_certs(cp.root_cert, [cp.certs[RSU_ID]], now), TufRoot(files["root.json"], (operator_key.public_key(),)))


@contextlib.contextmanager
def _as(identity: bus.Identity | None):
    """Sessions opened inside present ``identity`` (the bus's identity is the process's)."""
    before = bus.current_identity()
    bus.use_identity(identity)
    try:
        yield
    finally:
        bus.use_identity(before)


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

    def __init__(self, run_dir: Path, store_dir: Path, chunk_kib: int, listen: list[str], mode: str = "off",
                 extra: tuple[str, ...] = ()) -> None:
        argv = [sys.executable, "-m", "testbed.nodes.bench_rsu", "--store", str(store_dir), "--chunk-kib",
                str(chunk_kib), "--lowlatency", *extra]
        for ep in listen:
            argv += ["--listen", ep]
        super().__init__(f"RSU (security {mode})", argv, run_dir / f"rsu-{mode}.stderr",
                         json.dumps({"op": "stop"}) + "\n")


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


class _Side:
    """One security mode's half of the bench: its RSU process and ports, its CAVs' relays and sessions."""

    def __init__(self, sec: Security, nmax: int) -> None:
        self.sec, self.mode = sec, sec.mode
        self.cp_port, self.tcp_port = bus.free_udp_port(), bus.free_port()
        self.quic_port, self.direct_port = bus.free_udp_port(), bus.free_port()
        self.ports = [(bus.free_udp_port(), bus.free_port(), bus.free_udp_port()) for _ in range(nmax)]
        self.rsu: RsuProcess | None = None
        # per CAV session (-1: the direct session): (seq, send ns, receipt ns, accepted ns) of what it took
        self.recv: dict[int, list[tuple[int, int, int, int]]] = {i: [] for i in range(-1, nmax)}
        self.verifiers = [sec.verifier() for _ in range(nmax)]
        self.refused = 0
        self.check_ns: list[int] = []  # how long each accepted message's checks took
        self.cav_sessions: list[zenoh.Session] = []

    def link(self, i: int, role: str) -> str:
        return f"{self.mode}.cav-{i + 1}.{role}"

    def links(self, wifi_profile, mmwave_profile) -> list[LinkPlan]:
        """Its CAVs' links: the same profiles and seeds in either mode."""
        out = []
        for i, (w, m, q) in enumerate(self.ports):
            out.append(LinkPlan(name=self.link(i, "wifi"), role="wifi", profile=wifi_profile, seed=100 + i,
                                udp=((f"127.0.0.1:{w}", f"127.0.0.1:{self.cp_port}"),), tcp=()))
            out.append(LinkPlan(name=self.link(i, "mmwave"), role="mmwave", profile=mmwave_profile, seed=200 + i,
                                udp=((f"127.0.0.1:{q}", f"127.0.0.1:{self.quic_port}"),),
                                tcp=((f"127.0.0.1:{m}", f"127.0.0.1:{self.tcp_port}"),)))
        return out

    def listen(self) -> list[str]:
        return [bus.endpoint("udp", self.cp_port), bus.endpoint(self.sec.tcp, self.tcp_port),
                bus.endpoint("udp", self.quic_port, reliable_udp=True), bus.endpoint(self.sec.tcp, self.direct_port)]

    def on_cp(self, i: int):
        """CAV session ``i``'s CP callback: the receipt (as ``ldt run``'s CAV stamps ``cp_rx.recv_ns``),
        then the CAV's checks; a message they accept is recorded with both instants (-1: the direct
        session, the middleware alone: no checks). The RSU's 16-byte hello is recorded unchecked (seq 0)."""
        verifier = self.verifiers[i] if i >= 0 else None

        def cb(sample):
            t = time.time_ns()
            b = sample.payload.to_bytes()
            if verifier is None or len(b) == 16:
                self.recv[i].append((int.from_bytes(b[12:16], "little"),
                                     int.from_bytes(b[cpm.SEND_TIME_OFFSET:cpm.SEND_TIME_OFFSET + 8], "little"), t, t))
                return
            try:
                msg = verifier.check(b, t)
            except CpRejected:
                self.refused += 1
                return
            done = time.time_ns()
            self.check_ns.append(done - t)
            self.recv[i].append((msg.seq, msg.send_time_ns, t, done))
        return cb


def run_bench(cav_counts=(1, 5, 10, 20), object_counts=(1, 10, 25, 50), seconds: float = 5.0,
              download_counts=(1, 5, 10, 20), transports=("tcp", "quic", "direct", "raw"), wifi: str = "wifi-5ghz",
              mmwave: str = "mmwave-60ghz", chunk_kib: int = 256, depth: int = 6, warm_probe_hz: float | None = 200.0,
              security: tuple[str, ...] = SECURITY_MODES, progress: bool = False) -> dict[str, Any]:
    """The bench (module doc); ``security``: the modes each case runs in, interleaved (``SECURITY_MODES``);
    ``progress``: on stderr, the share done and the time left (``testbed.progress``, weighed by
    ``planned_s``), and a line per row."""
    from testbed.progress import JobProgress

    if not security or set(security) - set(SECURITY_MODES) or len(set(security)) != len(security):
        raise ValueError(f"security {security!r}: one or both of {SECURITY_MODES}")
    with JobProgress("node bench", total=planned_s(cav_counts, object_counts, seconds, download_counts, transports,
                                                   security, warm_probe_hz)["total"],
                     enabled=progress, count=False, step="start") as bar:
        return _run_bench(cav_counts, object_counts, seconds, download_counts, transports, wifi, mmwave,
                          chunk_kib, depth, warm_probe_hz, security, bar)


def _run_bench(cav_counts, object_counts, seconds, download_counts, transports, wifi, mmwave, chunk_kib, depth,
               warm_probe_hz, security, bar) -> dict[str, Any]:
    from testbed.nodes.download import Downloader
    from testbed.nodes.transport import ZenohTransport

    sys.setswitchinterval(0.0005)
    say = bar.note
    nmax = max(max(cav_counts), max(download_counts) if download_counts else 0)
    result: dict[str, Any] = {"cp": [], "cp_warm": [], "downloads": [], "wifi": wifi, "mmwave": mmwave,
                              "seconds": seconds, "warm_probe_hz": warm_probe_hz, "security": list(security)}
    dl_spec = DownloadSpec()
    # the CAVs' process: its imports' objects frozen out of the collector before anything is timed (a
    # full pass over them took 244 ms here), and every pass timed until the bench ends, also on an error
    with GcWatch() as gc_watch, tempfile.TemporaryDirectory(prefix="ldt-node-bench-") as tmp, \
            pki.RunSecrets.create("node-bench") as secrets:
        gc_watch.freeze()
        tmp = Path(tmp)
        keys = generate_key(tmp / "op.key", tmp / "op.pub")
        store_dir = tmp / "store"
        store_dir.mkdir()
        operator_key = load_private_key(keys.private)
        bundle = paper_size_bundle(store_dir, operator_key)
        size = sum(p.stat().st_size for p in bundle.iterdir())
        secs = {"off": Security("off", trust=keys.public)}
        if "on" in security:
            secs["on"] = stage_security(tmp, secrets, store_dir, operator_key, chunk_kib,
                                        [f"cav-{i + 1}" for i in range(nmax)])
        sides = [_Side(secs[m], nmax) for m in security]
        wifi_profile, mmwave_profile = resolve_link_profile(wifi), resolve_link_profile(mmwave)
        links: list[LinkPlan] = [lk for side in sides for lk in side.links(wifi_profile, mmwave_profile)]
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
        try:
            # as ldt run's object-mode RSU and CAVs: the CP sessions on zenoh's low-latency transport,
            # the download clients on the normal one (bus module doc)
            for side in sides:
                side.rsu = RsuProcess(tmp, store_dir, chunk_kib, side.listen(), side.mode, side.sec.rsu_args)
            say(f"links up: {len(links)} relays; RSU up (security {', '.join(security)}); bundle {size / 1e6:.2f} MB")
            gc_watch.freeze()
            bar.advance(PLAN_S["start"], step="CP")
            # ---- CP
            for side in sides:
                with _as(side.sec.cav_identity):
                    direct = bus.client_via(bus.endpoint(side.sec.tcp, side.direct_port), lowlatency=True)
                sessions.append(direct)
                direct.declare_subscriber(bus.K.cp_direct(RSU_ID), side.on_cp(-1))  # the mirror, put after the CAVs'

            def open_cav(side: _Side, i: int) -> zenoh.Session:
                # the handshake and the first declarations are best-effort datagrams over a lossy link:
                # a session that did not open, or opened deaf, is opened again (as ldt run's CAVs do)
                for _attempt in range(6):
                    try:
                        with _as(side.sec.cav_identity):
                            s = bus.client_via(bus.endpoint("udp", side.ports[i][0]), timeout_ms=1000,
                                               lowlatency=True)
                    except zenoh.ZError:
                        continue
                    s.declare_subscriber(bus.K.cp(RSU_ID), side.on_cp(i))
                    side.recv[i].clear()
                    for _ in range(8):
                        time.sleep(0.05)
                        side.rsu.ask({"op": "hello"}, timeout_s=10.0)  # type: ignore[union-attr]
                    time.sleep(0.1)
                    if side.recv[i]:
                        return s
                    s.close()
                raise RuntimeError(f"CAV {i + 1} (security {side.mode}): no working session through its Wi-Fi "
                                   "link after 6 tries")

            def cp_row(side: _Side, n: int, k: int, rate_hz: float, duration_s: float) -> dict[str, Any]:
                for v in side.recv.values():
                    v.clear()
                side.refused = 0
                side.check_ns.clear()
                m = max(1, int(round(duration_s * rate_hz)))
                t0 = time.time_ns()
                sent = side.rsu.ask({"op": "cp", "objects": k, "rate_hz": rate_hz, "messages": m},  # type: ignore
                                    timeout_s=duration_s + 30.0)
                first_seq = sent["first_seq"]
                time.sleep(0.3)
                t1 = time.time_ns()
                lat, acc, pdrs, msgs = [], [], [], {}
                for i in range(n):
                    rows = [r for r in side.recv[i] if r[0] >= first_seq]
                    pdrs.append(len({r[0] for r in rows}) / m)
                    lat.extend((r[2] - r[1]) / 1e6 for r in rows)
                    acc.extend((r[3] - r[1]) / 1e6 for r in rows)
                    msgs[i] = sorted((r[1], r[2]) for r in rows)
                dlat = [(r[2] - r[1]) / 1e6 for r in side.recv[-1] if r[0] >= first_seq]
                return {
                    "security": side.mode, "cavs": n, "objects": k, "rate_hz": rate_hz, "bytes": sent["bytes"],
                    "messages": m, "latency_p50_ms": _pct(lat, 50), "latency_p99_ms": _pct(lat, 99),
                    "accepted_p50_ms": _pct(acc, 50),
                    "pdr_mean": float(np.mean(pdrs)), "pdr_min": float(np.min(pdrs)), "refused": side.refused,
                    "check_p50_us": _pct(np.asarray(side.check_ns) / 1e3, 50),
                    "direct_p50_ms": _pct(dlat, 50), "direct_p99_ms": _pct(dlat, 99),
                    "t0_ns": t0, "t1_ns": t1, "_links": [side.link(i, "wifi") for i in range(n)], "_messages": msgs}

            by_mode = {side.mode: side for side in sides}
            case = 0
            for n in cav_counts:
                for side in sides:
                    while len(side.cav_sessions) < n:
                        s = open_cav(side, len(side.cav_sessions))
                        side.cav_sessions.append(s)
                        sessions.append(s)
                        bar.advance(PLAN_S["session"])
                time.sleep(0.5)
                for k in object_counts:
                    for mode in interleave(security, case):
                        bar.update(step=f"CP {n} CAVs x {k} objects, security {mode}")
                        row = cp_row(by_mode[mode], n, k, CP_RATE_HZ, seconds)
                        bar.advance(seconds + PLAN_S["cp_row_extra"])
                        result["cp"].append(row)
                        say(f"CP {n} CAVs x {k} objects, security {mode}: p50 {row['latency_p50_ms']:.2f} ms, "
                            f"PDR {row['pdr_mean']:.3f}")
                    case += 1
                if warm_probe_hz and n == cav_counts[0]:
                    # the same path with the host kept awake by the message rate itself: the
                    # difference to the 10 Hz row is what waking idle CPUs costs on the host
                    for mode in interleave(security, case):
                        row = cp_row(by_mode[mode], n, object_counts[0], warm_probe_hz, min(seconds, 3.0))
                        bar.advance(min(seconds, 3.0) + PLAN_S["cp_row_extra"])
                        result["cp_warm"].append(row)
                        say(f"CP {n} CAVs at {warm_probe_hz:g} Hz, security {mode}: p50 {row['latency_p50_ms']:.2f} ms")
                    case += 1
            for side in sides:
                for s in side.cav_sessions:
                    s.close()
                    sessions.remove(s)
            # ---- downloads
            gc_watch.freeze()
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

            def download_into(results: list, selections: list, i: int, session: zenoh.Session, side: _Side,
                              transport: str, n: int) -> None:
                """Download the paper-size bundle over one CAV session into results[i] (one thread each):
                over TUF with the CAV's route and limits (security on), its selection step first as
                ``ldt run``'s CAV takes it (selections[i]: the metadata refreshed and the route's target
                chosen; the download's latency then runs from the image request); else the signed index."""
                tr = ZenohTransport("mmwave", lambda _t: session, bus.K.agents(RSU_ID), depth=depth)
                where = tmp / f"dl-{side.mode}-{transport}-{n}-{i}"
                if isinstance(side.sec.trust, (str, Path)):
                    d = Downloader([tr], side.sec.trust, out_dir=where, chunk_timeout_s=10.0)
                else:
                    d = Downloader([tr], side.sec.trust, out_dir=where, route=(1, "right"), state_dir=where / "state",
                                   chunk_timeout_s=10.0, deadline_s=dl_spec.deadline_s,
                                   min_rate_kbps=dl_spec.min_rate_kbps or None,
                                   min_rate_after_s=dl_spec.min_rate_after_s)
                    selections[i] = sel = d.select()
                    if not sel.ok or sel.name != "paper-size":
                        return
                results[i] = d.download("paper-size")

            for transport in transports:
                if transport == "raw":
                    payload = b"".join((bundle / f).read_bytes() for f in sorted(p.name for p in bundle.iterdir()))
                    t0, t1 = raw_tcp_transfer(raw_port, raw_server, payload)  # type: ignore[arg-type]
                    ms = (t1 - t0) / 1e6
                    result["downloads"].append(row_of("raw", 1, [ms], [window_expected_ms("raw.mmwave", t0)],
                                                      security=None, loaded_mean_ms=None,
                                                      rate_mbps_mean=size * 8 / (ms * 1e3), retries=0))
                    say(f"raw TCP through the relay: {ms:.1f} ms (expected {expected_ms:.1f})")
                    bar.advance(PLAN_S["raw"])
                    continue
                for n in download_counts:
                    for mode in interleave(security, case):
                        bar.update(step=f"download {transport} x {n}, security {mode}")
                        side = by_mode[mode]
                        dl_sessions = []
                        with _as(side.sec.cav_identity):
                            for i in range(n):
                                ep = {"tcp": bus.endpoint(side.sec.tcp, side.ports[i][1]),
                                      "quic": bus.endpoint("udp", side.ports[i][2], reliable_udp=True),
                                      "direct": bus.endpoint(side.sec.tcp, side.direct_port)}[transport]
                                dl_sessions.append(bus.client_via(ep, timeout_ms=3000))
                        results: list = [None] * n
                        selections: list = [None] * n
                        ths = [threading.Thread(target=download_into,
                                                args=(results, selections, i, dl_sessions[i], side, transport, n))
                               for i in range(n)]
                        [t.start() for t in ths]
                        [t.join() for t in ths]
                        for s in dl_sessions:
                            s.close()
                        ok_at = [i for i, r in enumerate(results) if r is not None and r.ok]
                        ok = [results[i] for i in ok_at]
                        times = [r.latency_to_last_byte_ms for r in ok]
                        # the direct session has no link: the mean-rate figure is its only yardstick
                        windows = [window_expected_ms(side.link(i, "mmwave"), results[i].t_request_ns)
                                   if transport != "direct" else expected_ms for i in ok_at]
                        reasons = sorted({str(r.reason) for r in results if r is not None and not r.ok} |
                                         {f"select: {sel.reason or sel.name}" for sel in selections
                                          if sel is not None and (not sel.ok or sel.name != "paper-size")})
                        chosen = [sel.metadata_ms for sel in selections if sel is not None and sel.ok]
                        loaded = float(np.mean([r.latency_to_loaded_ms for r in ok])) if ok else None
                        row = row_of(transport, n, times, windows, security=mode, loaded_mean_ms=loaded,
                                     rate_mbps_mean=float(np.mean([r.rate_mbps for r in ok])) if ok else None,
                                     retries=int(sum(r.retries for r in results if r is not None)), failed=reasons,
                                     metadata_mean_ms=float(np.mean(chosen)) if chosen else None,
                                     work_mean_ms=float(np.mean([r.work_ms for r in ok])) if ok else None)
                        if transport != "direct":  # each download's link and span, for its starved time below
                            row["_spans"] = [(side.link(i, "mmwave"), results[i].t_request_ns,
                                              results[i].t_last_byte_ns) for i in ok_at]
                        result["downloads"].append(row)
                        bar.advance(download_s(n))
                        say(f"download {transport} x {n}, security {mode}: mean {row['mean_ms']} ms "
                            f"(expected {expected_ms:.1f}){' failed: ' + ', '.join(reasons) if reasons else ''}")
                    case += 1
        finally:
            bar.update(step="stopping; link delays from the packet logs")
            for s in sessions:
                s.close()
            for side in sides:
                if side.rsu is not None:
                    side.rsu.stop()
            lp.stop()
            if raw_server is not None:
                raw_server.close()
        # link delays from the packet logs (written when the links process stopped)
        for row in result["cp"] + result["cp_warm"]:
            window = [(row.pop("t0_ns"), row.pop("t1_ns"))]
            messages = row.pop("_messages")
            delays, added = [], []
            for i, link in enumerate(row.pop("_links")):
                pk = link_packets(tmp, link, window, min_bytes=cpm.HEADER_BYTES)
                ingress, egress = pk["ingress_ns"].to_numpy(np.int64), pk["egress_ns"].to_numpy(np.int64)
                delays.append((egress - ingress) / 1e6)
                added.append(paired_excess_ms(messages[i], ingress, egress))
            d = np.concatenate(delays)
            row["link_delay_p50_ms"] = _pct(d, 50)
            row["link_delay_p99_ms"] = _pct(d, 99)
            a = np.concatenate(added)
            row["added_p50_ms"] = _pct(a, 50)
            row["added_matched"] = int(len(a))
        for row in result["downloads"]:
            spans = row.pop("_spans", None)
            if spans:
                idle = [starved_ms(tmp / "links" / f"{link}.parquet", t0, t1, delay_ms) for link, t0, t1 in spans]
                row["starved_mean_ms"] = float(np.mean(idle))
    result["gc"] = {"passes": gc_watch.count, "longest_ms": gc_watch.longest_ms, "total_ms": gc_watch.total_ms}
    bar.update(bar.total, step="")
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


def starved_ms(log_path: Path, t0_ns: int, t1_ns: int, delay_ms: float = 0.0) -> float:
    """Milliseconds in which a download's link could have sent but had nothing queued: from the link's
    packet log (down direction, delivered, entered in ``t0_ns..t1_ns``), the sum of the gaps between
    the time the link was free again (the latest scheduled egress so far less the link's base delay
    ``delay_ms``, which a packet gets after its turn on the capacity) and the next packet's arrival
    at the relay. What the bytes' late arrival from the RSU side cost a download, as against
    the link's own pace (a queue never empty: 0). Why: a download slower than its window is either
    the emulator holding bytes back or the endpoints not handing them over; this tells which."""
    from testbed.net.packet_log import read_packet_log

    if not log_path.exists():
        return float("nan")
    log = read_packet_log(log_path)
    d = log[(log["direction"] == "down") & (log["fate"] == "delivered") & (log["ingress_ns"] >= t0_ns)
            & (log["ingress_ns"] <= t1_ns)].sort_values("ingress_ns", kind="stable")
    if len(d) < 2 or d["scheduled_ns"].isna().any():
        return float("nan")
    ingress = d["ingress_ns"].to_numpy(np.int64)
    free = np.maximum.accumulate(d["scheduled_ns"].to_numpy(np.int64) - int(round(delay_ms * 1e6)))
    first = max(0, int(ingress[0] - t0_ns))  # the request's way up and the RSU's first reply
    return (first + float(np.clip(ingress[1:] - free[:-1], 0, None).sum())) / 1e6


def _f(x, fmt=".2f") -> str:
    return "-" if x is None else format(x, fmt)


def _verdict(value: float | None, limit: float) -> str:
    return "-" if value is None else "ok" if value <= limit else "MISS"


def format_table(r: dict[str, Any]) -> str:
    """The bench's table: a row per case and security mode, side by side, each with its target's verdict
    (CP: p50 over the link's delay at most ``CP_TARGET_MS`` at ``CP_RATE_HZ``; a download over a link:
    at most ``DOWNLOAD_TARGET_X`` times what the link offered it)."""
    lines = [f"CP over {r['wifi']} ({CP_RATE_HZ:g} Hz, {r['seconds']:g} s per row); link = delay the links applied to "
             "the same datagrams; over link = p50 latency - p50 link delay; added = p50 over messages of latency - "
             "the delay the link applied to that message; direct = a session with no link (middleware + Python "
             "only); latency to the receipt, as ldt run's cp_rx; accepted = p50 over the link's delay to the "
             "message the CAV's checks accepted (cp_auth.CpVerifier, after the receipt); check us = p50 of those "
             "checks; refused = messages they refused"]
    if r.get("security"):
        lines.append("security on = closed bus (mutual TLS on TCP, a password on every session, the RSU's access "
                     "control), CP signed by the RSU and verified by each CAV, agent download over TUF; off = open "
                     "bus, plain CP, the signed-index download")
    lines += ["", f"{'sec':>3} {'CAVs':>4} {'objects':>7} {'Hz':>5} {'bytes':>6} {'p50 ms':>7} {'p99 ms':>7} "
              f"{'link p50':>8} {'over link':>9} {'added':>6} {'direct p50':>10} {'direct p99':>10} {'PDR mean':>8} "
              f"{'PDR min':>7} {'accepted':>8} {'check us':>8} {'refused':>7} {'target':>9}"]
    for c in r["cp"] + r.get("cp_warm", []):
        over = (c["latency_p50_ms"] - c["link_delay_p50_ms"]) if c["latency_p50_ms"] is not None and \
            c["link_delay_p50_ms"] is not None else None
        rate = c.get("rate_hz", CP_RATE_HZ)
        accepted = (c["accepted_p50_ms"] - c["link_delay_p50_ms"]) if c.get("accepted_p50_ms") is not None and \
            c["link_delay_p50_ms"] is not None else None
        verdict = f"{_verdict(over, CP_TARGET_MS)}/{_verdict(accepted, CP_TARGET_MS)}" if rate == CP_RATE_HZ else "-"
        lines.append(f"{c.get('security') or '-':>3} {c['cavs']:>4} {c['objects']:>7} {rate:>5g} {c['bytes']:>6} "
                     f"{_f(c['latency_p50_ms']):>7} {_f(c['latency_p99_ms']):>7} {_f(c['link_delay_p50_ms']):>8} "
                     f"{_f(over, '+.2f'):>9} {_f(c.get('added_p50_ms'), '+.2f'):>6} "
                     f"{_f(c['direct_p50_ms'], '.3f'):>10} {_f(c['direct_p99_ms'], '.3f'):>10} "
                     f"{c['pdr_mean']:>8.3f} {c['pdr_min']:>7.3f} {_f(accepted, '+.2f'):>8} "
                     f"{_f(c.get('check_p50_us'), '.0f'):>8} {c.get('refused', 0):>7} {verdict:>9}")
    if r.get("cp_warm"):
        lines.append(f"(the {r['warm_probe_hz']:g} Hz row: the same path while the message rate keeps the host's CPUs "
                     f"awake; at {CP_RATE_HZ:g} Hz every message wakes an idle CPU first, which on a virtual machine "
                     "costs a VM exit; the target is judged on the 10 Hz rows)")
    lines.append(f"target: over link <= {CP_TARGET_MS:g} ms at {CP_RATE_HZ:g} Hz, judged at the receipt / at the "
                 "accepted message")
    lines += ["", f"agent download over {r['mmwave']}: expected = size / mean rate (IP bytes) + base delay; "
              "window = the bundle as TCP/IP packets through the link's capacity trace from each download's "
              "request on + base delay (what the link offered then: a blockage in the trace makes it longer); "
              "mean ms, from the image request to the last byte; select ms = TUF's selection step before it "
              "(metadata refreshed and verified, the route's target chosen: Downloader.select, as ldt run's CAV); "
              "work ms = mean ms less the downloader's waits for replies (its own checks, hashing, writes); "
              "starved ms = time the link could have sent with nothing queued (from its packet log: the "
              "bytes came late from the RSU's side, not held back by the link)",
              "",
              f"{'sec':>3} {'transport':>9} {'CAVs':>4} {'ok':>3} {'MB':>6} {'expected':>8} {'window':>7} "
              f"{'mean ms':>8} {'max ms':>8} {'x expected':>10} {'x window':>8} {'loaded ms':>9} {'Mbps':>7} "
              f"{'retries':>7} {'select ms':>9} {'work ms':>7} {'starved':>7} {'target':>6}"]
    for d in r["downloads"]:
        ratio = d["mean_ms"] / d["expected_ms"] if d["mean_ms"] else None
        verdict = "-" if d["transport"] == "direct" else "MISS" if d["ok"] < d["cavs"] else \
            _verdict(d.get("x_window_max"), DOWNLOAD_TARGET_X)
        lines.append(f"{d.get('security') or '-':>3} {d['transport']:>9} {d['cavs']:>4} {d['ok']:>3} "
                     f"{d['bytes'] / 1e6:>6.2f} {d['expected_ms']:>8.1f} {_f(d.get('window_expected_ms'), '.1f'):>7} "
                     f"{_f(d['mean_ms'], '.1f'):>8} {_f(d['max_ms'], '.1f'):>8} "
                     f"{_f(ratio):>10} {_f(d.get('x_window_mean')):>8} {_f(d['loaded_mean_ms'], '.1f'):>9} "
                     f"{_f(d['rate_mbps_mean'], '.0f'):>7} {d['retries']:>7} {_f(d.get('metadata_mean_ms'), '.1f'):>9} "
                     f"{_f(d.get('work_mean_ms'), '.1f'):>7} {_f(d.get('starved_mean_ms'), '.1f'):>7} {verdict:>6}"
                     + (f"  failed: {', '.join(d['failed'])}" if d.get("failed") else ""))
    lines.append(f"target: every download of a link transport done, its slowest at most {DOWNLOAD_TARGET_X:.2f}x its "
                 "window (direct: no link, no target)")
    lines.append("")
    lines.append("The CAVs and their downloads share one process (GIL); the RSUs and the links run in others; "
                 "all share the host's cores: the figures are this testbed's, not the radio's.")
    if r.get("gc"):  # that process's own stops
        g = r["gc"]
        lines.append("Its garbage collector (start-up objects frozen): "
                     + ", ".join(f"generation {k}: {g['passes'][k]} passes, longest {g['longest_ms'][k]:.1f} ms"
                                 for k in range(3)) + ".")
    return "\n".join(lines)
