"""Real TCP under loss against the Mathis bound, beside the TCP relay's "loss as retransmission delay".

One bulk TCP flow crosses a link with a fixed delay (RTT/2 each way) and
Bernoulli loss p on its data direction only (``up``, the sender's packets; the
ACKs cross loss-free, as Mathis et al. assume), for each p and RTT:

* **the link shell**: iperf3's client runs in ``ldt link shell`` and sends to an
  iperf3 server outside; the kernel's own TCP (cubic by default, and reno, the
  congestion control the bound is derived for) meets every loss;
* **the TCP relay**: a plain client sends through ``ldt link run --tcp`` to a
  plain server; the relay ends TCP on both sides, so its model turns each loss
  into one retransmission delay (docs/links.md, TCP) and no sender ever sees one.

Both are plotted against the bound MSS / RTT * C / sqrt(p) with C = sqrt(3/2)
(Mathis, Semke, Mahdavi, Ott, "The macroscopic behavior of the TCP congestion
avoidance algorithm", CCR 1997). ``python3 -m testbed.net.shell.mathis --out
docs/figures/tcp-loss-mathis.png`` makes the figure and prints the table
(docs/links.md, "Real TCP under loss"). A benchmark: it needs root, iperf3 and
minutes of a quiet host, so no test runs it; the tests check the formula and
the figure's labels.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from testbed.errors import UserError
from testbed.net.profile import LinkProfile, parse_profile
from testbed.progress import JobProgress

#: Mathis's constant for periodic loss and delayed ACKs off: sqrt(3/2).
C_MATHIS = math.sqrt(1.5)
#: TCP payload per full segment in the shell: MTU 1500 - 20 IP - 20 TCP - 12 timestamp option.
MSS_SHELL = 1448
LOSSES = (0.0001, 0.001, 0.005, 0.01, 0.02, 0.05)
RTTS_MS = (20.0, 80.0)
CONGESTION_CONTROLS = ("cubic", "reno")
#: the first seconds of a flow (slow start) are left out of its rate
OMIT_S = 1.0


def mathis_mbps(mss_bytes: float, rtt_ms: float, p: float, c: float = C_MATHIS) -> float:
    """The Mathis bound in Mbps: ``mss_bytes * 8 / rtt * c / sqrt(p)``."""
    if mss_bytes <= 0 or rtt_ms <= 0 or not 0 < p <= 1:
        raise ValueError(f"mathis_mbps needs mss > 0, rtt > 0 and 0 < p <= 1, got {mss_bytes}, {rtt_ms}, {p}")
    return mss_bytes * 8 / (rtt_ms / 1e3) * c / math.sqrt(p) / 1e6


def loss_profile_data(rtt_ms: float, p: float) -> dict[str, Any]:
    """The profile of one point: RTT/2 of fixed delay each way, Bernoulli p on ``up`` only, no rate limit."""
    return {"name": f"mathis-rtt{rtt_ms:g}-p{p:g}", "both": {"delay": {"base_ms": rtt_ms / 2}, "mtu": 1500},
            "up": {"loss": {"model": "bernoulli", "p": p}}}


def loss_profile(rtt_ms: float, p: float) -> LinkProfile:
    return parse_profile(loss_profile_data(rtt_ms, p))


# ---------------------------------------------------------------------- the shell: kernel TCP


def shell_point(rtt_ms: float, p: float, seconds: float, seed: int, cc: str, port: int) -> dict[str, Any]:
    """iperf3 -c in a link shell with loss p, to the iperf3 server on ``port``; goodput and counts."""
    from testbed.net.realtime import DEFAULT_PRESET, config_from_env, load_config
    from testbed.net.shell.bench import run_shell_child

    realtime = config_from_env(load_config(DEFAULT_PRESET))
    with tempfile.TemporaryDirectory(prefix="ldt-mathis-") as tmp:
        out = Path(tmp) / "iperf3.json"
        cmd = (f'exec iperf3 -c "$LDT_SHELL_PEER" -p {port} -t {seconds:g} -O {OMIT_S:g} -C {cc} -J > {out}')
        code, counters = run_shell_child(loss_profile(rtt_ms, p), ["sh", "-c", cmd], seed, realtime,
                                         timeout=seconds + 60)
        text = out.read_text() if out.exists() else ""
    if code != 0:
        raise RuntimeError(f"iperf3 in the shell exited with {code}: {text[-300:]}")
    result = json.loads(text)
    up = counters["up"]
    entered = sum(v["packets"] for v in up.values())
    return {"mode": f"shell {cc}", "rtt_ms": rtt_ms, "p": p, "seconds": seconds,
            "mbps": result["end"]["sum_received"]["bits_per_second"] / 1e6,
            "retransmits": result["end"]["sum_sent"].get("retransmits"),
            "lost_share": up["lost"]["packets"] / entered if entered else math.nan,
            "kernel_drops": counters.get("kernel_drops", 0)}


# ---------------------------------------------------------------------- the relay: loss as delay


class _Sink:
    """A TCP server that reads everything and remembers when each byte came (per connection)."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.stamps: list[list[tuple[float, int]]] = []
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            rows: list[tuple[float, int]] = []
            self.stamps.append(rows)
            threading.Thread(target=self._read, args=(conn, rows), daemon=True).start()

    @staticmethod
    def _read(conn: socket.socket, rows: list[tuple[float, int]]) -> None:
        total = 0
        with conn:
            while True:
                try:
                    data = conn.recv(1 << 20)
                except OSError:
                    return
                if not data:
                    return
                total += len(data)
                rows.append((time.monotonic(), total))

    def close(self) -> None:
        self.sock.close()


def _rate_mbps(rows: list[tuple[float, int]], omit_s: float, seconds: float) -> float:
    """Goodput over [first byte + omit_s, + seconds] of one connection's (time, cumulative bytes)."""
    if not rows:
        return 0.0
    start = rows[0][0] + omit_s
    end = start + seconds
    before = [b for t, b in rows if t <= start]
    upto = [b for t, b in rows if t <= end]
    b0 = before[-1] if before else 0
    return (upto[-1] - b0) * 8 / seconds / 1e6 if upto else 0.0


def relay_point(rtt_ms: float, p: float, seconds: float, seed: int) -> dict[str, Any]:
    """A bulk send through ``ldt link run --tcp`` with loss p; the goodput the server saw."""
    sink = _Sink()
    with tempfile.TemporaryDirectory(prefix="ldt-mathis-") as tmp:
        profile = Path(tmp) / "profile.yaml"
        profile.write_text(json.dumps(loss_profile_data(rtt_ms, p)))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            listen = s.getsockname()[1]
        proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "link", "run", "--profile", str(profile),
                                 "--tcp", f"127.0.0.1:{listen}=127.0.0.1:{sink.port}", "--seed", str(seed),
                                 "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            client = _connect(("127.0.0.1", listen), proc, deadline_s=20.0)
            chunk = b"\0" * (1 << 16)
            stop = time.monotonic() + 60.0
            with client:
                while time.monotonic() < stop:
                    rows = sink.stamps[-1] if sink.stamps else []
                    if rows and rows[-1][0] - rows[0][0] >= OMIT_S + seconds:
                        break
                    client.sendall(chunk)
            mbps = _rate_mbps(sink.stamps[-1] if sink.stamps else [], OMIT_S, seconds)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                stdout, _ = proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                stdout, _ = proc.communicate()
            sink.close()
    counters = {}
    for line in stdout.splitlines():
        if line.startswith("{"):
            counters = json.loads(line).get("counters", {})
    up = counters.get("up", {})
    lost = up.get("lost", {}).get("packets", 0)
    delivered = up.get("delivered", {}).get("packets", 0)
    return {"mode": "relay", "rtt_ms": rtt_ms, "p": p, "seconds": seconds, "mbps": mbps, "retransmits": None,
            "lost_share": lost / (lost + delivered) if lost + delivered else math.nan,
            "kernel_drops": counters.get("kernel_drops", 0)}


def _connect(address: tuple[str, int], proc: subprocess.Popen, deadline_s: float) -> socket.socket:
    """Connect once the relay listens (it binds after it started)."""
    end = time.monotonic() + deadline_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"ldt link run exited with {proc.returncode}: {proc.stderr.read()[-300:]}")
        try:
            return socket.create_connection(address, timeout=5)
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


# ---------------------------------------------------------------------- the figure and table


def figure(rows: list[dict[str, Any]], mss: float = MSS_SHELL):
    """Goodput against p on log-log axes: the bound per RTT (lines), each mode's points per RTT."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    rtts = sorted({r["rtt_ms"] for r in rows})
    modes = sorted({r["mode"] for r in rows}, key=lambda m: (m == "relay", m))
    markers = {"relay": "s", "shell cubic": "o", "shell reno": "^"}
    colors = dict(zip(rtts, ("tab:blue", "tab:red", "tab:green", "tab:purple")))
    ps = sorted({r["p"] for r in rows})
    grid = [ps[0] * (ps[-1] / ps[0]) ** (i / 50) for i in range(51)] if ps else []
    for rtt in rtts:
        ax.plot(grid, [mathis_mbps(mss, rtt, p) for p in grid], "--", color=colors[rtt],
                label=f"Mathis bound, RTT {rtt:g} ms")
        for mode in modes:
            pts = sorted((r["p"], r["mbps"]) for r in rows if r["rtt_ms"] == rtt and r["mode"] == mode)
            if pts:
                ax.plot(*zip(*pts), linestyle="-" if mode != "relay" else ":", marker=markers.get(mode, "x"),
                        color=colors[rtt], label=f"{_mode_label(mode)}, RTT {rtt:g} ms")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Bernoulli loss p on the data direction")
    ax.set_ylabel("goodput of one TCP flow (Mbps)")
    ax.set_title("One TCP flow under loss: kernel TCP (link shell) vs the TCP relay's model")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return fig


def _mode_label(mode: str) -> str:
    if mode == "relay":
        return "TCP relay (loss as retransmission delay)"
    return f"link shell, kernel TCP {mode.split(' ', 1)[1]}"


def markdown(rows: list[dict[str, Any]], mss: float = MSS_SHELL) -> str:
    modes = sorted({r["mode"] for r in rows}, key=lambda m: (m == "relay", m))
    by = {(r["mode"], r["rtt_ms"], r["p"]): r for r in rows}
    lines = ["| RTT ms | p | Mathis Mbps | " + " | ".join(f"{m} Mbps (/ bound)" for m in modes) + " |",
             "| ---: | ---: | ---: | " + " | ".join("---:" for _ in modes) + " |"]
    for rtt in sorted({r["rtt_ms"] for r in rows}):
        for p in sorted({r["p"] for r in rows}):
            bound = mathis_mbps(mss, rtt, p)
            cells = []
            for m in modes:
                r = by.get((m, rtt, p))
                cells.append("-" if r is None else f"{r['mbps']:.2f} ({r['mbps'] / bound:.2f})")
            lines.append(f"| {rtt:g} | {p:g} | {bound:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_points(rtts: tuple[float, ...] = RTTS_MS, losses: tuple[float, ...] = LOSSES,
               ccs: tuple[str, ...] = CONGESTION_CONTROLS, seconds: float = 5.0, seed: int = 1,
               relay: bool = True, progress: bool = True) -> dict[str, Any]:
    """Every point, shell and relay back to back per (RTT, p); the rows and the host's load around them."""
    from testbed.net.shell.bench import _Iperf3Server
    from testbed.net.shell.netns import missing_privileges

    why = missing_privileges()
    if why:
        raise UserError(why.replace("ldt link shell", "the TCP-under-loss bench"))
    load_before = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t0 = time.monotonic()
    rows: list[dict[str, Any]] = []
    server = _Iperf3Server()
    points = len(rtts) * len(losses) * (len(ccs) + (1 if relay else 0))
    # each point runs 1 s (iperf3's -O 1) plus ``seconds``: one unit a point, and each point's row as a note
    try:
        with JobProgress("link bench --mode tcp-loss", total=points, unit="points", enabled=progress) as bar:
            for rtt in rtts:
                for p in losses:
                    for cc in ccs:
                        bar.update(step=f"shell {cc}, RTT {rtt:g} ms, p {p:g}")
                        rows.append(shell_point(rtt, p, seconds, seed, cc, server.port))
                        bar.advance(1)
                        bar.note(json.dumps(rows[-1]))
                    if relay:
                        bar.update(step=f"relay, RTT {rtt:g} ms, p {p:g}")
                        rows.append(relay_point(rtt, p, seconds, seed))
                        bar.advance(1)
                        bar.note(json.dumps(rows[-1]))
    finally:
        server.close()
    return {"started": started, "elapsed_s": round(time.monotonic() - t0, 1), "cpus": os.cpu_count(),
            "load_before": load_before, "load_after": os.getloadavg(), "rows": rows}


def report_text(report: dict[str, Any], out: Path) -> str:
    return (f"{report['started']}, {report['elapsed_s']:.0f} s; load average {report['load_before'][0]:.1f} -> "
            f"{report['load_after'][0]:.1f} ({report['cpus']} CPUs); figure {out}\n\n" + markdown(report["rows"]))


def cmd_bench_tcp_loss(args: Any) -> int:
    """``ldt link bench --mode tcp-loss``: the points (fewer and shorter with ``--quick``), the figure
    written to ./tcp-loss-mathis.png, the table on stdout (``--json``: the rows)."""
    quick = getattr(args, "quick", False)
    report = run_points(losses=(0.001, 0.01, 0.05) if quick else LOSSES, seconds=2.0 if quick else 5.0,
                        seed=args.seed, progress=not args.json)
    out = Path("tcp-loss-mathis.png")
    figure(report["rows"]).savefig(out, dpi=120)
    print(json.dumps(report, indent=1) if args.json else report_text(report, out))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python3 -m testbed.net.shell.mathis", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/figures/tcp-loss-mathis.png"))
    parser.add_argument("--seconds", type=float, default=5.0, help="measured seconds per point (after 1 s)")
    parser.add_argument("--loss", type=float, action="append", help=f"loss p (repeatable; default {LOSSES})")
    parser.add_argument("--rtt", type=float, action="append", help=f"RTT in ms (repeatable; default {RTTS_MS})")
    parser.add_argument("--cc", action="append",
                        help=f"the shell's congestion controls (default {CONGESTION_CONTROLS})")
    parser.add_argument("--no-relay", action="store_true", help="leave the TCP relay out")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    report = run_points(tuple(args.rtt or RTTS_MS), tuple(args.loss or LOSSES), tuple(args.cc or CONGESTION_CONTROLS),
                        args.seconds, args.seed, relay=not args.no_relay)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure(report["rows"]).savefig(args.out, dpi=120)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    print(report_text(report, args.out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
