"""``ldt link bench``: does the emulator do what its profile says, and how fast is it?

Every check runs the relay in a child process (its own interpreter, as ``ldt link
run`` would), drives it from this process over loopback, and measures a direct
loopback path the same way in the same run. One-way delays use the kernel's
receive stamp (SO_TIMESTAMPNS) against the sender's ``time.time_ns()`` just
before ``sendto``, so the receiver's own scheduling does not enter the figure.

The host's noise is measured first (steal, the direct path's one-way p99, timer
lateness) and the timing targets are relative to it: |error| p99 <= max(0.3 ms,
1.5 x the direct path's p99), "void" when the noise alone exceeds that.

Checks (names for ``--only``):
  delay         added delay error at 1,000 and 10,000 datagrams/s (profile's base delay, no jitter)
  timing        the same for UDP at 1k/10k/20k and TCP segments at 1k/10k per second, on the host as
                it is and busy (a CPU-bound worker per core), the relay under each ``--variant``
  distribution  delay distribution (KS distance), lag-1 correlation and reordering with the profile's jitter
  loss          loss rate vs the 99 % binomial interval (Bernoulli) and Gilbert-Elliott burst length
  rate          shaped throughput, UDP 1-100 Mbps and TCP 1 Mbps-2 Gbps
  capacity      unshaped UDP datagrams/s and Gbps (64 KB), unshaped TCP Gbps; drops not asked for
Each result carries the configured value, the measured one, the target and a verdict.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pickle
import resource
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from testbed.errors import UserError
from testbed.net.profile import DelaySpec, DirectionSpec, LinkProfile, LossSpec, RateSpec, load_profile
from testbed.net.reactor import Reactor
from testbed.net.realtime import (
    DEFAULT_PRESET,
    PRESETS,
    RealtimeConfig,
    apply_thread_policy,
    reset_thread_policy,
    set_timer_slack_ns,
)
from testbed.net.realtime import load_config as load_realtime
from testbed.net.runtime import LinkRelay
from testbed.net.sockets import ANCILLARY_BYTES, enable_rx_stamps, grow_buffers, parse_ancillary

CHECKS = ("delay", "distribution", "loss", "rate", "capacity", "timing")
#: The probes' header: sequence number, sender's time_ns (the link shell's bench sends the same probes).
PROBE_HEADER = struct.Struct("<Qq")
LOOPBACK = "127.0.0.1"


# ============================================================================ relay in a child process


def child_main() -> None:
    """Entry of the relay child: pickled arguments (hex) on stdin, JSON lines on stdout."""

    profile, udp_targets, tcp_targets, seed, variant = pickle.loads(bytes.fromhex(sys.stdin.readline().strip()))
    variant = variant or Variant()  # pickled by the parent: $LDT_REALTIME does not choose it here
    reactor = Reactor(realtime=variant.realtime)
    tmp = tempfile.TemporaryDirectory(prefix="ldt-bench-") if variant.packet_log else None
    relay = LinkRelay(
        profile,
        udp=[((LOOPBACK, 0), tuple(t)) for t in udp_targets],
        tcp=[((LOOPBACK, 0), tuple(t)) for t in tcp_targets],
        seed=seed,
        reactor=reactor,
        log_path=os.path.join(tmp.name, "link.parquet") if tmp else None,
    )
    relay.start()
    reactor.start(name="ldt-bench-relay")
    burner = GilBurner() if variant.gil_thread else None
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"udp": relay.udp_addresses, "tcp": relay.tcp_addresses}), flush=True)
    sys.stdin.readline()  # "stop", or EOF when the parent died
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    counters = relay.counters()
    timing = reactor.run_sync(reactor.timing_info)
    if burner is not None:
        burner.stop()
    relay.stop(drain_s=0.2)
    reactor.close()
    own = None
    if tmp is not None:
        own = _relay_own_delays(os.path.join(tmp.name, "link.parquet"))
        tmp.cleanup()
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    print(json.dumps({"counters": counters, "cpu_s": cpu, "late_timers": timing["late_timers"], "timing": timing,
                      **({"relay_log": own} if own is not None else {})}), flush=True)


def _relay_own_delays(path: str) -> dict[str, list[int]]:
    """From the child's packet log, per delivered UP datagram (or TCP segment) in arrival order: the
    kernel's arrival stamp, the model's scheduled egress, the actual send (what the relay alone did
    to each) and its bytes."""
    from testbed.net.packet_log import read_packet_log

    log = read_packet_log(path)
    up = log[(log.direction == "up") & (log.fate == "delivered")].sort_values("ingress_ns", kind="stable")
    out = {k: up[f"{k}_ns"].astype("int64").tolist() for k in ("ingress", "scheduled", "egress")}
    out["bytes"] = up["bytes"].astype("int64").tolist()  # a TCP row is a segment: records map by their bytes
    return out


class GilBurner:
    """A pure-Python thread in the relay's process, standing in for zenoh callbacks or the log writer:
    it holds the GIL until the interpreter's switch interval makes it hand over."""

    def __init__(self) -> None:
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="gil-burner", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        x = 0
        while not self._stop:
            for i in range(1000):
                x += i * i

    def stop(self) -> None:
        self._stop = True
        self._thread.join()


@dataclasses.dataclass(frozen=True)
class Variant:
    """How the relay child is run: its reactor's realtime config, a packet log, a GIL-holding thread."""

    name: str = DEFAULT_PRESET
    realtime: RealtimeConfig = PRESETS[DEFAULT_PRESET]
    packet_log: bool = False
    gil_thread: bool = False


def parse_variant(text: str) -> Variant:
    """``CONFIG[+log][+gil]``: a realtime preset or YAML file, plus the relay process's extra load.

    ``+log`` writes the packet log (its writer thread shares the GIL), ``+gil`` adds a
    pure-Python busy thread; one-field overrides such as ``rt-timerfd`` (a preset minus a
    mechanism) are ``CONFIG-MECHANISM``.
    """
    parts = text.split("+")
    base, extras = parts[0], parts[1:]
    unknown = [e for e in extras if e not in ("log", "gil")]
    if unknown:
        raise UserError(f"--variant {text!r}: unknown extra {unknown[0]!r}; allowed: +log, +gil")
    name, *minus = base.split("-") if base not in PRESETS and not os.path.exists(base) else (base,)
    cfg = load_realtime(name)
    for m in minus:
        if m not in _MINUS:
            raise UserError(f"--variant {text!r}: cannot remove {m!r}; allowed: {', '.join(_MINUS)}")
        cfg = dataclasses.replace(cfg, **_MINUS[m])
    return Variant(name=text, realtime=cfg, packet_log="log" in extras, gil_thread="gil" in extras)


#: ``rt-NAME`` turns one mechanism of a preset off, for measuring each one against the rest.
_MINUS: dict[str, dict[str, Any]] = {
    "fifo": {"sched_fifo_priority": 0}, "mlock": {"lock_memory": False}, "timerfd": {"timerfd": False},
    "busypoll": {"busy_poll_us": 0}, "switch": {"switch_interval_us": 0.0}, "affinity": {"cpus": ()},
    "spin": {"spin_us": 0.0}, "gcfreeze": {"gc_freeze": False},
    # rt-compiled: the UDP relay's sends on reactor timers (Python) instead of the compiled release thread
    "compiled": {"release": "python"},
}


class RelayChild:
    """An emulated link running in its own interpreter, with listen ports chosen by the kernel."""

    def __init__(self, profile: LinkProfile, udp_targets=(), tcp_targets=(), seed: int = 1,
                 variant: Variant | None = None) -> None:
        self.args = pickle.dumps((profile, list(udp_targets), list(tcp_targets), seed, variant)).hex()
        self.proc: subprocess.Popen | None = None
        self.result: dict[str, Any] = {}

    def __enter__(self) -> RelayChild:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from testbed.net.bench import child_main; child_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        try:
            self.proc.stdin.write(self.args + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError("relay child exited before it was ready")
            ready = json.loads(line)
        except BaseException:
            self.proc.kill()
            self.proc.wait()
            raise
        self.udp = [tuple(a) for a in ready["udp"]]
        self.tcp = [tuple(a) for a in ready["tcp"]]
        return self

    def stop(self) -> dict[str, Any]:
        proc = self.proc
        if proc is None:
            return self.result
        if not self.result and proc.poll() is None:
            try:
                proc.stdin.write("stop\n")
                proc.stdin.flush()
                line = proc.stdout.readline()
                if line:
                    self.result = json.loads(line)
            except (BrokenPipeError, ValueError):
                pass
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for stream in (proc.stdin, proc.stdout):
            stream.close()
        self.proc = None
        return self.result

    def __exit__(self, *exc: Any) -> None:
        self.stop()


# ============================================================================ traffic


class UdpReceiver:
    """Collects (seq, sent_ns, kernel-received_ns, size) from one socket on a thread. ``host``: where it
    listens (loopback; a link shell's bench listens on 0.0.0.0, reached at the shell's peer address)."""

    def __init__(self, host: str = LOOPBACK) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        grow_buffers(self.sock, 32 * 1024 * 1024)
        enable_rx_stamps(self.sock)
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()
        self.port = self.address[1]
        self.rows: list[tuple[int, int, int, int]] = []
        self.kernel_drops = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        rows = self.rows
        while not self._stop:
            try:
                data, anc, _, _ = self.sock.recvmsg(65536, ANCILLARY_BYTES)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return
            t_rx, drops = parse_ancillary(anc, time.time_ns())
            if drops > self.kernel_drops:
                self.kernel_drops = drops
            seq, t_tx = PROBE_HEADER.unpack_from(data)
            rows.append((seq, t_tx, t_rx, len(data)))

    def finish(self, settle_s: float = 0.3) -> np.ndarray:
        time.sleep(settle_s)
        self._stop = True
        self._thread.join()
        self.sock.close()
        return np.array(self.rows, dtype=np.int64).reshape(-1, 4)


#: SCHED_FIFO priority of the pacing sender where a check asks for it: below the TCP receiver's and
#: the relay's, above the CPU-bound load, so that a busy host does not turn its gaps into bursts.
SENDER_FIFO_PRIORITY = 30


def send_udp(address, count: int, rate_pps: float, size: int, fifo_priority: int = 0) -> int:
    """Paced datagrams carrying sequence number and send time; returns the number sent.

    Pacing sleeps (it does not spin, so the relay and the receiver keep their CPU
    on this 2-core machine) and sends whatever is due on each wake-up: the mean
    rate is exact, gaps below the sleep resolution come as small bursts. Each
    datagram carries its own send stamp, so delay figures do not depend on pacing.
    ``fifo_priority``: pace at SCHED_FIFO (where granted; undone after): at normal priority under
    one CPU-bound worker per core the sender loses its core for milliseconds and then sends what it
    owes at once, and a check that needs its gaps (the distribution's "wide gap") measures the
    sender's bursts (docs/links.md, "The distribution check under load").
    """
    set_timer_slack_ns(1)
    if fifo_priority:
        apply_thread_policy(RealtimeConfig(sched_fifo_priority=fifo_priority))
    try:
        return _send_paced(address, count, rate_pps, size)
    finally:
        if fifo_priority:
            reset_thread_policy()


def _send_paced(address, count: int, rate_pps: float, size: int) -> int:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    grow_buffers(sock, 32 * 1024 * 1024)
    pad = b"\0" * (size - PROBE_HEADER.size)
    gap = 1e9 / rate_pps
    start = time.time_ns() + 5_000_000
    sent = 0
    for seq in range(count):
        ahead = start + int(seq * gap) - time.time_ns()
        if ahead > 0:
            time.sleep(ahead / 1e9)
        try:
            sock.sendto(PROBE_HEADER.pack(seq, time.time_ns()) + pad, address)
            sent += 1
        except (BlockingIOError, OSError):
            pass
    sock.close()
    return sent


def udp_run(count: int, rate_pps: float, size: int, via=None, profile=None, seed=1, variant=None,
            sender_fifo: int = 0):
    """Send through a relay child (when ``profile`` is given) or directly; returns rows and relay stats.
    ``sender_fifo``: the sender's SCHED_FIFO priority (``send_udp``)."""
    receiver = UdpReceiver()
    stats: dict[str, Any] = {}
    if profile is None:
        sent = send_udp(receiver.address, count, rate_pps, size, sender_fifo)
        rows = receiver.finish()
    else:
        with RelayChild(profile, udp_targets=[receiver.address], seed=seed, variant=variant) as child:
            sent = send_udp(child.udp[0], count, rate_pps, size, sender_fifo)
            rows = receiver.finish(settle_s=_settle_s(profile))
            stats = child.stop()
    stats["sent"] = sent
    stats["receiver_kernel_drops"] = receiver.kernel_drops
    return rows, stats


def _settle_s(profile: LinkProfile) -> float:
    d = profile.up.delay
    return 0.3 + (d.base_ms + 6 * d.jitter_ms) / 1e3


# ============================================================================ profiles derived for each check


def only_impairments(profile: LinkProfile, name: str, **up: Any) -> LinkProfile:
    """A profile whose both directions carry only the given impairments, no range or outages."""
    spec = DirectionSpec(mtu=max(profile.up.mtu, 1500), **up)
    return dataclasses.replace(profile, name=name, down=spec, up=spec, range_m=None, outages=())


def host_steal_ms() -> float:
    """CPU time the hypervisor took from this VM (all CPUs, /proc/stat 'steal'), in ms.

    On a shared VM the host may deschedule the guest for a millisecond or more; the
    relay cannot fire on time then, so each result says how much was stolen while it ran.
    """
    try:
        with open("/proc/stat") as handle:
            fields = handle.readline().split()
        return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _late_note(stats: dict) -> str:
    """Timers the relay fired late (the machine was busy): said next to the figures they bend."""
    late = stats.get("late_timers", 0)
    return f"; {late} late timers" if late else ""


def _verdict(ok: bool) -> str:
    return "pass" if ok else "FAIL"


def _q(a: np.ndarray, q: float) -> float:
    return float(np.quantile(a, q)) if len(a) else float("nan")


# ============================================================================ checks


def check_delay(profile: LinkProfile, quick: bool, seed: int) -> list[dict]:
    """Added delay error at 1,000 and 10,000/s with the relay as ``ldt link run`` starts it, judged
    against the direct path and the host's timer lateness of the same minute (``judge_timing``)."""
    base_ms = profile.up.delay.base_ms or 5.0
    p = only_impairments(profile, "delay-only", delay=DelaySpec(base_ms=base_ms))
    results = []
    for rate in (1000, 10_000):
        count = int(rate * (1.5 if quick else 8.0))
        steal0, t0 = host_steal_ms(), time.monotonic()
        lateness = timer_lateness_ms(None, waits=200)
        direct, dstats = udp_run(count, rate, 200)
        rows, stats = udp_run(count, rate, 200, profile=p, seed=seed)
        steal_share = (host_steal_ms() - steal0) / (1000 * (time.monotonic() - t0) * (os.cpu_count() or 1))
        direct_ms = (direct[:, 2] - direct[:, 1]) / 1e6
        relay_ms = (rows[:, 2] - rows[:, 1]) / 1e6
        added = relay_ms - float(np.median(direct_ms))
        err = np.abs(added - base_ms)
        raw = np.abs(relay_ms - base_ms)
        noise = max(0.0, lateness["p99_ms"] - 0.15)  # the default reactor spins 150 us ahead
        verdict, target, why = judge_timing(_q(err, 0.99), _q(direct_ms, 0.99), noise, steal_share,
                                            unasked_drops=max(stats["sent"] - len(rows), 0),
                                            direct_drops=max(dstats["sent"] - len(direct), 0))
        res = {
            "check": "delay",
            "what": f"added one-way delay at {rate} datagrams/s",
            "configured": f"{base_ms:g} ms",
            "measured": f"|err| p50 {_q(err, .5):.3f} ms, p99 {_q(err, .99):.3f} ms "
            f"(raw p50 {_q(raw, .5):.3f}, p99 {_q(raw, .99):.3f})" + _late_note(stats),
            "direct": f"one-way p50 {_q(direct_ms, .5):.3f} ms, p99 {_q(direct_ms, .99):.3f} ms; "
            f"timer lateness p99 {lateness['p99_ms']:.3f} ms",
            "target": f"|err| p99 <= {target:.3f} ms, no drop" + (f" [{why}]" if why and verdict != "FAIL" else ""),
            "values": {
                "err_p50_ms": _q(err, 0.5), "err_p99_ms": _q(err, 0.99),
                "raw_err_p50_ms": _q(raw, 0.5), "raw_err_p99_ms": _q(raw, 0.99),
                "direct_p50_ms": _q(direct_ms, 0.5), "direct_p99_ms": _q(direct_ms, 0.99),
                "received": len(rows), "sent": stats["sent"], "target_ms": target, "noise_ms": noise,
                "steal_share": steal_share,
            },
            "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(len(rows), 1),
            "verdict": verdict,
            "why": why,
        }
        results.append(res)
    return results


def check_distribution(profile: LinkProfile, quick: bool, seed: int, variant: Variant | None = None) -> list[dict]:
    """The sampler's shape (KS), lag-1 correlation and order through the relay (``variant``: how the relay
    child is timed; None: the default preset)."""
    from scipy import stats as st

    from testbed.net.distributions import cdf, moments

    d = profile.up.delay
    if d.jitter_ms == 0:
        d = DelaySpec(base_ms=d.base_ms or 5.0, jitter_ms=1.0, dist="normal", correlation=0.0)
    mean, sd = moments(d.dist)
    spread_ms = d.jitter_ms * max(sd, 1.0) * 8  # a gap wider than almost every jitter excursion
    rate = min(1000.0, 1000.0 / max(spread_ms, 1.0))
    count = 1500 if quick else 5000
    # The emulator's own constant offset (scheduler lateness + loopback), measured with the
    # same base delay and no jitter at the same packet rate, is subtracted so that the KS
    # distance judges the shape of the distribution; the delay check reports the offset.
    flat = only_impairments(profile, "jitter-off", delay=DelaySpec(base_ms=d.base_ms))
    base_rows, _ = udp_run(max(count // 3, 300), rate, 200, profile=flat, seed=seed, variant=variant,
                           sender_fifo=SENDER_FIFO_PRIORITY)
    base_rows = base_rows[np.argsort(base_rows[:, 0], kind="stable")]  # send order: the noise's lag-1
    base_err_ms = (base_rows[:, 2] - base_rows[:, 1]) / 1e6 - d.base_ms
    offset_ms = float(np.median(base_err_ms)) if len(base_err_ms) else 0.0
    rho_check = d.correlation if d.correlation > 0 else 0.5
    # the relay child keeps its packet log, so that each pass can also be judged on the relay's own
    # delays (kernel arrival to send), apart from the host's paths around it (sender, loopback)
    logged = dataclasses.replace(variant or Variant(), packet_log=True)
    passes = (
        ("wide gap", d, rate, True),
        ("wide gap, correlated", dataclasses.replace(d, correlation=rho_check), rate, True),
        ("gap below jitter", d, 2000.0, False),
    )
    results = []
    for label, spec, pps, judged in passes:
        rows, stats = udp_run(count, pps, 200, profile=only_impairments(profile, "jitter-only", delay=spec), seed=seed,
                              variant=logged, sender_fifo=SENDER_FIFO_PRIORITY)
        order = rows[np.argsort(rows[:, 2], kind="stable"), 0]
        reordered = int(np.sum(np.diff(order) < 0))
        rows = rows[np.argsort(rows[:, 0])]
        delay_ms = (rows[:, 2] - rows[:, 1]) / 1e6 - offset_ms
        x = (delay_ms - spec.base_ms) / spec.jitter_ms
        spec_cdf = functools.partial(cdf, spec.dist)
        ks = st.kstest(x, spec_cdf)
        ks_raw = float(st.kstest(x + offset_ms / spec.jitter_ms, spec_cdf).statistic)
        # KS critical distance at alpha = 0.01 for independent samples; an AR(1)-like sequence
        # carries fewer independent values: n_eff = n (1 - rho) / (1 + rho)
        n_eff = len(x) * (1 - spec.correlation) / (1 + spec.correlation)
        critical = 1.63 / math.sqrt(n_eff)
        lag1 = float(np.corrcoef(x[:-1], x[1:])[0, 1]) if len(x) > 2 else float("nan")
        # standard error of a lag-1 autocorrelation estimate: ~ (1 - rho^2) / sqrt(n); allow 4 of them
        lag1_tol = 4.0 * (1 - spec.correlation**2) / math.sqrt(len(x))
        ok = reordered == 0 and (not judged or (ks.statistic <= critical and abs(lag1 - spec.correlation) <= lag1_tol))
        # the host's share: how far the no-jitter run's own spread alone moves the shape (KS distance)
        host_noise = (base_err_ms - offset_ms) / spec.jitter_ms
        host_d = noise_ks_distance(spec_cdf, host_noise, x)
        lag1_host = noisy_lag1(spec.correlation, float(np.var(x - np.mean(x))), host_noise)
        own = relay_own_shape(stats.get("relay_log"), spec, spec_cdf, min_gap_ns=int(0.5e9 / pps))
        verdict, why = distribution_verdict(ok, judged, reordered, float(ks.statistic), critical, lag1,
                                            spec.correlation, lag1_tol, host_d, lag1_host, own, len(x))
        results.append({
            "check": "distribution",
            "what": f"delay {spec.dist} {spec.base_ms:g}+-{spec.jitter_ms:g} ms, rho {spec.correlation:g}, "
            f"{label} ({pps:.0f}/s)",
            "configured": f"{spec.dist}, lag-1 correlation {spec.correlation:g}, no reordering",
            "measured": f"KS D {ks.statistic:.4f} (crit {critical:.4f}), lag-1 {lag1:.3f}, reordered {reordered}"
            + _late_note(stats),
            "direct": f"emulator offset {offset_ms:.3f} ms (no-jitter run) subtracted; uncorrected D {ks_raw:.4f}",
            "target": (f"D <= crit, |lag1 - rho| <= {lag1_tol:.3f}, 0 reordered" if judged
                       else "0 reordered (order-keeping bends the shape: reported)") + (f" [{why}]" if why else ""),
            "values": {"ks_d": float(ks.statistic), "ks_d_uncorrected": ks_raw, "offset_ms": offset_ms,
                       "ks_d_host": host_d, "lag1_host": lag1_host,
                       "relay_log": {k: v for k, v in own.items()},
                       "ks_critical": critical, "lag1": lag1, "reordered": reordered,
                       "received": len(rows), "mean_ms": float(delay_ms.mean()),
                       "configured_mean_ms": spec.base_ms + spec.jitter_ms * mean},
            "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(len(rows), 1),
            "verdict": verdict,
            "why": why,
        })
    return results


def distribution_verdict(ok: bool, judged: bool, reordered: int, ks_d: float, critical: float, lag1: float,
                         rho: float, lag1_tol: float, host_d: float, lag1_host: float, own: dict,
                         received: int) -> tuple[str, str]:
    """PASS/FAIL of a distribution pass, or void where the host, not the relay, bent the shape.

    Void needs one of two measured facts, never a guess: the no-jitter run's spread alone explains
    the excess (D minus its share ``host_d`` within the critical distance, lag-1 within tolerance
    of the configured or the noisy value), or the relay's own delays, from its packet log (kernel
    arrival to send: the model's draw plus its send error, ``relay_own_shape``, logged for at least
    90 % of the received datagrams), over the datagrams that reached it with the row's gap (at least
    half of them; a burst from a descheduled sender is order-kept, rightly), have the configured
    shape and lag-1 while the end-to-end figure does not: then the deviation lies in the sender's
    pacing, its stamp-to-kernel path or the loopback, which the relay cannot touch. A relay whose own
    delays fail stays FAIL, and says so: that is the emulator degrading.
    """
    if ok:
        return "pass", ""
    if not judged or reordered:
        return "FAIL", ""
    if ks_d - host_d <= critical and min(abs(lag1 - rho), abs(lag1 - lag1_host)) <= lag1_tol:
        return "void", (f"the host's timing spread alone (no-jitter run) moves D by {host_d:.4f} "
                        f"and lag-1 to {lag1_host:.3f}")
    n = own.get("n_spaced", 0)
    if own.get("n", 0) < 0.9 * received or n < 0.5 * received:
        return "FAIL", ""
    crit_s = 1.63 / math.sqrt(n * (1 - rho) / (1 + rho))
    tol_s = 4.0 * (1 - rho**2) / math.sqrt(n)
    if own["ks_d_spaced"] > crit_s or not abs(own["lag1_spaced"] - rho) <= tol_s:
        return "FAIL", (f"the relay's own delays (its log) fail too: D {own['ks_d_spaced']:.4f} > {crit_s:.4f} or "
                        f"lag-1 {own['lag1_spaced']:.3f}, over the {n} datagrams that kept the gap")
    bunched = own.get("bunched", 0)
    return "void", ((f"{bunched} of {own['n']} datagrams reached the relay closer than the row's gap (the sender "
                     "sent in bursts), and order-keeping bent their delays; " if bunched else "")
                    + f"the relay's own delays (its log) of the {n} that kept the gap pass: D "
                    f"{own['ks_d_spaced']:.4f} <= {crit_s:.4f}, lag-1 {own['lag1_spaced']:.3f}; the end-to-end shape "
                    "was bent outside the relay (sender, loopback)")


def relay_own_shape(log: dict | None, spec: DelaySpec, spec_cdf: Callable[[np.ndarray], np.ndarray],
                    min_gap_ns: int = 0) -> dict:
    """What the relay alone did to the delays, from its packet log (UP datagrams in arrival order).

    ``ks_d``/``lag1``: of its own delays (send minus kernel arrival: the model's draw plus the send
    error), ``ks_d_model``/``lag1_model``: of the model's draws alone (scheduled minus arrival). The
    end-to-end figure adds the sender's stamp-to-kernel time and the loopback, the host's paths.
    ``bunched``: datagrams that reached the relay less than ``min_gap_ns`` after the one before (a
    sender descheduled under load sends what it owes in a burst; order-keeping then rightly bends
    their delays, as the "gap below jitter" row shows). ``*_spaced``: the same figures over the
    datagrams that kept the gap (the lag-1 over consecutive pairs that both did). n 0 without a log.
    """
    from scipy import stats as st

    nan = float("nan")
    if not log or len(log.get("ingress", ())) < 3:
        return {"n": 0, "ks_d": nan, "lag1": nan, "ks_d_model": nan, "lag1_model": nan, "bunched": 0,
                "n_spaced": 0, "ks_d_spaced": nan, "lag1_spaced": nan}
    ingress = np.asarray(log["ingress"], dtype=np.int64)
    x = ((np.asarray(log["egress"], dtype=np.int64) - ingress) / 1e6 - spec.base_ms) / spec.jitter_ms
    xm = ((np.asarray(log["scheduled"], dtype=np.int64) - ingress) / 1e6 - spec.base_ms) / spec.jitter_ms
    spaced = np.concatenate([[True], np.diff(ingress) >= min_gap_ns])

    def lag1(v: np.ndarray, keep: np.ndarray) -> float:
        pairs = keep[1:] & keep[:-1]
        return float(np.corrcoef(v[:-1][pairs], v[1:][pairs])[0, 1]) if pairs.sum() > 2 else nan

    every = np.ones(len(x), dtype=bool)
    return {"n": len(x), "ks_d": float(st.kstest(x, spec_cdf).statistic), "lag1": lag1(x, every),
            "ks_d_model": float(st.kstest(xm, spec_cdf).statistic), "lag1_model": lag1(xm, every),
            "bunched": int((~spaced).sum()), "n_spaced": int(spaced.sum()),
            "ks_d_spaced": float(st.kstest(x[spaced], spec_cdf).statistic) if spaced.sum() > 2 else nan,
            "lag1_spaced": lag1(x, spaced)}


def noise_ks_distance(spec_cdf: Callable[[np.ndarray], np.ndarray], noise: np.ndarray, x: np.ndarray) -> float:
    """sup_t |F*N(t) - F(t)|: the KS distance by which an added timing noise (``noise``, in the same
    standardised units as ``x``; samples of the host's spread) moves the distribution ``F`` alone.

    By the triangle inequality on the sup norm, D(measured, F) <= D(measured, F*N) + D(F*N, F): a
    measured D that exceeds the critical distance by less than this cannot be laid on the emulator's
    sampler; the host's timing made it (the delay and timing checks judge the relay's own share).
    F*N is the exact mixture mean_i F(t - n_i) over the noise samples, on a grid spanning ``x``.
    """
    noise = np.asarray(noise, dtype=float)
    noise = noise[np.isfinite(noise)]
    if not len(noise) or not len(x):
        return 0.0
    if len(noise) > 2000:  # a thinned sample keeps the mixture's cost bounded; quantiles keep its shape
        noise = np.quantile(noise, np.linspace(0.0, 1.0, 2000))
    lo, hi = float(np.min(x)) - 1.0, float(np.max(x)) + 1.0
    grid = np.linspace(lo, hi, 400)
    mixed = np.mean(spec_cdf(grid[:, None] - noise[None, :]), axis=1)
    return float(np.max(np.abs(mixed - spec_cdf(grid))))


def noisy_lag1(rho: float, total_var: float, noise: np.ndarray) -> float:
    """The lag-1 correlation a sampler of correlation ``rho`` shows with the host's noise added
    (independent of it): (rho var_s + rho_n var_n) / (var_s + var_n), where ``total_var`` is the
    measured variance (var_s + var_n) and ``noise`` the no-jitter run's errors in order (var_n, rho_n)."""
    noise = np.asarray(noise, dtype=float)
    noise = noise[np.isfinite(noise)]
    if len(noise) < 3 or not total_var > 0:
        return rho
    var_n = float(np.var(noise))
    rho_n = float(np.corrcoef(noise[:-1], noise[1:])[0, 1]) if var_n > 0 else 0.0
    var_n = min(var_n, total_var)
    return (rho * (total_var - var_n) + rho_n * var_n) / total_var


def burst_lengths(lost_mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive True values in ``lost_mask`` (the loss bursts), in order."""
    padded = np.concatenate([[0], lost_mask.astype(np.int8), [0]])
    edges = np.diff(padded)
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def check_loss(profile: LinkProfile, quick: bool, seed: int) -> list[dict]:
    from scipy import stats as st

    count = 20_000 if quick else 100_000
    rate = 20_000.0
    mean = profile.up.loss.mean_loss() or 0.02
    results = []
    bern = LossSpec(model="bernoulli", p=mean)
    ge = (profile.up.loss if profile.up.loss.model == "gilbert-elliott"
          else LossSpec(model="gilbert-elliott", p=0.01, r=0.3))
    for spec in (bern, ge):
        p = only_impairments(profile, f"loss-{spec.model}", loss=spec)
        rows, stats = udp_run(count, rate, 200, profile=p, seed=seed)
        sent = stats["sent"]
        got = np.zeros(sent, dtype=bool)
        got[rows[:, 0]] = True
        lost = ~got
        n_lost = int(lost.sum())
        counters = stats.get("counters", {})
        emulated = counters.get("up", {}).get("lost", {}).get("packets", -1)
        unasked = n_lost - emulated  # losses the emulator did not decide: kernel drops
        if spec.model == "bernoulli":
            lo, hi = st.binom.ppf(0.005, sent, spec.p), st.binom.ppf(0.995, sent, spec.p)
            ok = lo <= n_lost <= hi and unasked == 0
            results.append({
                "check": "loss", "what": f"Bernoulli p={spec.p:g} over {sent} datagrams",
                "configured": f"p {spec.p:.4f}", "measured": f"{n_lost / sent:.4f} ({n_lost} lost)",
                "direct": "-", "target": f"99 % binomial interval [{lo:.0f}, {hi:.0f}] lost, 0 unasked drops",
                "values": {"lost": n_lost, "sent": sent, "lo": lo, "hi": hi, "unasked_drops": unasked},
                "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(sent, 1), "verdict": _verdict(ok),
            })
        else:
            bursts = burst_lengths(lost)
            mean_burst = float(bursts.mean()) if len(bursts) else float("nan")
            simple = spec.one_minus_h == 1.0 and spec.one_minus_k == 0.0
            expected = 1.0 / spec.r
            ok = unasked == 0 and (not simple or abs(mean_burst - expected) <= 0.05 * expected)
            results.append({
                "check": "loss",
                "what": f"Gilbert-Elliott p={spec.p:g} r={spec.r:g} 1-h={spec.one_minus_h:g} 1-k={spec.one_minus_k:g}",
                "configured": f"mean burst 1/r = {expected:.3f}, mean loss {spec.mean_loss():.4f}",
                "measured": f"mean burst {mean_burst:.3f} over {len(bursts)} bursts, loss {n_lost / sent:.4f}",
                "direct": "-",
                "target": "burst within 5 % of 1/r, 0 unasked drops" if simple else "reported (1-h < 1 or 1-k > 0)",
                "values": {"mean_burst": mean_burst, "bursts": int(len(bursts)), "lost": n_lost, "sent": sent,
                           "unasked_drops": unasked},
                "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(sent, 1), "verdict": _verdict(ok),
            })
    return results


def tcp_run(seconds: float, profile: LinkProfile | None, seed: int = 1) -> dict:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind((LOOPBACK, 0))
    server.listen(4)
    times: list[int] = []
    totals: list[int] = []

    def receive() -> None:
        conn, _ = server.accept()
        grow_buffers(conn, 8 * 1024 * 1024)
        buf = bytearray(1 << 20)
        total = 0
        while True:
            n = conn.recv_into(buf)
            if not n:
                break
            total += n
            times.append(time.time_ns())
            totals.append(total)
        conn.close()

    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    stats: dict[str, Any] = {}
    child = RelayChild(profile, tcp_targets=[server.getsockname()], seed=seed).__enter__() if profile else None
    try:
        address = child.tcp[0] if child else server.getsockname()
        client = socket.create_connection(address)
        grow_buffers(client, 8 * 1024 * 1024)
        chunk = b"\0" * (1 << 20)
        sent = 0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            client.sendall(chunk)
            sent += len(chunk)
        client.shutdown(socket.SHUT_WR)
        thread.join(timeout=seconds * 4 + 30)
        client.close()
    finally:
        if child:
            stats = child.stop()
        server.close()
    t = np.array(times, dtype=np.int64)
    b = np.array(totals, dtype=np.int64)
    return {"times": t, "totals": b, "sent": sent, "stats": stats}


def _steady_rate_bps(t: np.ndarray, cum: np.ndarray, skip: float = 0.2) -> float:
    """Bytes per second between the first ``skip`` share of the transfer and its end."""
    if len(t) < 3:
        return float("nan")
    i = int(len(t) * skip)
    dt = (t[-1] - t[i]) / 1e9
    return float((cum[-1] - cum[i]) / dt) if dt > 0 else float("nan")


def check_rate(profile: LinkProfile, quick: bool, seed: int) -> list[dict]:
    results = []
    seconds = 1.0 if quick else 3.0
    mtu = 1500
    for mbps in ((1, 100) if quick else (1, 10, 100)):
        rate = RateSpec(mbps=float(mbps), queue_bytes=max(64_000, int(mbps * 1e6 / 8 * 0.05)))
        p = only_impairments(profile, f"udp-rate-{mbps}", rate=rate)
        size = mtu - 28
        pps = mbps * 1e6 / 8 / mtu * 1.1
        rows, stats = udp_run(int(pps * seconds), pps, size, profile=p, seed=seed)
        t = np.sort(rows[:, 2])
        wire = np.arange(1, len(t) + 1) * mtu
        measured = _steady_rate_bps(t, wire) * 8 / 1e6
        err = abs(measured / mbps - 1)
        results.append({
            "check": "rate", "what": f"UDP shaped to {mbps} Mbps (IP bytes, 1500-B packets)",
            "configured": f"{mbps} Mbps", "measured": f"{measured:.3f} Mbps ({100 * err:.2f} % off)",
            "direct": "-", "target": "within 2 %", "values": {"mbps": measured, "error": err},
            "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(len(rows), 1), "verdict": _verdict(err <= 0.02),
        })
    for mbps in ((1, 100, 2000) if quick else (1, 10, 100, 1000, 2000)):
        rate = RateSpec(mbps=float(mbps), queue_bytes=max(256_000, int(mbps * 1e6 / 8 * 0.01)))
        p = only_impairments(profile, f"tcp-rate-{mbps}", rate=rate)
        run = tcp_run(seconds if mbps >= 10 else seconds * 2, p, seed)
        mss = mtu - 40
        payload_bps = _steady_rate_bps(run["times"], run["totals"])
        measured = payload_bps * (mss + 40) / mss * 8 / 1e6
        err = abs(measured / mbps - 1)
        packets = max(int(run["totals"][-1] / mss) if len(run["totals"]) else 1, 1)
        results.append({
            "check": "rate", "what": f"TCP shaped to {mbps} Mbps (IP bytes, MSS {mss})",
            "configured": f"{mbps} Mbps",
            "measured": f"{measured:.2f} Mbps ({100 * err:.2f} % off; goodput {payload_bps * 8 / 1e6:.2f})",
            "direct": "-", "target": "within 2 %",
            "values": {"mbps": measured, "goodput_mbps": payload_bps * 8 / 1e6, "error": err},
            "cpu_us_per_packet": 1e6 * run["stats"].get("cpu_s", 0) / packets, "verdict": _verdict(err <= 0.02),
        })
    return results


def check_capacity(profile: LinkProfile, quick: bool, seed: int) -> list[dict]:
    results = []
    seconds = 1.0 if quick else 3.0
    p = dataclasses.replace(only_impairments(profile, "unshaped"),
                            down=DirectionSpec(mtu=65535), up=DirectionSpec(mtu=65535))

    def rates(r: np.ndarray, size: int) -> tuple[float, float]:
        """Receive rate (datagrams/s, Gbps of UDP/IPv4 frames) over the span of the arrivals."""
        t = np.sort(r[:, 2])
        span = (t[-1] - t[0]) / 1e9 if len(t) > 1 else float("nan")
        return (len(t) - 1) / span, (len(t) - 1) * (size + 28) * 8 / span / 1e9

    for size, pps, what, target in (
        (1000, 20_000.0, "UDP 1000-B datagrams at 20,000/s", ">= 20,000/s, no drop"),
        (65_000, 2.1e9 / 8 / 65_028, "UDP 64-KB datagrams at 2.1 Gbps", ">= 2 Gbps, no drop"),
    ):
        count = int(pps * seconds)
        direct, dstats = udp_run(count, pps, size)
        rows, stats = udp_run(count, pps, size, profile=p, seed=seed)
        rpps, rgbps = rates(rows, size)
        dpps, dgbps = rates(direct, size)
        sent = stats["sent"]
        dropped = sent - len(rows)
        ok = dropped == 0 and (rpps >= 0.99 * 20_000 if size == 1000 else rgbps >= 2.0 * 0.99)
        verdict, why = capacity_verdict(ok, dpps / 20_000 if size == 1000 else dgbps / 2.0,
                                        dstats["sent"] - len(direct))
        results.append({
            "check": "capacity", "what": what, "configured": "unshaped",
            "measured": f"{rpps:,.0f}/s, {rgbps:.2f} Gbps, {dropped} dropped of {sent}",
            "direct": f"{dpps:,.0f}/s, {dgbps:.2f} Gbps, {dstats['sent'] - len(direct)} dropped",
            "target": target + (f" [{why}]" if why else ""),
            "values": {"pps": rpps, "gbps": rgbps, "dropped": dropped, "direct_pps": dpps, "direct_gbps": dgbps},
            "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(len(rows), 1), "verdict": verdict, "why": why,
        })
    direct = tcp_run(seconds, None)
    relay = tcp_run(seconds, p, seed)
    dg = _steady_rate_bps(direct["times"], direct["totals"]) * 8 / 1e9
    rg = _steady_rate_bps(relay["times"], relay["totals"]) * 8 / 1e9
    segments = max(int(relay["totals"][-1] / 1460) if len(relay["totals"]) else 1, 1)
    results.append({
        "check": "capacity", "what": "TCP unshaped, one connection", "configured": "unshaped",
        "measured": f"{rg:.2f} Gbps", "direct": f"{dg:.2f} Gbps", "target": ">= 3 Gbps",
        "values": {"gbps": rg, "direct_gbps": dg},
        "cpu_us_per_packet": 1e6 * relay["stats"].get("cpu_s", 0) / segments, "verdict": _verdict(rg >= 3.0),
    })
    return results


def capacity_verdict(ok: bool, direct_share: float, direct_drops: int) -> tuple[str, str]:
    """A failed capacity row is void when the direct path, in the same minute, could not carry the
    target either (it reached under 99 % of it, or dropped): the host could not offer the load."""
    if ok:
        return "pass", ""
    if direct_drops > 0:
        return "void", f"direct path dropped {direct_drops}"
    if not direct_share >= 0.99:
        return "void", f"direct path reached only {100 * direct_share:.1f} % of the target: the host's limit"
    return "FAIL", ""


# ============================================================================ host noise, load, relative targets

#: The issue's timing targets: |error| p99 <= max(FLOOR, FACTOR x the direct path's p99).
TARGET_FLOOR_MS = 0.3
TARGET_DIRECT_FACTOR = 1.5
#: A check is void when the hypervisor took more than this share of the host's CPU time during it:
#: a descheduled guest cannot forward on time, and nothing in the emulator can change that.
STEAL_VOID_SHARE = 0.05


def timing_target_ms(direct_p99_ms: float) -> float:
    """The relative target of a timing check: max(0.3 ms, 1.5 x the direct path's p99)."""
    if not math.isfinite(direct_p99_ms):
        return TARGET_FLOOR_MS
    return max(TARGET_FLOOR_MS, TARGET_DIRECT_FACTOR * direct_p99_ms)


def judge_timing(err_p99_ms: float, direct_p99_ms: float, noise_ms: float, steal_share: float,
                 unasked_drops: int = 0, direct_drops: int = 0) -> tuple[str, float, str]:
    """(verdict, target ms, reason) of one timing check from its numbers alone.

    ``noise_ms`` is how late the host wakes a thread scheduled like the relay's
    (timer lateness p99 beyond the relay's spin lead): when it alone exceeds the
    target, or the host stole more than STEAL_VOID_SHARE of its CPU time, or the
    direct path itself dropped datagrams, the check says "void", not "FAIL": the
    host, not the emulator, decided it. Otherwise: pass when |error| p99 is within
    the target and the relay dropped nothing it was not asked to.
    """
    target = timing_target_ms(direct_p99_ms)
    if direct_drops > 0:
        return "void", target, f"direct path dropped {direct_drops}"
    if steal_share > STEAL_VOID_SHARE:
        return "void", target, f"host steal {100 * steal_share:.1f} % > {100 * STEAL_VOID_SHARE:.0f} %"
    if math.isfinite(noise_ms) and noise_ms > target:
        return "void", target, f"timer lateness {noise_ms:.3f} ms > target"
    if unasked_drops > 0:
        return "FAIL", target, f"{unasked_drops} drops not asked for"
    if not math.isfinite(err_p99_ms):
        return "FAIL", target, "nothing received"
    if err_p99_ms > target:
        return "FAIL", target, f"|err| p99 {err_p99_ms:.3f} ms > {target:.3f} ms"
    return "pass", target, ""


def _burner() -> None:  # pragma: no cover - runs in a child process until killed
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF


class BackgroundLoad:
    """One CPU-bound worker per core at normal priority: ``stress-ng --cpu N`` if installed, else
    pure-Python burners. Started by ``__enter__``, always stopped by ``__exit__`` (also on Ctrl-C);
    every worker is in one new session, killed as a group."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self.stress_ng = shutil.which("stress-ng")
        self.kind = f"stress-ng --cpu {self.workers}" if self.stress_ng else f"{self.workers} Python burners"
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> BackgroundLoad:
        try:
            if self.stress_ng:
                self.procs.append(subprocess.Popen(
                    [self.stress_ng, "--cpu", str(self.workers), "--timeout", "3600", "--quiet"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            else:
                for _ in range(self.workers):
                    self.procs.append(subprocess.Popen(
                        [sys.executable, "-c", "from testbed.net.bench import _burner; _burner()"],
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            time.sleep(0.3)  # let the workers reach full speed
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for proc in self.procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # stress-ng's forked workers too
            except (ProcessLookupError, PermissionError):
                proc.kill()
            proc.wait()
        # SIGKILL is delivered asynchronously: wait until the groups are empty, so that the next
        # measurement does not start beside a dying worker
        deadline = time.monotonic() + 5.0
        for proc in self.procs:
            while time.monotonic() < deadline:
                try:
                    os.killpg(proc.pid, 0)
                except (ProcessLookupError, PermissionError):
                    break
                time.sleep(0.01)
        self.procs.clear()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def timer_lateness_ms(realtime: RealtimeConfig | None, waits: int = 400, period_ms: float = 1.0) -> dict:
    """How late select() to an absolute deadline wakes a thread scheduled as ``realtime`` says.

    Runs on a fresh thread of this process, with the config's scheduling policy (and no spin:
    the spin is the relay's remedy, subtracted by the caller); returns p50/p99/max in ms.
    """
    cfg = realtime or RealtimeConfig()
    late: list[int] = []

    def probe() -> None:
        policy = dataclasses.replace(cfg, lock_memory=False, switch_interval_us=0.0)
        state = apply_thread_policy(policy)
        set_timer_slack_ns(1)
        try:
            deadline = time.time_ns() + 2_000_000
            for _ in range(waits):
                wait = deadline - time.time_ns()
                if wait > 0:
                    select.select([], [], [], wait / 1e9)
                late.append(time.time_ns() - deadline)
                deadline += int(period_ms * 1e6)
        finally:
            if state.mechanisms.get("sched_fifo") == "on":
                reset_thread_policy()

    thread = threading.Thread(target=probe, name="lateness-probe")
    thread.start()
    thread.join()
    a = np.array(late, dtype=np.float64) / 1e6
    return {"p50_ms": _q(a, 0.5), "p99_ms": _q(a, 0.99), "max_ms": float(a.max()) if len(a) else float("nan")}


#: SCHED_FIFO priority of the bench's TCP receiver thread: above the relay's threads (reactor 50,
#: release thread 51, TCP reader 52 of preset rt). The receiver is the instrument: below them it
#: waited while they ran, read several of the relay's segments at once, and stamped them all with
#: the newest one's arrival (the kernel merges queued segments and their stamps), which counted as
#: the relay's error (docs/links.md, "The compiled TCP reader": p99 0.15-0.39 ms of it at 40).
RECEIVER_FIFO_PRIORITY = 60


class TcpRecordReceiver:
    """Accepts one connection and stamps each fixed-size record with the kernel's receive time.

    A TCP read carries one stamp, that of the newest segment it returned, so a receiver
    that wakes late stamps every record that waited with the last one's arrival: the
    receiver's own lateness would enter both paths' figures. The thread therefore asks
    for SCHED_FIFO (above the relay's threads, RECEIVER_FIFO_PRIORITY); where that is refused
    it runs as is and ``fifo`` says so.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.bind((LOOPBACK, 0))
        self.server.listen(4)
        self.address = self.server.getsockname()
        self.rows: list[tuple[int, int, int, int]] = []
        self.fifo = "off"
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        state = apply_thread_policy(RealtimeConfig(sched_fifo_priority=RECEIVER_FIFO_PRIORITY))
        self.fifo = state.mechanisms["sched_fifo"]
        self.server.settimeout(30)
        try:
            conn, _ = self.server.accept()
        except OSError:
            return
        enable_rx_stamps(conn)
        buf = b""
        with conn:
            while True:
                try:
                    data, anc, _, _ = conn.recvmsg(1 << 16, ANCILLARY_BYTES)
                except OSError:
                    return
                if not data:
                    return
                t_rx, _ = parse_ancillary(anc, time.time_ns())
                buf += data
                while len(buf) >= self.size:
                    seq, t_tx = PROBE_HEADER.unpack_from(buf)
                    self.rows.append((seq, t_tx, t_rx, self.size))
                    buf = buf[self.size:]

    def finish(self, timeout: float = 10.0) -> np.ndarray:
        self._thread.join(timeout)
        self.server.close()
        return np.array(self.rows, dtype=np.int64).reshape(-1, 4)


def send_tcp_records(address, count: int, rate_pps: float, size: int) -> int:
    """Paced records (seq, send stamp) over one new TCP connection with Nagle off; returns the count.

    Run in a process of its own by :func:`tcp_records_run`: in the receiver's process this loop
    holds the GIL between its sleeps, and the receiver thread, however high its priority, waits for
    it whenever the kernel preempts the sender holding it (a priority inversion). A receiver that
    wakes late reads several records at once and stamps them all with the newest one's arrival (the
    kernel merges queued segments and their stamps), which entered both paths' figures as error.
    """
    with socket.create_connection(tuple(address)) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        set_timer_slack_ns(1)
        pad = b"\0" * (size - PROBE_HEADER.size)
        gap = 1e9 / rate_pps
        start = time.time_ns() + 5_000_000
        for seq in range(count):
            ahead = start + int(seq * gap) - time.time_ns()
            if ahead > 0:
                time.sleep(ahead / 1e9)
            sock.sendall(PROBE_HEADER.pack(seq, time.time_ns()) + pad)
    return count


def tcp_records_run(count: int, rate_pps: float, size: int, profile=None, seed=1, variant=None,
                    sender_process: bool = True):
    """Paced records over one TCP connection (``send_tcp_records``), direct or via a relay child.

    ``sender_process``: the sender in a child interpreter (the default), not a thread of this
    process beside the receiver (see ``send_tcp_records``; False: the bench as it was before)."""
    receiver = TcpRecordReceiver(size)
    stats: dict[str, Any] = {}
    child = RelayChild(profile, tcp_targets=[receiver.address], seed=seed, variant=variant).__enter__() \
        if profile else None
    try:
        address = child.tcp[0] if child else receiver.address
        if sender_process:
            subprocess.run([sys.executable, "-c", "from testbed.net.bench import send_tcp_records; "
                            f"send_tcp_records({tuple(address)!r}, {count}, {rate_pps!r}, {size})"],
                           check=True, timeout=count / rate_pps + 60)
        else:
            send_tcp_records(address, count, rate_pps, size)
        time.sleep(_settle_s(profile) if profile else 0.1)
        rows = receiver.finish()
    finally:
        if child:
            stats = child.stop()
    stats["sent"] = count
    return rows, stats


def record_parts(rows: np.ndarray, relay_log: dict, size: int, direct_median_ms: float) -> dict[str, np.ndarray]:
    """Each TCP record's delay error split where the relay's packet log can split it, in ms.

    ``rows`` are a receiver's (seq, sender stamp, receiver stamp, size) of ``size``-byte records,
    ``relay_log`` the relay child's ``_relay_own_delays`` (with ``+log``): its delivered segments in
    stream order. Record i is in the segment holding its last byte (offset ``size * (i + 1)``). Parts:
    ``ingress`` relay stamp minus sender stamp, ``send`` actual minus scheduled egress, ``out``
    receiver stamp minus actual egress; ``ingress`` and ``out`` less ``direct_median_ms`` (the direct
    path's one-way median, what a hop costs). Records past the log's end are left out.
    """
    sizes = np.asarray(relay_log.get("bytes", []), dtype=np.int64)
    if not len(rows) or not len(sizes):
        return {k: np.zeros(0) for k in ("ingress", "send", "out")}
    ends = np.cumsum(sizes)
    idx = np.searchsorted(ends, size * (rows[:, 0] + 1), side="left")
    keep = idx < len(ends)
    idx, r = idx[keep], rows[keep]
    ingress = np.asarray(relay_log["ingress"], dtype=np.int64)[idx]
    scheduled = np.asarray(relay_log["scheduled"], dtype=np.int64)[idx]
    egress = np.asarray(relay_log["egress"], dtype=np.int64)[idx]
    return {"ingress": (ingress - r[:, 1]) / 1e6 - direct_median_ms, "send": (egress - scheduled) / 1e6,
            "out": (r[:, 2] - egress) / 1e6 - direct_median_ms}


def measure_noise(rates: tuple[float, ...], seconds: float, realtime: RealtimeConfig | None) -> dict:
    """The host's noise now: steal share, the direct UDP path's one-way p99 at each rate, timer lateness."""
    steal0, t0 = host_steal_ms(), time.monotonic()
    direct = {}
    for rate in rates:
        rows, _ = udp_run(int(rate * seconds), rate, 200)
        d = (rows[:, 2] - rows[:, 1]) / 1e6
        direct[f"{rate:.0f}"] = {"p50_ms": _q(d, 0.5), "p99_ms": _q(d, 0.99)}
    plain = timer_lateness_ms(None)
    relay_like = timer_lateness_ms(realtime) if realtime is not None and realtime != RealtimeConfig() else plain
    wall = time.monotonic() - t0
    steal = host_steal_ms() - steal0
    return {"steal_ms": steal, "steal_share": steal / (wall * 1000 * (os.cpu_count() or 1)),
            "direct": direct, "timer_lateness": plain, "timer_lateness_relay_policy": relay_like,
            "wall_s": wall}


def _timing_row(kind: str, rate: float, load: str, variant: Variant, direct: np.ndarray, rows: np.ndarray,
                stats: dict, base_ms: float, lateness: dict, steal_share: float, direct_drops: int) -> dict:
    direct_ms = (direct[:, 2] - direct[:, 1]) / 1e6
    relay_ms = (rows[:, 2] - rows[:, 1]) / 1e6
    err = np.abs(relay_ms - float(np.median(direct_ms)) - base_ms) if len(direct_ms) else np.array([])
    timing = stats.get("timing", {})
    kernel = int(stats.get("counters", {}).get("kernel_drops", 0) or 0)
    unasked = max(int(stats.get("sent", 0)) - len(rows), 0) if kind != "tcp" else 0
    spin_ms = (variant.realtime.spin_us if variant.realtime else 150.0) / 1e3
    noise = max(0.0, lateness.get("p99_ms", float("nan")) - spin_ms)
    direct_p99 = _q(direct_ms, 0.99)
    verdict, target, why = judge_timing(_q(err, 0.99), direct_p99, noise, steal_share,
                                        unasked_drops=max(unasked, kernel), direct_drops=direct_drops)
    return {
        "check": "timing",
        "what": f"{kind.upper()} {'segment' if kind == 'tcp' else 'datagram'} delay error at {rate:,.0f}/s, "
        f"{load} host, relay {variant.name}",
        "configured": f"{base_ms:g} ms, no jitter",
        "measured": f"|err| p50 {_q(err, .5):.3f}, p99 {_q(err, .99):.3f}, max {_q(err, 1.0):.3f} ms; "
        f"{kernel} kernel drops, {unasked} lost; {timing.get('late_timers', 0)} late timers; "
        f"wake-up p99 {lateness.get('p99_ms', float('nan')):.3f} ms at the relay's policy",
        "direct": f"p50 {_q(direct_ms, .5):.3f}, p99 {direct_p99:.3f} ms",
        "target": f"|err| p99 <= {target:.3f} ms, no drop" + (f" [{why}]" if why and verdict != "FAIL" else ""),
        "verdict": verdict,
        "why": why,
        "load": load,
        "variant": variant.name,
        "in_effect": timing.get("in_effect", []),
        # which path read and sent the packets (Reactor.timing_info()["release_path"]): "python" (reactor
        # timers), "compiled" (UDP on the release thread), "compiled-tcp", "compiled-reader" (TCP)
        "release": timing.get("release_path", {}).get(kind, "python"),
        "mechanisms": timing.get("mechanisms", {}),
        "values": {"err_p50_ms": _q(err, 0.5), "err_p99_ms": _q(err, 0.99), "err_max_ms": _q(err, 1.0),
                   "direct_p50_ms": _q(direct_ms, 0.5), "direct_p99_ms": direct_p99, "target_ms": target,
                   "kernel_drops": kernel, "lost": unasked, "received": len(rows), "sent": stats.get("sent", 0),
                   "late_timers": timing.get("late_timers", 0), "spin_capped": timing.get("spin_capped", 0),
                   "noise_ms": noise, "steal_share": steal_share,
                   "timer_lateness_p99_ms": lateness.get("p99_ms", float("nan"))},
        "cpu_us_per_packet": 1e6 * stats.get("cpu_s", 0) / max(len(rows), 1),
    }


def check_timing(profile: LinkProfile, quick: bool, seed: int, variants: tuple[Variant, ...] = (Variant(),),
                 loads: tuple[str, ...] = ("as-is", "busy"), noise_out: list | None = None) -> list[dict]:
    """The issue's timing targets, on the host as it is and with one CPU-bound worker per core.

    For each load and rate: the direct path, then the relay under each variant, back to back
    (pairs in the same minute), so each variant is judged against the same noise.
    """
    base_ms = profile.up.delay.base_ms or 5.0
    p = only_impairments(profile, "delay-only", delay=DelaySpec(base_ms=base_ms))
    seconds = 1.5 if quick else 5.0
    cases = (("udp", 1000.0, 200), ("udp", 10_000.0, 200), ("udp", 20_000.0, 200), ("tcp", 1000.0, 200),
             ("tcp", 10_000.0, 200))
    results = []
    for load in loads:
        ctx = BackgroundLoad() if load == "busy" else _NoLoad()
        with ctx:
            noise = measure_noise((1000.0, 10_000.0), min(seconds, 1.0), variants[0].realtime)
            noise["load"] = load if load != "busy" else f"busy ({ctx.kind})"
            if noise_out is not None:
                noise_out.append(noise)
            for kind, rate, size in cases:
                count = int(rate * seconds)
                steal0, t0 = host_steal_ms(), time.monotonic()
                run = udp_run if kind == "udp" else tcp_records_run
                direct, dstats = run(count, rate, size)
                direct_drops = max(int(dstats.get("sent", count)) - len(direct), 0)
                for variant in variants:
                    rows, stats = run(count, rate, size, profile=p, seed=seed, variant=variant)
                    lateness = (noise["timer_lateness_relay_policy"] if variant.realtime == variants[0].realtime
                                else timer_lateness_ms(variant.realtime, waits=200))
                    share = (host_steal_ms() - steal0) / (1000 * (time.monotonic() - t0) * (os.cpu_count() or 1))
                    results.append(_timing_row(kind, rate, noise["load"], variant, direct, rows, stats, base_ms,
                                               lateness, share, direct_drops))
    return results


class _NoLoad:
    kind = "as is"

    def __enter__(self) -> _NoLoad:
        return self

    def __exit__(self, *exc: Any) -> None:
        pass


_CHECK_FUNCS = {
    "delay": check_delay,
    "distribution": check_distribution,
    "loss": check_loss,
    "rate": check_rate,
    "capacity": check_capacity,
    "timing": check_timing,
}


def _run_check(name: str, profile: LinkProfile, quick: bool, seed: int, variants: tuple[Variant, ...],
               loads: tuple[str, ...], noise_out: list) -> list[dict]:
    steal0 = host_steal_ms()
    if name == "timing":
        results = check_timing(profile, quick, seed, variants=variants, loads=loads, noise_out=noise_out)
    else:
        results = _CHECK_FUNCS[name](profile, quick, seed)
    stolen = host_steal_ms() - steal0
    for r in results:
        r["host_steal_ms"] = stolen  # over the whole check, shared by its rows
    return results


#: Seconds each check takes on a busy 2-core host (full, quick), the timing check per variant and
#: load: the progress display's weights, so that its estimate holds from the first check on. The
#: quick ones are measured (docs/links.md); the rate check starts a relay process per rate, which
#: dominates on a loaded host. Only the shares matter: a faster host scales them all.
_EXPECTED_S = {"delay": (45.0, 15.0), "distribution": (60.0, 25.0), "loss": (30.0, 5.0), "rate": (150.0, 95.0),
               "capacity": (40.0, 20.0), "timing": (50.0, 32.0)}


def expected_check_s(name: str, quick: bool, variants: int = 1, loads: int = 2) -> float:
    """About how long a check runs here (``_EXPECTED_S``); the timing check once per variant and load."""
    full, short = _EXPECTED_S[name]
    return (short if quick else full) * (variants * loads if name == "timing" else 1)


def run_bench(profile_name: str, checks=CHECKS, quick: bool = False, seed: int = 1, progress: bool = True,
              variants: tuple[Variant, ...] = (Variant(),), loads: tuple[str, ...] = ("as-is", "busy")) -> dict:
    """Every check in ``checks``; the host's noise is measured first and with each load of the timing check."""
    profile = load_profile(profile_name)
    results: list[dict] = []
    noise: list[dict] = [dict(measure_noise((1000.0, 10_000.0), 0.5 if quick else 1.0, variants[0].realtime),
                              load="as-is (before the checks)")]
    from testbed.progress import JobProgress

    weights = {name: expected_check_s(name, quick, len(variants), len(loads)) for name in checks}
    with JobProgress("link bench", total=sum(weights.values()), enabled=progress, count=False) as bar:
        for name in checks:
            bar.update(step=name)
            results += _run_check(name, profile, quick, seed, variants, loads, noise)
            bar.advance(weights[name])
    return {
        "profile": profile.name,
        "quick": quick,
        "seed": seed,
        "host_cpus": os.cpu_count(),
        "variants": {v.name: {"realtime": v.realtime.as_dict() if v.realtime else None, "packet_log": v.packet_log,
                              "gil_thread": v.gil_thread} for v in variants},
        "noise": noise,
        "results": results,
        "passed": all(r["verdict"] in ("pass", "info", "void") for r in results),
    }


def print_noise(report: dict, console) -> None:
    """The host's noise, printed before any check: what every timing figure sits on."""
    from rich.table import Table

    table = Table(title="host noise (measured before the checks, and under each load of the timing check)")
    for col in ("when", "steal", "direct p99 @1k/s", "direct p99 @10k/s", "timer lateness p50/p99/max",
                "same, relay's policy"):
        table.add_column(col, overflow="fold")
    for n in report.get("noise", []):
        tl, tr = n["timer_lateness"], n["timer_lateness_relay_policy"]
        table.add_row(n.get("load", ""), f"{n['steal_ms']:.0f} ms ({100 * n['steal_share']:.2f} %)",
                      f"{n['direct'].get('1000', {}).get('p99_ms', float('nan')):.3f} ms",
                      f"{n['direct'].get('10000', {}).get('p99_ms', float('nan')):.3f} ms",
                      f"{tl['p50_ms']:.3f} / {tl['p99_ms']:.3f} / {tl['max_ms']:.3f} ms",
                      f"{tr['p50_ms']:.3f} / {tr['p99_ms']:.3f} / {tr['max_ms']:.3f} ms")
    console.print(table)


def timing_markdown(report: dict) -> str:
    """The timing check as a Markdown table (docs/links.md): one row per case and load, one column
    per variant, each cell |err| p99 / max in ms and the verdict, the direct path's p99 beside it."""
    rows: dict[tuple[str, str], dict[str, dict]] = {}
    variants: list[str] = []
    for r in report["results"]:
        if r["check"] != "timing":
            continue
        case = r["what"].split(", ")[0]
        rows.setdefault((r["load"], case), {})[r["variant"]] = r
        if r["variant"] not in variants:
            variants.append(r["variant"])
    lines = ["| load | case | direct p99 | " + " | ".join(variants) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in variants) + " |"]
    for (load, case), by in rows.items():
        first = next(iter(by.values()))["values"]
        cells = []
        for v in variants:
            r = by.get(v)
            if r is None:
                cells.append("-")
                continue
            x = r["values"]
            drops = x["kernel_drops"] + x["lost"]
            cells.append(f"{x['err_p99_ms']:.2f} / {x['err_max_ms']:.1f}" + (f", {drops} drop" if drops else "")
                         + f" {r['verdict']}")
        lines.append(f"| {load} | {case.replace(' delay error', '')} | {first['direct_p99_ms']:.3f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def print_report(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=220)
    print_noise(report, console)
    table = Table(title=f"ldt link bench: {report['profile']}" + (" (quick)" if report["quick"] else ""))
    for col in ("check", "what", "configured", "measured", "direct path", "target", "cpu us/pkt", "host steal",
                "verdict"):
        table.add_column(col, overflow="fold")
    for r in report["results"]:
        table.add_row(r["check"], r["what"], r["configured"], r["measured"], r["direct"], r["target"],
                      f"{r['cpu_us_per_packet']:.1f}", f"{r.get('host_steal_ms', float('nan')):.0f} ms", r["verdict"])
    console.print(table)
    for name, v in report.get("variants", {}).items():
        if not any(r.get("variant") == name for r in report["results"]):
            continue  # only the timing check's rows say how their relay was timed
        effect = sorted({m for r in report["results"] if r.get("variant") == name for m in r.get("in_effect", [])})
        refused = sorted({f"{k} {s}" for r in report["results"] if r.get("variant") == name
                          for k, s in r.get("mechanisms", {}).items() if s.startswith("refused")})
        console.print(f"relay {name}: in effect {', '.join(effect) or 'none'}"
                      + (f"; refused {', '.join(refused)}" if refused else "")
                      + (" + packet log" if v["packet_log"] else "")
                      + (" + GIL-holding thread" if v["gil_thread"] else ""))
    console.print("void: the host's noise alone (timer lateness beyond the relay's spin, steal, or drops on the "
                  "direct path) exceeds the target; not a verdict on the emulator.")
    console.print("host steal: CPU time the hypervisor took from this VM during the check; "
                  "late timers: relay timers fired > 150 us late. Both bend timing figures.")
