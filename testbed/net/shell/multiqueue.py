"""Does ``IFF_MULTI_QUEUE`` help the link shell? One queue and one forwarding thread against two of each.

Issue 20 asks for several TUN queues or threads only where a measurement shows they help. This
measures the ceiling of what they could give: a TUN pair like the shell's (a device in a network
namespace of its own, one outside, ``IFF_VNET_HDR`` and TSO on) forwarded by a plain copy, with no
link model, by ``queues`` threads, thread k moving queue k of each device. With two queues the kernel
spreads the flows over them by their hash (``tun_select_queue``), so the measurements take two flows:

- **unshaped**: ``iperf3 -P 2`` from the namespace to a server outside, and ``-P 1``;
- **10,000/s**: two UDP flows of 5,000 stamped datagrams/s each, the one-way time through the pair
  (one clock: the sender's stamp, the receiver's kernel stamp), p50 and p99.

The shell's forwarder adds the link model's Python work per packet to this copy; if two threads do not
speed up the copy, they cannot speed up the forwarder (both hold the GIL for all but the syscalls).

The copying threads run with ``SCHED_FIFO`` (priority 10), as the shell's forwarder does with its
default ``rt`` timing. ``python3 -m testbed.net.shell.multiqueue [--seconds S] [--rounds N]`` (root):
the table docs/links.md quotes.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import select
import shutil
import struct
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from testbed.errors import UserError
from testbed.net.shell import gso, netns

IFF_MULTI_QUEUE = 0x0100
NAME = "ldtmq"
INSIDE, OUTSIDE = "10.203.0.2", "10.203.0.1"


def open_queue(name: str) -> int:
    """One more queue of the multi-queue TUN device ``name`` (made by the first call), offloads on."""
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        flags = netns.IFF_TUN | netns.IFF_NO_PI | gso.IFF_VNET_HDR | IFF_MULTI_QUEUE
        fcntl.ioctl(fd, netns.TUNSETIFF, struct.pack("16sH22x", name.encode(), flags))
        fcntl.ioctl(fd, gso.TUNSETOFFLOAD, gso.TUN_F_CSUM | gso.TUN_F_TSO4 | gso.TUN_F_TSO_ECN)
    except BaseException:
        os.close(fd)
        raise
    return fd


class CopyPair:
    """A namespace with device ``ldtmqi`` and ``ldtmqo`` outside, ``queues`` queues each, and as many
    threads copying queue k of one to queue k of the other. ``close`` removes all of it."""

    def __init__(self, queues: int, fifo: int = 10) -> None:
        self.queues, self.fifo = queues, fifo
        self.ns = f"ldtmq{os.getpid()}"
        self.fds: list[int] = []
        self._stop = False
        self.threads: list[threading.Thread] = []
        subprocess.run(["ip", "netns", "add", self.ns], check=True)
        try:
            home = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)
            target = os.open(f"/run/netns/{self.ns}", os.O_RDONLY | os.O_CLOEXEC)
            try:
                netns.setns(target, netns.CLONE_NEWNET)
                self.inside = [open_queue(NAME + "i") for _ in range(queues)]
            finally:
                netns.setns(home, netns.CLONE_NEWNET)
                os.close(home)
                os.close(target)
            self.outside = [open_queue(NAME + "o") for _ in range(queues)]
            self.fds = self.inside + self.outside
            ip = ["ip", "netns", "exec", self.ns, "ip"]
            for cmd in (ip + ["addr", "add", INSIDE, "peer", OUTSIDE, "dev", NAME + "i"],
                        ip + ["link", "set", NAME + "i", "up"], ip + ["link", "set", "lo", "up"],
                        ip + ["route", "add", "default", "dev", NAME + "i"],
                        ["ip", "addr", "add", OUTSIDE, "peer", INSIDE, "dev", NAME + "o"],
                        ["ip", "link", "set", NAME + "o", "up"]):
                subprocess.run(cmd, check=True)
            for k in range(queues):
                t = threading.Thread(target=self._copy, args=(self.inside[k], self.outside[k]), daemon=True)
                t.start()
                self.threads.append(t)
        except BaseException:
            self.close()
            raise

    def _copy(self, a: int, b: int) -> None:
        if self.fifo:  # as the shell's forwarder with `rt`: SCHED_FIFO, this thread only
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo))
        other = {a: b, b: a}
        while not self._stop:
            ready, _, _ = select.select([a, b], [], [], 0.2)
            for fd in ready:
                for _ in range(64):
                    try:
                        data = os.read(fd, 65535 + gso.VNET_HDR_LEN)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        return
                    try:
                        os.write(other[fd], data)
                    except OSError:
                        pass

    def run_inside(self, argv: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", self.ns, *argv], capture_output=True, text=True,
                              timeout=timeout)

    def close(self) -> None:
        self._stop = True
        for t in self.threads:
            t.join(2.0)
        for fd in self.fds:
            os.close(fd)
        self.fds = []
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)


def iperf3_mbps(pair: CopyPair, port: int, flows: int, seconds: float) -> float:
    out = pair.run_inside(["iperf3", "-c", OUTSIDE, "-p", str(port), "-P", str(flows), "-t", str(seconds),
                           "-O", "1", "-J"], timeout=seconds + 30)
    return json.loads(out.stdout)["end"]["sum_received"]["bits_per_second"] / 1e6


# two senders of stamped datagrams (testbed.net.bench.send_udp) from the namespace, one flow each
_SENDERS = ("import sys, threading; from testbed.net.bench import send_udp; "
            "ts = [threading.Thread(target=send_udp, args=((sys.argv[1], int(p)), int(sys.argv[3]), float(sys.argv[4]),"
            " 200)) for p in sys.argv[2].split(',')]; [t.start() for t in ts]; [t.join() for t in ts]")


def udp_one_way_ms(pair: CopyPair, rate_pps: float, seconds: float) -> np.ndarray:
    """One-way times (ms) of two flows of ``rate_pps / 2`` datagrams/s each through the pair."""
    from testbed.net.bench import UdpReceiver

    receivers = [UdpReceiver("0.0.0.0") for _ in range(2)]
    count = int(rate_pps / 2 * seconds)
    pair.run_inside([sys.executable, "-c", _SENDERS, OUTSIDE, ",".join(str(r.port) for r in receivers),
                     str(count), str(rate_pps / 2)], timeout=seconds * 4 + 30)
    rows = np.concatenate([r.finish(settle_s=0.1)[:, :3] for r in receivers])
    return (rows[:, 2] - rows[:, 1]) / 1e6


def measure(seconds: float = 3.0, rate_pps: float = 10_000, rounds: int = 3) -> list[dict[str, Any]]:
    """Each case with one queue and with two, alternated so that both meet the same host."""
    if os.geteuid() != 0 or shutil.which("iperf3") is None or shutil.which("ip") is None:
        raise UserError("the multi-queue measurement needs root, iperf3 and ip (iproute2)")
    port = 5290 + os.getpid() % 100
    server = subprocess.Popen(["iperf3", "-s", "-p", str(port), "-B", "0.0.0.0"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    rows: dict[int, dict[str, Any]] = {q: {"queues": q, "mbps_p1": [], "mbps_p2": [], "udp_ms": []} for q in (1, 2)}
    try:
        for _round in range(rounds):
            for q in (1, 2):
                pair = CopyPair(q)
                try:
                    if _round == 0:
                        time.sleep(0.3)  # the server binds OUTSIDE once the device has it
                    rows[q]["mbps_p1"].append(iperf3_mbps(pair, port, 1, seconds))
                    rows[q]["mbps_p2"].append(iperf3_mbps(pair, port, 2, seconds))
                    rows[q]["udp_ms"].append(udp_one_way_ms(pair, rate_pps, seconds))
                finally:
                    pair.close()
    finally:
        server.terminate()
        server.wait(5)
    out = []
    for q, r in rows.items():
        ms = np.concatenate(r["udp_ms"])
        out.append({"queues": q, "threads": q, "iperf3_P1_mbps": r["mbps_p1"], "iperf3_P2_mbps": r["mbps_p2"],
                    "udp_pps": rate_pps, "udp_received": int(len(ms)),
                    "udp_p50_ms": float(np.median(ms)), "udp_p99_ms": float(np.quantile(ms, 0.99))})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m testbed.net.shell.multiqueue", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rounds", type=int, default=3, help="each case this many times, the cases alternated")
    args = ap.parse_args(argv)
    t0, load0 = time.gmtime(), os.getloadavg()[0]
    rows = measure(args.seconds, rounds=args.rounds)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', t0)}, load average {load0:.1f} before / "
          f"{os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs")
    print("| queues = threads | iperf3 -P 1 Mbps | iperf3 -P 2 Mbps | 2 x 5,000/s UDP one-way p50 / p99 |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['queues']} | {', '.join(f'{x:.0f}' for x in r['iperf3_P1_mbps'])} | "
              f"{', '.join(f'{x:.0f}' for x in r['iperf3_P2_mbps'])} | "
              f"{r['udp_p50_ms']:.3f} / {r['udp_p99_ms']:.3f} ms ({r['udp_received']}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
