"""``ldt link bench --mode shell``: the link shell's fidelity beside the socket relay and the direct path.

Every check runs the three paths back to back in one process, so that they meet
the same host noise:

- ``direct``: loopback in the bench's namespace, no emulation;
- ``relay``: the socket relay (``testbed.net.bench.RelayChild``, as ``ldt link bench``);
- ``shell``: a link shell (``LinkShell``, this process), the sender or client inside
  its namespace, the receiver or server outside at ``$LDT_SHELL_PEER``.

Checks:

- ``delay``: added one-way delay error |measured - configured| p50/p99 at 1,000 and
  10,000 datagrams/s (the sender stamps each datagram, the receiver's kernel stamps
  its arrival: one clock, the host's);
- ``loss``: Bernoulli loss over 100,000 datagrams (20,000 with ``quick``) against
  the 99 % binomial interval, Gilbert-Elliott mean burst length against 1/r; drops
  of the host's kernel (a full TUN queue or socket buffer) are counted apart and
  make the verdict void, never link loss;
- ``rate``: an unmodified TCP transfer (``iperf3``) through a shaped link from
  1 Mbps up, and the unshaped shell's throughput. The shaper charges the whole IP
  packet, so iperf3's goodput is the rate times payload/packet (1448/1500 with TCP
  timestamps for the shell; the relay charges 1460 + 40 per segment), the shell
  with and without TSO offload (``testbed.net.shell.gso``).
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from testbed.errors import UserError
from testbed.net.bench import (
    RelayChild,
    UdpReceiver,
    burst_lengths,
    host_steal_ms,
    only_impairments,
    udp_run,
)
from testbed.net.profile import DelaySpec, LinkProfile, LossSpec, RateSpec, load_profile
from testbed.net.realtime import RealtimeConfig
from testbed.net.shell.command import LinkShell

CHECKS = ("delay", "loss", "rate")
#: the checks run once per host load and forwarder timing (``run_shell_bench``)
PER_LOAD = ("delay", "loss")
#: the goodput share of the wire rate: TCP payload per IP packet (shell: 20 IP + 32 TCP with timestamps)
SHELL_PAYLOAD_SHARE = 1448 / 1500
RELAY_PAYLOAD_SHARE = 1460 / 1500
LOSS_RATE_PPS = 10_000

#: Seconds a run costs beyond its traffic's own time on a busy 2-core host: a relay child starts and
#: stops in ~1.5 s, a link shell child (an interpreter, a namespace, a TUN device) in ~3 s; a direct
#: run only waits for its receiver to settle. With ``SEND_S_PER_DATAGRAM`` they weigh the progress
#: display's steps (``expected_s``), so its estimate holds from the first run on. Only the shares
#: matter: ``--quick`` at load 3-7 took 174 s against 109 s planned, in shares delay 17 / loss 35 /
#: rate 49 % against 24 / 32 / 45 % planned.
RUN_OVERHEAD_S = {"direct": 0.5, "relay": 1.5, "shell": 3.0}
#: A Python sender's own cost per datagram on that host (~4,000/s): at 10,000/s it, not the pacing,
#: sets a run's length.
SEND_S_PER_DATAGRAM = 2.5e-4

#: ``advance(seconds)``: a check reports each run it finished, weighed in its expected seconds.
Advance = Callable[[float], None]


def _no_advance(_seconds: float) -> None:
    return None


def run_s(path: str, seconds: float) -> float:
    """The expected wall time of one run on ``path`` (direct, relay, shell) whose traffic lasts ``seconds``."""
    return seconds + RUN_OVERHEAD_S[path]


def udp_s(count: int, rate_pps: float) -> float:
    """The traffic time of a run of ``count`` datagrams paced at ``rate_pps``: the pacing or the sender's cost."""
    return max(count / rate_pps, count * SEND_S_PER_DATAGRAM)


def _delay_counts(quick: bool) -> list[tuple[int, int]]:
    return [(rate, int(rate * (1.5 if quick else 5.0))) for rate in (1000, 10_000)]


def _loss_count(quick: bool) -> int:
    return 20_000 if quick else 100_000


def _rate_plan(quick: bool) -> tuple[int, tuple[float, ...]]:
    return (2 if quick else 4), ((1.0, 10.0) if quick else (1.0, 10.0, 100.0, 1000.0))


def expected_s(name: str, quick: bool) -> float:
    """About how long one pass of check ``name`` runs (the sum of what it reports through ``advance``)."""
    if name == "delay":
        return sum(run_s(p, udp_s(count, rate)) for rate, count in _delay_counts(quick)
                   for p in ("direct", "relay", "shell"))
    if name == "loss":
        t = udp_s(_loss_count(quick), LOSS_RATE_PPS)
        return run_s("direct", t) + 2 * (run_s("relay", t) + run_s("shell", t))
    seconds, rates = _rate_plan(quick)
    t = seconds + 1  # iperf3's -O 1: one second omitted before the measured ones
    return run_s("direct", t) + 2 * run_s("shell", t) + len(rates) * (run_s("relay", t) + 2 * run_s("shell", t))


# CMD of a delay or loss run: send paced stamped datagrams to $LDT_SHELL_PEER:PORT, write the count sent.
_SENDER = ("import os, sys; from testbed.net.bench import send_udp; "
           "n = send_udp((os.environ['LDT_SHELL_PEER'], int(sys.argv[1])), int(sys.argv[2]), float(sys.argv[3]), "
           "int(sys.argv[4])); open(sys.argv[5], 'w').write(str(n))")


def shell_child_main() -> None:  # pragma: no cover - runs in the child interpreter
    """Run one LinkShell from the pickled arguments on stdin; its exit code and counters as JSON on stdout."""
    profile, argv, seed, realtime, offload = pickle.loads(bytes.fromhex(sys.stdin.readline()))
    shell = LinkShell(profile, argv, seed=seed, realtime=realtime, announce=False, offload=offload)
    code = shell.run()
    print(json.dumps({"code": code, "counters": shell.counters}), flush=True)


def run_shell_child(profile: LinkProfile, argv: list[str], seed: int, realtime: RealtimeConfig | None,
                    timeout: float = 300.0, offload: bool = True) -> tuple[int, dict]:
    """A link shell in an interpreter of its own, as ``ldt link shell`` runs: its forwarder shares no GIL
    with the bench's receiver (the relay child has its own too). CMD's exit code and the link's counters."""
    args = pickle.dumps((profile, argv, seed, realtime, offload)).hex()
    out = subprocess.run([sys.executable, "-c", "from testbed.net.shell.bench import shell_child_main; "
                          "shell_child_main()"], input=args + "\n", capture_output=True, text=True, timeout=timeout)
    lines = [line for line in out.stdout.splitlines() if line.startswith("{")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"link shell child failed ({out.returncode}): {out.stderr.strip()[-500:]}")
    result = json.loads(lines[-1])
    return result["code"], result["counters"]


def shell_udp_run(profile: LinkProfile, count: int, rate_pps: float, size: int, seed: int,
                  realtime: RealtimeConfig | None) -> tuple[np.ndarray, dict[str, Any]]:
    """Datagrams from inside a link shell to a receiver outside; rows and the shell's counters."""
    receiver = UdpReceiver("0.0.0.0")
    with tempfile.TemporaryDirectory(prefix="ldt-shell-bench-") as tmp:
        sent_file = Path(tmp) / "sent"
        code, counters = run_shell_child(profile, [sys.executable, "-c", _SENDER, str(receiver.port), str(count),
                                                   str(rate_pps), str(size), str(sent_file)], seed, realtime)
        rows = receiver.finish(settle_s=0.1)[:, :3]  # seq, sent, received
        sent = int(sent_file.read_text()) if sent_file.exists() else 0
    if code != 0:
        raise RuntimeError(f"the shell's sender exited with {code}")
    return rows, {"sent": sent, "counters": counters, "receiver_kernel_drops": receiver.kernel_drops,
                  "kernel_drops": counters.get("kernel_drops", 0) + receiver.kernel_drops}


def _q(a: np.ndarray, q: float) -> float:
    return float(np.quantile(a, q)) if len(a) else float("nan")


def check_delay(profile: LinkProfile, quick: bool, seed: int, realtime: RealtimeConfig | None,
                advance: Advance = _no_advance) -> list[dict]:
    base_ms = profile.up.delay.base_ms or 5.0
    p = only_impairments(profile, "delay-only", delay=DelaySpec(base_ms=base_ms))
    out = []
    for rate, count in _delay_counts(quick):
        steal0 = host_steal_ms()
        direct, _ = udp_run(count, rate, 200)
        advance(run_s("direct", udp_s(count, rate)))
        relay, rstats = udp_run(count, rate, 200, profile=p, seed=seed)
        advance(run_s("relay", udp_s(count, rate)))
        shell, sstats = shell_udp_run(p, count, rate, 200, seed, realtime)
        advance(run_s("shell", udp_s(count, rate)))
        direct_ms = (direct[:, 2] - direct[:, 1]) / 1e6
        floor = float(np.median(direct_ms)) if len(direct_ms) else 0.0
        row: dict[str, Any] = {"check": "delay", "rate_pps": rate, "configured_ms": base_ms, "count": count,
                               "direct_p50_ms": _q(direct_ms, .5), "direct_p99_ms": _q(direct_ms, .99),
                               "steal_ms": host_steal_ms() - steal0}
        for name, rows, sent in (("relay", relay, rstats["sent"]), ("shell", shell, sstats["sent"])):
            err = np.abs((rows[:, 2] - rows[:, 1]) / 1e6 - floor - base_ms)
            row[f"{name}_err_p50_ms"] = _q(err, .5)
            row[f"{name}_err_p99_ms"] = _q(err, .99)
            row[f"{name}_received"] = len(rows)
            row[f"{name}_sent"] = sent
        row["shell_kernel_drops"] = sstats["kernel_drops"]
        row["relay_kernel_drops"] = (rstats.get("counters", {}).get("kernel_drops", 0)
                                     + rstats.get("receiver_kernel_drops", 0))
        row["verdict"] = verdict(row["shell_err_p50_ms"] <= 0.1 and row["shell_err_p99_ms"] <= 0.3
                                 and row["shell_received"] == row["shell_sent"], row["shell_kernel_drops"])
        out.append(row)
    return out


#: a verdict where the host's kernel dropped packets the link never saw: the host could not keep up
VOID = "void (kernel drops: the host, not the link)"


def verdict(ok: bool, kernel_drops: int) -> str:
    """pass or FAIL, or void where the host's kernel dropped datagrams (a full TUN queue or socket buffer):
    then what the receiver missed is partly the host's, and the link's figure cannot be judged."""
    if kernel_drops:
        return VOID
    return "pass" if ok else "FAIL"


def _lost_mask(rows: np.ndarray, sent: int) -> np.ndarray:
    got = np.zeros(max(sent, 1), dtype=bool)
    got[rows[:, 0][rows[:, 0] < len(got)]] = True
    return ~got


def check_loss(profile: LinkProfile, quick: bool, seed: int, realtime: RealtimeConfig | None,
               advance: Advance = _no_advance) -> list[dict]:
    """Bernoulli loss against its 99 % binomial interval, and Gilbert-Elliott bursts against 1/r,
    for the relay and the shell over the same count of datagrams."""
    from scipy import stats

    loss = profile.up.loss
    pr = loss.p if loss.model == "bernoulli" and loss.p > 0 else 0.01
    # the simple Gilbert model (1-h = 1, 1-k = 0): every bad-state visit is one burst, of mean length 1/r
    ge = LossSpec(model="gilbert-elliott", p=0.01, r=0.3)
    count = _loss_count(quick)
    rate = LOSS_RATE_PPS
    out = []
    direct, dstats = udp_run(count, rate, 200)
    advance(run_s("direct", udp_s(count, rate)))
    direct_loss = 1 - len(direct) / max(dstats["sent"], 1)
    for spec in (LossSpec(model="bernoulli", p=pr), ge):
        p = only_impairments(profile, f"loss-{spec.model}", loss=spec)
        row: dict[str, Any] = {"check": "loss", "model": spec.model, "configured_p": spec.p, "count": count,
                               "rate_pps": rate, "direct_loss": direct_loss}
        relay, rstats = udp_run(count, rate, 200, profile=p, seed=seed)
        advance(run_s("relay", udp_s(count, rate)))
        shell, sstats = shell_udp_run(p, count, rate, 200, seed, realtime)
        advance(run_s("shell", udp_s(count, rate)))
        row["relay_kernel_drops"] = (rstats.get("counters", {}).get("kernel_drops", 0)
                                     + rstats.get("receiver_kernel_drops", 0))
        row["shell_kernel_drops"] = sstats["kernel_drops"]
        for name, rows, sent in (("relay", relay, rstats["sent"]), ("shell", shell, sstats["sent"])):
            row[f"{name}_loss"] = 1 - len(rows) / max(sent, 1)
            if spec.model == "gilbert-elliott":
                bursts = burst_lengths(_lost_mask(rows, sent))
                row[f"{name}_mean_burst"] = float(bursts.mean()) if len(bursts) else float("nan")
                row[f"{name}_bursts"] = int(len(bursts))
        if spec.model == "bernoulli":
            lo, hi = (float(x) / count for x in stats.binom.interval(0.99, count, spec.p))
            row["interval_99"] = [lo, hi]
            ok = lo <= row["shell_loss"] <= hi
        else:
            row["r"] = spec.r
            row["expected_burst"] = 1.0 / spec.r
            simple = spec.one_minus_h == 1.0 and spec.one_minus_k == 0.0
            ok = not simple or abs(row["shell_mean_burst"] - row["expected_burst"]) <= 0.05 * row["expected_burst"]
        row["verdict"] = verdict(ok, row["shell_kernel_drops"])
        out.append(row)
    return out


def _iperf3(args: list[str], timeout: float) -> dict:
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    try:
        return json.loads(out.stdout)
    except ValueError:
        raise RuntimeError(f"iperf3 failed: {out.stderr.strip() or out.stdout[-300:]}") from None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Iperf3Server:
    def __init__(self) -> None:
        self.port = _free_port()
        self.proc = subprocess.Popen(["iperf3", "-s", "-p", str(self.port), "-B", "0.0.0.0"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(0.3)

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _received_mbps(result: dict) -> float:
    return result["end"]["sum_received"]["bits_per_second"] / 1e6


def shell_iperf3(profile: LinkProfile, port: int, seconds: float, seed: int,
                 realtime: RealtimeConfig | None, offload: bool) -> float:
    with tempfile.TemporaryDirectory(prefix="ldt-shell-bench-") as tmp:
        out = Path(tmp) / "iperf3.json"
        cmd = f'exec iperf3 -c "$LDT_SHELL_PEER" -p {port} -t {seconds} -O 1 -J > {out}'
        code, _ = run_shell_child(profile, ["sh", "-c", cmd], seed, realtime, offload=offload)
        text = out.read_text() if out.exists() else ""
    if code != 0:
        raise RuntimeError(f"iperf3 in the shell exited with {code}: {text[-300:]}")
    return _received_mbps(json.loads(text))


#: an idle gap of the shaper this long is a stall of someone, not the spacing of a steady flow
STALL_NS = 1_000_000


def shaper_idle(log: Any, mbps: float, direction: str = "up", skip_s: float = 1.0) -> dict[str, Any]:
    """Where a shaped TCP flow's missing rate went, from a link shell's packet log (``--log``).

    A constant-rate shaper that always has a packet queued schedules one every ``bytes * 8 / rate``:
    its schedule's own rate is the configured one. Every gap in ``scheduled_ns`` beyond that is time the
    link had nothing to send. A gap of ``STALL_NS`` or more has one of two causes, told apart by the
    packet before it: the forwarder stalled (that packet left late by about the gap: the shell's
    thread had no CPU, so it neither wrote nor read) or the sender stalled (it left on time and nothing
    came: TCP had nothing to send, its process had no CPU or its window was shut). The first
    ``skip_s`` (slow start; iperf3's omitted second) is left out. Returns the schedule's rate, the idle
    share, and the two kinds of stall (count and ms)."""
    d = log[(log["direction"] == direction) & (log["fate"] == "delivered")]
    s = d["scheduled_ns"].to_numpy(np.int64)
    order = np.argsort(s, kind="stable")
    s, size = s[order], d["bytes"].to_numpy(np.int64)[order]
    late = d["egress_ns"].to_numpy(np.int64)[order] - s
    keep = s >= s[0] + int(skip_s * 1e9) if len(s) else s.astype(bool)
    s, size, late = s[keep], size[keep], late[keep]
    out: dict[str, Any] = {"packets": int(len(s))}
    if len(s) < 2:
        return out
    span = int(s[-1] - s[0])
    idle = np.diff(s) - (size[1:] * 8e3 / mbps).astype(np.int64)  # each packet's serialization: bits / (bits/ns)
    gaps = np.flatnonzero(idle >= STALL_NS)
    forwarder = gaps[late[gaps] >= idle[gaps] // 2]
    sender = np.setdiff1d(gaps, forwarder)
    out.update({"span_ms": span / 1e6, "schedule_mbps": float(size[1:].sum() * 8e3 / span),
                "idle_share": float(idle[idle > 0].sum() / span),
                "forwarder_stalls": int(len(forwarder)), "forwarder_stall_ms": float(idle[forwarder].sum() / 1e6),
                "sender_stalls": int(len(sender)), "sender_stall_ms": float(idle[sender].sum() / 1e6)})
    return out


def check_rate(profile: LinkProfile, quick: bool, seed: int, realtime: RealtimeConfig | None,
               advance: Advance = _no_advance) -> list[dict]:
    if shutil.which("iperf3") is None:
        raise UserError("the rate check needs iperf3 (apt-get install iperf3; install.sh installs it)")
    seconds, rates = _rate_plan(quick)
    t = seconds + 1  # a run's traffic: -O 1 omits the first second
    server = _Iperf3Server()
    out = []
    try:
        direct = _received_mbps(_iperf3(["iperf3", "-c", "127.0.0.1", "-p", str(server.port), "-t", str(seconds),
                                         "-O", "1", "-J"], seconds + 20))
        advance(run_s("direct", t))
        unshaped = only_impairments(profile, "unshaped")
        shell_plain = shell_iperf3(unshaped, server.port, seconds, seed, realtime, False)
        advance(run_s("shell", t))
        shell_unshaped = shell_iperf3(unshaped, server.port, seconds, seed, realtime, True)
        advance(run_s("shell", t))
        out.append({"check": "rate", "configured_mbps": None, "direct_mbps": direct, "relay_mbps": None,
                    "shell_plain_mbps": shell_plain, "shell_mbps": shell_unshaped, "verdict": "info"})
        for mbps in rates:
            queue = max(65_536, int(mbps * 1e6 / 8 * 0.05))  # 50 ms at the rate
            p = only_impairments(profile, f"rate-{mbps:g}", rate=RateSpec(mbps=mbps, queue_bytes=queue))
            with RelayChild(p, tcp_targets=[("127.0.0.1", server.port)], seed=seed) as child:
                relay = _received_mbps(_iperf3(["iperf3", "-c", child.tcp[0][0], "-p", str(child.tcp[0][1]), "-t",
                                                str(seconds), "-O", "1", "-J"], seconds + 20))
            advance(run_s("relay", t))
            plain = shell_iperf3(p, server.port, seconds, seed, realtime, False)
            advance(run_s("shell", t))
            shell = shell_iperf3(p, server.port, seconds, seed, realtime, True)
            advance(run_s("shell", t))
            wire = shell / SHELL_PAYLOAD_SHARE
            out.append({"check": "rate", "configured_mbps": mbps, "direct_mbps": None,
                        "relay_mbps": relay, "relay_wire_mbps": relay / RELAY_PAYLOAD_SHARE,
                        "shell_plain_mbps": plain, "shell_plain_wire_mbps": plain / SHELL_PAYLOAD_SHARE,
                        "shell_mbps": shell, "shell_wire_mbps": wire,
                        "verdict": "pass" if abs(wire - mbps) <= 0.03 * mbps else "FAIL"})
    finally:
        server.close()
    return out


def run_shell_bench(profile_name: str, checks=CHECKS, quick: bool = False, seed: int = 1,
                    realtime: RealtimeConfig | None = None, loads: tuple[str, ...] = ("as-is",),
                    timings: dict[str, RealtimeConfig] | None = None, progress: bool = True) -> dict:
    """Every check asked for, with the host's state: load, steal, date.

    The delay and loss checks run once per host load (``as-is``; ``busy``: one CPU-bound worker per core,
    ``testbed.net.bench.BackgroundLoad``) and per forwarder timing in ``timings`` (name -> config;
    default ``realtime`` alone): the fidelity under CPU contention, with and without real-time
    scheduling; the rate check once, as-is, with ``realtime``. ``progress``: the share done and the
    time left on stderr (``testbed.progress``), each run weighed by ``expected_s``.
    """
    from testbed.net.bench import BackgroundLoad
    from testbed.progress import JobProgress

    timings = timings or {"default": realtime}
    profile = load_profile(profile_name)
    unknown = [c for c in checks if c not in CHECKS]
    if unknown:
        raise UserError(f"--only {unknown[0]!r}: unknown check of --mode shell; allowed: {', '.join(CHECKS)}")
    t0 = time.time()
    load0 = os.getloadavg()
    results = []
    total = sum(expected_s(name, quick) * (len(loads) * len(timings) if name in PER_LOAD else 1) for name in checks)
    first = f"{checks[0]} ({loads[0]}, {next(iter(timings))})" if checks[0] in PER_LOAD else checks[0]
    with JobProgress("link bench --mode shell", total=total, enabled=progress, count=False, step=first) as bar:
        for name in checks:
            if name not in PER_LOAD:
                bar.update(step=name)
                results.extend(check_rate(profile, quick, seed, realtime, bar.advance))
                continue
            check = {"delay": check_delay, "loss": check_loss}[name]
            for load in loads:
                for timing, config in timings.items():
                    bar.update(step=f"{name} ({load}, {timing})")
                    with BackgroundLoad() if load == "busy" else contextlib.nullcontext():
                        rows = check(profile, quick, seed, config, bar.advance)
                    for row in rows:
                        row["load"], row["timing"] = load, timing
                    results.extend(rows)
    return {"mode": "shell", "profile": profile.name, "quick": quick, "seed": seed,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0)), "elapsed_s": time.time() - t0,
            "loadavg_before": load0, "loadavg_after": os.getloadavg(), "cpus": os.cpu_count(),
            "realtime": realtime.as_dict() if realtime is not None else None, "results": results}


def _f(x: Any, nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def markdown(report: dict) -> str:
    """The report as Markdown tables (docs/links.md, Link shell)."""
    lines = [f"`ldt link bench --mode shell --profile {report['profile']}`{' --quick' if report['quick'] else ''}, "
             f"{report['date']}, {report['cpus']} CPUs, load average {report['loadavg_before'][0]:.1f} before / "
             f"{report['loadavg_after'][0]:.1f} after, {report['elapsed_s']:.0f} s.", ""]
    rows = report["results"]
    delay = [r for r in rows if r["check"] == "delay"]
    if delay:
        lines += ["| load | shell timing | rate | configured | direct one-way p50 / p99 | relay |err| p50 / p99 "
                  "| shell |err| p50 / p99 | shell received / sent | verdict |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in delay:
            lines.append(f"| {r.get('load', 'as-is')} | {r.get('timing', 'default')} | "
                         f"{r['rate_pps']}/s | {r['configured_ms']:g} ms | {_f(r['direct_p50_ms'])} / "
                         f"{_f(r['direct_p99_ms'])} ms | {_f(r['relay_err_p50_ms'])} / "
                         f"{_f(r['relay_err_p99_ms'])} ms | "
                         f"{_f(r['shell_err_p50_ms'])} / {_f(r['shell_err_p99_ms'])} ms | "
                         f"{r['shell_received']} / {r['shell_sent']} | {r['verdict']} |")
        lines.append("")
    bern = [r for r in rows if r["check"] == "loss" and r.get("model", "bernoulli") == "bernoulli"]
    if bern:
        lines += ["| load | shell timing | loss | datagrams | 99 % interval | direct | relay (kernel drops) "
                  "| shell (receiver) | shell kernel drops | verdict |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in bern:
            lo, hi = r["interval_99"]
            lines.append(f"| {r.get('load', 'as-is')} | {r.get('timing', 'default')} | Bernoulli {r['configured_p']:g} "
                         f"| {r['count']} at {r['rate_pps']}/s | {lo:.5f} - {hi:.5f} | {r['direct_loss']:.5f} | "
                         f"{r['relay_loss']:.5f} ({r.get('relay_kernel_drops', 0)}) | {r['shell_loss']:.5f} | "
                         f"{r['shell_kernel_drops']} | {r['verdict']} |")
        lines.append("")
    ge = [r for r in rows if r["check"] == "loss" and r.get("model") == "gilbert-elliott"]
    if ge:
        lines += ["| load | shell timing | Gilbert-Elliott | datagrams | 1/r | relay: mean burst (bursts), loss "
                  "| shell: mean burst (bursts), loss | shell kernel drops | verdict |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in ge:
            lines.append(f"| {r.get('load', 'as-is')} | {r.get('timing', 'default')} | p {r['configured_p']:g}, "
                         f"r {r['r']:g} | {r['count']} at {r['rate_pps']}/s | "
                         f"{r['expected_burst']:.3f} | {r['relay_mean_burst']:.3f} ({r['relay_bursts']}), "
                         f"{r['relay_loss']:.5f} | {r['shell_mean_burst']:.3f} ({r['shell_bursts']}), "
                         f"{r['shell_loss']:.5f} | {r['shell_kernel_drops']} | {r['verdict']} |")
        lines.append("")
    rate = [r for r in rows if r["check"] == "rate"]
    if rate:
        lines += ["| configured | direct | relay goodput (wire) | shell, no offload: goodput (wire) "
                  "| shell, offload: goodput (wire) | verdict (offload) |", "|---|---|---|---|---|---|"]
        for r in rate:
            conf = "unshaped" if r["configured_mbps"] is None else f"{r['configured_mbps']:g} Mbps"
            relay = "-" if r["relay_mbps"] is None else f"{r['relay_mbps']:.2f} ({r['relay_wire_mbps']:.2f})"
            if r["configured_mbps"] is None:
                plain, shell = f"{r['shell_plain_mbps']:.1f}", f"{r['shell_mbps']:.1f}"
            else:
                plain = f"{r['shell_plain_mbps']:.2f} ({r['shell_plain_wire_mbps']:.2f})"
                shell = f"{r['shell_mbps']:.2f} ({r['shell_wire_mbps']:.2f})"
            lines.append(f"| {conf} | {_f(r['direct_mbps'], 1)} | {relay} | {plain} | {shell} | {r['verdict']} |")
    return "\n".join(lines)


def cmd_bench_shell(args: Any) -> int:
    """``ldt link bench --mode shell``: the argparse handler's body (testbed.net.commands calls it)."""
    from testbed.net.realtime import DEFAULT_PRESET, config_from_env, load_config
    from testbed.net.shell.netns import missing_privileges

    why = missing_privileges()
    if why:
        raise UserError(why.replace("ldt link shell", "ldt link bench --mode shell"))
    realtime = config_from_env(load_config(DEFAULT_PRESET))
    # --variant names the forwarder's timings to compare (presets or YAML files: rt, off); --load the host loads
    timings = {v: load_config(v) for v in args.variant} or None
    report = run_shell_bench(args.profile, checks=tuple(args.only) or CHECKS, quick=args.quick, seed=args.seed,
                             realtime=realtime, loads=tuple(args.load) or ("as-is",), timings=timings,
                             progress=not args.json)
    print(json.dumps(report, indent=2) if args.json else markdown(report))
    return 0 if all(r["verdict"] != "FAIL" for r in report["results"]) else 1
