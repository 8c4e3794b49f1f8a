"""The run summary: run.json's ``summary`` and what ``ldt run`` prints.

The numbers come from ``testbed.runs.measure`` (the one place that computes a run's KPIs,
with their definitions); this module only shapes them: ``summarize`` gives the dict that
run.json keeps, ``format_summary`` the lines ``ldt run`` prints.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from testbed.runs import schema as S
from testbed.runs.measure import link_delays, link_packets, measure, stats
from testbed.runs.reader import in_range_intervals, open_run

__all__ = ["format_summary", "in_range_intervals", "link_delays", "link_packets", "stats", "summarize"]


def summarize(run_dir: str | Path) -> dict[str, Any]:
    """What the run folder measured, as run.json's ``summary`` (``RunMeasures.summary``)."""
    return measure(open_run(run_dir)).summary()


def _f(x: Any, fmt: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


def _count(v: Any) -> bool:
    """A byte count that is there and not zero (a CAV's row has no value for a link another CAV used)."""
    return isinstance(v, (int, float, np.integer, np.floating)) and np.isfinite(v) and v != 0


def format_summary(s: dict[str, Any]) -> str:
    """The lines ``ldt run`` prints from ``summarize``'s dict."""
    lines = []
    cp = s.get("cp", {})
    lat = cp.get("latency_ms", {})
    lines.append("cooperative perception (Wi-Fi)")
    lines.append(f"  latency ms      p50 {_f(lat.get('p50'))}  p99 {_f(lat.get('p99'))}  max {_f(lat.get('max'))}"
                 f"  mean {_f(lat.get('mean'))}  n {lat.get('n', 0)}")
    d = cp.get("direct_latency_ms")
    if d:
        lines.append(f"  direct path ms  p50 {_f(d.get('p50'), '.3f')}  p99 {_f(d.get('p99'), '.3f')}  "
                     f"(middleware + Python, no link)")
    for cav, c in s.get("cavs", {}).items():
        ld = c.get("link_delay_ms", {})
        rate = c.get("data_rate_mbps", {})
        lines.append(f"  {cav:<10} PDR {_f(c.get('pdr') and 100 * c['pdr'])} % ({c['received_in_range']}/"
                     f"{c['sent_in_range']} in range, {c['in_range_s']:.1f} s)  link delay p50 "
                     f"{_f(ld.get('p50'))} ms  rate mean {_f(rate.get('mean'))} peak {_f(rate.get('peak'))} Mbps")
        chk = c.get("check_ms")
        if chk:
            lines.append(f"  {'':<10} checks ms p50 {_f(chk.get('p50'), '.3f')}  p99 {_f(chk.get('p99'), '.3f')}"
                         f"  (receipt to acceptance, after the latency's end)")
    if cp.get("rejected"):
        rej = ", ".join(f"{k} {v}" for k, v in sorted(cp["rejected"].items(), key=lambda kv: (-kv[1], kv[0])))
        lines.append(f"  refused messages (not measured): {rej}")
    unmatched = sum(c.get("unmatched_rx", 0) for c in s.get("cavs", {}).values())
    if unmatched:
        lines.append(f"  cp_rx rows no message of the RSU explains (left out of every CP KPI): {unmatched}")
    stream = (s.get("control") or {}).get("cp_stream")
    if stream:
        lines.append(f"  stream in range  fresh {stream['fresh']}  empty {stream['empty']} (with objects in the "
                     f"RSU's range {stream.get('empty_with_truth', '-')})  stale {stream['stale']}  none "
                     f"{stream['none']} steps")
    cap = s.get("capacity")
    if cap:
        lines.append(f"  capacity probe  {_f(cap['mbps'])} Mbps (100 ms windows {_f(cap['window_min_mbps'])}-"
                     f"{_f(cap['window_max_mbps'])}, offered {cap['offered_mbps']:g})")
    lines.append("agent download")
    for d in s.get("downloads", []):
        if d.get(S.OK):
            per = {t: int(d[col]) for t, col in S.BYTES_PER_TRANSPORT.items() if _count(d.get(col))}
            lines.append(f"  {d[S.CAV]:<10} {d[S.NAME]}: {d[S.BYTES]} B, last byte {_f(d[S.LATENCY_TO_LAST_BYTE_MS])}"
                         f" ms, loaded {_f(d[S.LATENCY_TO_LOADED_MS])} ms, {_f(d[S.RATE_MBPS], '.1f')} Mbps, "
                         f"retries {d[S.RETRIES]}, bytes per link {per}")
        else:
            lines.append(f"  {d[S.CAV]:<10} {d.get(S.NAME) or '-'}: refused or failed: {d.get(S.REASON)}")
    w = s.get("world")
    if w:
        lines.append(f"world: {w['frames']} frames at 10 Hz, {w['deadline_misses']} deadline misses, step p99 "
                     f"{_f(w['step_ms'].get('p99'))} ms")
        if "control_deadline_misses" in w:
            lines.append(f"closed loop: {w['control_deadline_misses']} control deadline misses (control not there "
                         f"by the next step), SUMO collisions of the ego with "
                         f"{w['ego_collision_partners'] or 'nothing'}")
    for p in s.get("passes", []):
        if not p.get(S.STARTED):
            lines.append(f"pass {p[S.CAV]}: {p[S.ENDED_BY]} (drive collisions {p.get(S.DRIVE_COLLISIONS, 0)})")
            continue
        lines.append(f"pass {p[S.CAV]} (ground truth): {p[S.ENDED_BY]}, {_f(p[S.TRAVEL_TIME_S], '.1f')} s in 15 m, "
                     f"{p[S.LOCAL_STEPS]}/{p[S.STEPS]} steps on the local agent, reward "
                     f"{_f(p[S.NORMALIZED_REWARD], '.3f')} (safety {_f(p[S.MEAN_SAFETY], '.3f')}), min TTC "
                     f"{_f(p[S.MIN_TTC_S])} s, collisions {p[S.COLLISIONS]} (drive {p.get(S.DRIVE_COLLISIONS, 0)}), "
                     f"near misses {p[S.NEAR_MISSES]}, control misses {p[S.CONTROL_MISSES]}, "
                     f"completed {bool(p[S.COMPLETED])}")
    c = s.get("control")
    if c:
        inf = c["inference_ms"]
        lines.append(f"control: {c['steps']} CAV steps, {c['local_mode_steps']} with the local agent "
                     f"({c['local_range_steps']} inside 15 m), inference p50 {_f(inf.get('p50'), '.3f')} p99 "
                     f"{_f(inf.get('p99'), '.3f')} ms, CP silent in range {c['cp_silent_steps_in_range']} steps")
    return "\n".join(lines)
