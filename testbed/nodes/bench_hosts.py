"""Scale over namespace hosts: real ``ldt run --isolation netns`` runs of N CAVs on 1 or 2 hosts (root).

``python3 -m testbed.nodes.bench_hosts --cavs 1,5,10,20 --hosts 1,2`` runs the default scenario with its
CAV replicated N times (``count``, ``spacing_s``), ``cavs_per_process`` CAVs per process, on one namespace
host (every node on host a, behind its router) or more (the CAVs on hosts b, c, ..., the rest on host a: every
world message crosses the backbone and two routers, every CP and download byte still only the CAV's links),
and prints one row per run: CP latency p50/p99, its part over the link's own delay (latency p50 - the
link's delay p50, per CAV, then the median), PDR, the downloads (ok / all, p50 and max time to the last
byte), and what says where the CPU is the bound: the world's missed deadlines, the share of the link
packets the relays sent late, the RSU's stalls past zenoh's lease (each re-executes it: its CP and downloads
stop for seconds), the load average, when ``go`` came (the start-up) and the most resident memory the run's
processes held at once (MiB). ``--bus`` (closed, the default; open) is the runs' ``security.bus``.
``--json FILE`` keeps the rows. The figures and the
command are in docs/nodes.md ("Scale over namespace hosts"); the code cites none of them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["scenario_data", "run_point", "format_rows", "main"]


def scenario_data(cavs: int, hosts: int, duration_s: float, per_process: int, spacing_s: float,
                  bus: str = "closed") -> dict:
    """The default scenario with ``cavs`` CAVs over ``hosts`` namespace hosts, on the ``bus`` (``closed``, the
    default: mutual TLS, usrpwd and each router's access control; or ``open``): host a has the world, links,
    cloud and RSU (and the CAVs when it is the only one), hosts b, c, ... the CAVs."""
    from testbed.config import read_yaml, resolve_profile

    data = read_yaml(resolve_profile("default", "scenarios", "scenario"))
    cav = dict(data["cavs"][0])
    cav.update(count=cavs, spacing_s=spacing_s)
    data["cavs"] = [cav]
    data.update(duration_s=duration_s, warmup_s=10.0, isolation="netns", cavs_per_process=min(per_process, cavs))
    data.setdefault("security", {})["bus"] = bus
    from testbed.runs.scenario import parse_scenario

    names = [c.id for c in parse_scenario(data).cavs]  # as ``count`` names them
    # the CAVs on hosts b, c, ... (a process's CAVs together, the processes dealt out in turn)
    per = data["cavs_per_process"]
    spread: dict[str, list[str]] = {chr(ord("b") + k): [] for k in range(hosts - 1)}
    for g in range(0, len(names), per):
        if spread:
            spread[chr(ord("b") + (g // per) % (hosts - 1))] += names[g:g + per]
    data["hosts"] = {"a": [], **spread}
    return data


def _p(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def _run_rss_mib(run_dir: Path) -> float:
    """The resident memory of the run's processes (every process whose command line names its run folder:
    the nodes, the links process, the routers), MiB."""
    total = 0
    mark = str(run_dir).encode()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if mark not in (entry / "cmdline").read_bytes():
                continue
            for line in (entry / "status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total / 1024


class _MemoryPeak:
    """The most resident memory the run's processes held at once, sampled each second (what a run of N
    CAVs costs the machine, without the other work on it)."""

    def __init__(self, run_dir: Path) -> None:
        import threading

        self.run_dir = run_dir
        self.peak = 0.0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            self.peak = max(self.peak, _run_rss_mib(self.run_dir))

    def stop(self) -> float:
        self._stop.set()
        self._t.join()
        return self.peak


def run_point(cavs: int, hosts: int, duration_s: float = 20.0, per_process: int = 5, spacing_s: float = 1.0,
              keep: Path | None = None, bus: str = "closed") -> dict:
    """One run and its row (see the module docstring); the run folder goes unless ``keep``."""
    from testbed.nodes.orchestrator import run_scenario
    from testbed.nodes.summary import summarize
    from testbed.runs.scenario import parse_scenario

    scn = parse_scenario(scenario_data(cavs, hosts, duration_s, per_process, spacing_s, bus),
                         f"default x{cavs} over {hosts} host(s), {bus} bus")
    tmp = Path(tempfile.mkdtemp(prefix="ldt-bench-hosts-"))
    run_dir = (keep or tmp) / f"cavs{cavs}-hosts{hosts}"
    t0 = time.monotonic()
    memory = _MemoryPeak(run_dir)
    try:
        try:
            result = run_scenario(scn, run_dir, progress=False)
        finally:
            mem_peak = memory.stop()
        wall = time.monotonic() - t0
        load = os.getloadavg()[0]
        s = summarize(run_dir)
        meta = json.loads((run_dir / "run.json").read_text())
        from testbed.runs.reader import open_run

        try:  # an RSU frozen past zenoh's lease (the CPU's bound) is re-executed: its CP and downloads stop
            stalls = len(open_run(run_dir).table("rsu_stalls"))
        except Exception:  # noqa: BLE001 - a run without the table
            stalls = 0
    finally:
        if keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    per_cav = s.get("cavs", {})
    over = [c["latency_ms"]["p50"] - c["link_delay_ms"]["p50"] for c in per_cav.values()
            if c.get("latency_ms", {}).get("n") and c.get("link_delay_ms", {}).get("n")]
    cp = s.get("cp", {})
    dls = s.get("downloads", [])
    dl_ms = [d["latency_to_last_byte_ms"] for d in dls if d.get("ok") and d.get("latency_to_last_byte_ms")]
    em = s.get("emulator", [])
    packets = sum(e.get("packets", 0) for e in em)
    late = sum(e.get("late", 0) for e in em)
    offsets = meta.get("hosts", {}).get("clock", {}).get("offsets", {})
    clock = max((o for h, o in offsets.items() if h != "a"), key=lambda o: abs(o.get("offset_ns", 0)), default={})
    return {"cavs": cavs, "hosts": hosts, "bus": bus, "mem_peak_mib": round(mem_peak), "status": result.status,
            "error": result.error, "wall_s": round(wall, 1),
            "go_s": meta.get("startup", {}).get("go_s"),
            "cp_p50_ms": cp.get("latency_ms", {}).get("p50"), "cp_p99_ms": cp.get("latency_ms", {}).get("p99"),
            "over_link_p50_ms": statistics.median(over) if over else None, "pdr": cp.get("pdr"),
            "cp_n": cp.get("latency_ms", {}).get("n", 0),
            "downloads_ok": sum(1 for d in dls if d.get("ok")), "downloads": len(dls),
            "dl_p50_ms": _p(dl_ms, 0.5), "dl_max_ms": max(dl_ms) if dl_ms else None,
            "world_deadline_misses": s.get("world", {}).get("deadline_misses"),
            "world_frames": s.get("world", {}).get("frames"),
            "late_share": late / packets if packets else None, "load1": round(load, 2), "rsu_stalls": stalls,
            "clock_offset_us": clock.get("offset_ns", 0) / 1e3 if clock else None,
            "clock_uncertainty_us": clock.get("uncertainty_ns", 0) / 1e3 if clock else None}


def _f(v, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def format_rows(rows: list[dict]) -> str:
    """The table docs/nodes.md shows: one line per (CAVs, hosts)."""
    head = (f"{'CAVs':>4} {'hosts':>5} {'CP p50':>7} {'CP p99':>7} {'over':>6} {'PDR':>5} {'dl ok':>6} "
            f"{'dl p50':>7} {'dl max':>7} {'missed':>7} {'late':>6} {'stall':>5} {'load':>5} {'clock':>13} "
            f"{'go s':>5} {'MiB':>5}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r["status"] != "completed":
            lines.append(f"{r['cavs']:>4} {r['hosts']:>5} {r['status']}: {str(r['error'])[:80]}")
            continue
        clock = "-" if r["clock_offset_us"] is None else \
            f"{r['clock_offset_us']:+.0f}+-{r['clock_uncertainty_us']:.0f}us"
        lines.append(f"{r['cavs']:>4} {r['hosts']:>5} {_f(r['cp_p50_ms']):>7} {_f(r['cp_p99_ms']):>7} "
                     f"{_f(r['over_link_p50_ms']):>6} {_f(r['pdr']):>5} {r['downloads_ok']:>3}/{r['downloads']:<2} "
                     f"{_f(r['dl_p50_ms'], '.0f'):>7} {_f(r['dl_max_ms'], '.0f'):>7} "
                     f"{r['world_deadline_misses'] or 0:>3}/{r['world_frames'] or 0:<3} "
                     f"{_f(r['late_share'], '.3f'):>6} {r.get('rsu_stalls', 0):>5} "
                     f"{r['load1']:>5.1f} {clock:>13} {_f(r.get('go_s'), '.0f'):>5} "
                     f"{_f(r.get('mem_peak_mib'), '.0f'):>5}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m testbed.nodes.bench_hosts", description=__doc__.split("\n")[0])
    ap.add_argument("--cavs", default="1,5,10,20", help="CAV counts, comma-separated")
    ap.add_argument("--hosts", default="1,2", help="namespace host counts (1, 2, 3, ...), comma-separated")
    ap.add_argument("--duration", type=float, default=20.0, help="real-time seconds of drive per run")
    ap.add_argument("--per-process", type=int, default=5, help="CAVs per CAV process")
    ap.add_argument("--spacing", type=float, default=1.0, help="seconds between the CAVs' departures")
    ap.add_argument("--json", type=Path, help="write the rows here too")
    ap.add_argument("--keep", type=Path, help="keep the run folders under this folder")
    ap.add_argument("--bus", choices=("closed", "open"), default="closed",
                    help="security.bus of the runs (closed: mutual TLS, usrpwd, ACL on every router)")
    args = ap.parse_args(argv)
    from testbed.nodes.isolation import missing_privileges

    why = missing_privileges()
    if why:
        print(why, file=sys.stderr)
        return 2
    rows = []
    for n in [int(x) for x in args.cavs.split(",")]:
        for h in [int(x) for x in args.hosts.split(",")]:
            rows.append(run_point(n, h, args.duration, args.per_process, args.spacing, args.keep, args.bus))
            print(json.dumps(rows[-1]), flush=True)
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
