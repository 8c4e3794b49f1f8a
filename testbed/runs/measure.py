"""Every KPI of a run, computed once from its run folder: ``measure(open_run(run_dir))``.

The run summary (``testbed.nodes.summary``: run.json and what ``ldt run`` prints), the KPI
check (``testbed.kpi.measure``: one :class:`Measurement` per KPI name) and the networked
experiment's rows (``testbed.drive.networked``: the CP and timing of a closed-loop pass)
all take their numbers from :class:`RunMeasures`; none computes its own.

Definitions (``docs/nodes.md`` and the design notes' "Measurement definitions"):

* Which CP counts: only the messages the CAV accepted (``cp_rx``: signed by its own RSU's
  certificate, fresh, plausible, not a replay: ``testbed.nodes.cp_auth``), and of those only the
  rows whose sequence number and send stamp are a message its RSU stamped (``cp_tx``): a
  row nothing sent explains is no measurement and is counted apart (``unmatched_rx``), so no
  hostile row can move the latency or the PDR, even in a run with ``security.cp: plain``.
  Refused messages are counted by reason (``cp_rejects``: ``rejected``), never measured.
* CP stream state (``cav_state.cp_state`` per step in range): steps with CP fresh, empty (a
  fresh message with no object), stale (the newest accepted one too old: the stream stopped)
  or none; ``empty_with_truth``: empty steps while ground-truth objects were inside the RSU's
  sensor range (docs/kpi.md).
* CP latency: one-way, the RSU's publish stamp to the CAV subscriber's receipt stamp
  (``time.time_ns()`` on one host), per message received.
* CP reliability (PDR): distinct sequence numbers received over those the CAV's RSU
  stamped while the CAV was inside its Wi-Fi link's range, from the links node's
  record (``link_state``; the start-up interval before the first pose is left out: the
  probe ran there). A message stamped in range and lost counts, one out of range does
  not; one the RSU refused to send as too large (``cp_tx.sent`` false) was stamped in
  range and never arrived: it counts as lost.
* CP data rate (the CP service's delivered rate, DESIGN.md's "bytes per second over sliding
  windows, peak and mean"): CP bytes the CAV received in 1 s windows sliding by 100 ms, each
  window inside one of its in-range intervals (peak: the fullest window); the mean is the
  bytes received in range over the time in range. What the CP carried is said beside it
  (``CpTraffic``: object lists, or raw sensor data frames, with their size and the rate the
  RSU offered in range): an object-list stream of 0.07 Mbit/s says nothing about a 25 Mbit/s
  requirement.
* Link capacity (``link.wifi_capacity_mbps``, not a CP figure): the saturating probe's
  delivered bytes over its receive span, and per 100 ms window (the last, partial window
  left out).
* Link delay: what the Wi-Fi link applied to the datagrams that entered it in range
  (egress - ingress of delivered packets in its per-packet log).
* Download: request to last byte and to a verified, loaded agent; data rate; bytes per
  link; size: the transfer image of each verified bundle. Reliability: the share of
  downloads verified and loaded.
* Inference: the local agent's time per control step at the CAV.
* Deadline misses: world steps that ended after their 100 ms, and closed-loop controls
  that had not arrived by the next step.
* In a closed-loop pass (``passes``: the world's ground-truth window from entering to
  leaving the local range): CP the CAV's RSU stamped inside the window and what of it
  arrived (PDR, latency, bytes over the window), and the controller's time per step
  (the agent's inference or the planner's).

A KPI with no sample is "not measured" (``Measurement.measured`` false): never a pass.

The emulator's own error (``EmulatorError``, from the links node's ``link_timing`` table:
actual minus scheduled egress per link, direction and transport, and the packets the
emulator itself lost) is carried beside the KPIs whose samples crossed an emulated link
(``KPI_PATHS``): CP latency and reliability over the CAV's Wi-Fi link, UDP, RSU -> CAV
("down": from the relay's listening side, the RSU, to the CAV that connected); the download's
latencies over the links that carried its bytes, TCP, a request up and its reply down. A run
without the table (one recorded before the emulator measured itself) says "emulator error not
measured"; that is no error.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from testbed.net.packet_log import read_packet_log
from testbed.runs import schema as S
from testbed.runs.reader import RunFolder, within
from testbed.runs.tables import TABLES_DIR

__all__ = [
    "KPI_NAMES",
    "RATE_WINDOW_NS",
    "RATE_STEP_NS",
    "CavCp",
    "CpTraffic",
    "EmulatorError",
    "KPI_PATHS",
    "KpiEmulatorError",
    "LinkTiming",
    "Measurement",
    "PassMeasure",
    "RunMeasures",
    "link_delays",
    "emulator_error",
    "link_packets",
    "link_timings",
    "measure",
    "sliding_rates_mbps",
    "stats",
]

#: the KPIs ``RunMeasures.kpis`` gives (``testbed.kpi.requirements.KPIS`` names the ones a row may judge)
KPI_NAMES = ("cp.reliability", "cp.latency_ms", "cp.data_rate_mbps", "link.wifi_capacity_mbps", "download.data_size_mb",
             "download.latency_ms", "download.loaded_latency_ms", "download.data_rate_mbps", "download.reliability",
             "control.inference_ms", "control.deadline_misses")
#: the CP data rate's window and its step: 1 s (bytes per second), sliding by one world step
RATE_WINDOW_NS = 1_000_000_000
RATE_STEP_NS = 100_000_000


def sliding_rates_mbps(t_ns: np.ndarray, nbytes: np.ndarray, intervals: list[tuple[int, int]],
                       window_ns: int = RATE_WINDOW_NS, step_ns: int = RATE_STEP_NS) -> np.ndarray:
    """Mbit/s in each window ``[a, a + window_ns)`` for ``a`` from each interval's start by ``step_ns``, every
    window inside its interval (an interval shorter than a window gives none): bytes with ``t_ns`` inside."""
    t = np.asarray(t_ns, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    t = t[order]
    cum = np.concatenate([[0], np.cumsum(np.asarray(nbytes, dtype=np.float64)[order])])
    out = []
    for a, b in intervals:
        starts = np.arange(a, b - window_ns + 1, step_ns, dtype=np.int64)
        if not len(starts):
            continue
        lo = np.searchsorted(t, starts, side="left")
        hi = np.searchsorted(t, starts + window_ns, side="left")
        out.append((cum[hi] - cum[lo]) * 8 / (window_ns / 1e9) / 1e6)
    return np.concatenate(out) if out else np.zeros(0)


def stats(values: Any) -> dict[str, Any]:
    """n, min, mean, p50, p99, max of the values that are not NaN (``{"n": 0}`` without any)."""
    v = np.asarray(pd.Series(values, dtype="float64").dropna(), dtype=float)
    if len(v) == 0:
        return {"n": 0}
    return {"n": len(v), "min": float(v.min()), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


@dataclass
class Measurement:
    """One KPI of a run: its samples, and the KPI as one number where it is one."""

    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    value: float | None = None
    """The KPI as one number where it is one (a ratio over all samples, a count)."""
    samples: int = 0
    note: str = ""
    emulator: KpiEmulatorError | None = None
    """The emulator's error on the links the samples crossed (None: the KPI crosses no emulated link)."""

    @property
    def measured(self) -> bool:
        return self.samples > 0 and (self.value is not None or len(self.values) > 0)

    def stat(self, name: str) -> float | None:
        if name == "value":
            return self.value if self.value is not None else (float(self.values[0]) if len(self.values) == 1 else None)
        return self.stats()[name]

    def stats(self) -> dict:
        """min, mean, p50, p99, max of the samples (None without any) and their count."""
        s = stats(self.values)
        return {k: s.get(k) for k in ("min", "mean", "p50", "p99", "max")} | {"n": self.samples}


@dataclass(frozen=True)
class CavCp:
    """CP of one CAV over its time in range."""

    cav: str
    rsu: str
    in_range_s: float
    sent_in_range: int
    received_in_range: int
    latency_ms: np.ndarray
    """Per message received (every receipt of the CAV, as the latency's definition has it)."""
    rate_per_s_mbps: np.ndarray
    """Received CP bit rate per 1 s window from the first receipt (the per-second series of a plot)."""
    link_delay_ms: np.ndarray
    rate_windows_mbps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The CP data rate: received bit rate per 1 s window sliding by 100 ms, inside the in-range intervals."""
    received_bytes_in_range: int = 0
    """CP bytes received while in range."""
    offered_bytes_in_range: int = 0
    """CP bytes the CAV's RSU sent (``cp_tx.sent``) while the CAV was in range."""
    unmatched_rx: int = 0
    """``cp_rx`` rows that no message of the CAV's RSU (``cp_tx``) explains: left out of every CP KPI."""
    check_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The CAV's checks per accepted message (receipt to acceptance): the latency ends at the receipt,
    so what the checks add before a message is used is said beside it."""

    @property
    def rate_mean_mbps(self) -> float | None:
        """Bytes received in range over the time in range (None without time in range)."""
        return self.received_bytes_in_range * 8 / self.in_range_s / 1e6 if self.in_range_s > 0 else None

    @property
    def pdr(self) -> float | None:
        return self.received_in_range / self.sent_in_range if self.sent_in_range else None


@dataclass(frozen=True)
class CpTraffic:
    """What the CP stream of a run carried: each verdict on CP names it (``text``)."""

    mode: str
    """"objects" (object lists), "raw" (sensor data frames), or "" (a plan that does not say)."""
    message_bytes: float | None
    """Mean size of the messages the RSUs sent (None: none sent)."""
    offered_mbps: float | None
    """What the RSUs sent while their CAVs were in range, over the time in range."""
    delivered_mbps: float | None
    """What the CAVs received in range, over the time in range."""
    encoding: str = "compact"
    """The wire format of the messages (``cp.encoding``: compact, ros2 or cpm): it sets the bytes TR
    22.886's rows judge."""

    @property
    def kind(self) -> str:
        return {"objects": "object lists", "raw": "sensor data frames"}.get(self.mode, "CP messages")

    @property
    def text(self) -> str:
        """"sensor data frames (312,504 B) at 25.0 Mbit/s offered, 3.1 Mbit/s delivered in range"."""
        size = f" ({self.message_bytes:,.0f} B)" if self.message_bytes is not None else ""
        kind = self.kind if self.encoding == "compact" else f"{self.kind} ({self.encoding})"
        if self.offered_mbps is None:
            return f"{kind}{size}, none sent in range"
        got = "-" if self.delivered_mbps is None else f"{self.delivered_mbps:.3g}"
        return f"{kind}{size} at {self.offered_mbps:.3g} Mbit/s offered, {got} Mbit/s delivered in range"


@dataclass(frozen=True)
class PassMeasure:
    """One closed-loop pass (a ``passes`` row) and what the network and the controller did inside it."""

    row: dict[str, Any]
    """The ``passes`` row as written (ground truth, measured by the world)."""
    window_ns: tuple[int, int] | None
    """[enter, exit] wall clock of the pass; None when the ego never entered the local range."""
    controller_ms: np.ndarray
    cp_sent: int
    cp_received: int
    cp_pdr: float | None
    cp_latency_ms: np.ndarray
    cp_rate_mbps: float
    """Bytes received over the window; NaN without a window or without CP sent in it."""
    download: dict[str, Any]
    """The pass's CAV's first download row ({} without one)."""

    @property
    def download_before_range(self) -> bool | None:
        """Verified and loaded before the ego entered the local range (None without a download)."""
        d = self.download
        if not d:
            return None
        loaded = _ns(d.get(S.T_LOADED_NS))
        return bool(d.get(S.OK)) and self.window_ns is not None and loaded is not None and loaded <= self.window_ns[0]


@dataclass(frozen=True)
class RunMeasures:
    """Everything measured in one run (see the module docstring for the definitions)."""

    cavs: dict[str, CavCp]
    direct_latency_ms: np.ndarray
    rejected: dict[str, int]
    capacity: dict[str, Any] | None
    downloads: list[dict[str, Any]]
    world: dict[str, Any] | None
    passes: list[PassMeasure]
    control: dict[str, Any] | None
    inference_ms: np.ndarray
    deadline_misses: float | None
    world_frames: int
    cp_traffic: CpTraffic = field(default_factory=lambda: CpTraffic("", None, None, None))
    emulator: EmulatorError = field(default_factory=lambda: EmulatorError())
    """The emulator's own timing error and faults per link (``link_timing``)."""
    kpi_paths: dict[str, list[list[Crossing]]] = field(default_factory=dict)
    """KPI -> the paths through emulated links its samples took (``KPI_PATHS``)."""

    def emulator_for(self, kpi: str) -> KpiEmulatorError | None:
        """The emulator's error on the KPI's samples; None for a KPI that crosses no emulated link."""
        return self.emulator.for_kpi(kpi, self.kpi_paths.get(kpi, [])) if kpi in KPI_PATHS else None

    # ---- the CP totals over all CAVs
    @property
    def sent_in_range(self) -> int:
        return sum(c.sent_in_range for c in self.cavs.values())

    @property
    def received_in_range(self) -> int:
        return sum(c.received_in_range for c in self.cavs.values())

    @property
    def pdr(self) -> float | None:
        return self.received_in_range / self.sent_in_range if self.sent_in_range else None

    @property
    def cp_latency_ms(self) -> np.ndarray:
        lat = [c.latency_ms for c in self.cavs.values() if len(c.latency_ms)]
        return np.concatenate(lat) if lat else np.zeros(0)

    # ---- the summary (run.json's "summary", ``format_summary``'s input)
    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"cavs": {}}
        for cav_id, c in self.cavs.items():
            d: dict[str, Any] = {"in_range_s": c.in_range_s, "sent_in_range": c.sent_in_range,
                                 "received_in_range": c.received_in_range, "pdr": c.pdr,
                                 "latency_ms": stats(c.latency_ms), "unmatched_rx": c.unmatched_rx}
            if len(c.check_ms):
                d["check_ms"] = stats(c.check_ms)
            if len(c.rate_windows_mbps):
                d["data_rate_mbps"] = {"mean": c.rate_mean_mbps, "peak": float(c.rate_windows_mbps.max()),
                                       "windows": len(c.rate_windows_mbps)}
            if len(c.link_delay_ms):
                d["link_delay_ms"] = stats(c.link_delay_ms)
            out["cavs"][cav_id] = d
        t = self.cp_traffic
        out["cp"] = {"latency_ms": stats(self.cp_latency_ms), "pdr": self.pdr, "sent_in_range": self.sent_in_range,
                     "received_in_range": self.received_in_range,
                     "traffic": {"mode": t.mode, "encoding": t.encoding, "message_bytes": t.message_bytes,
                                 "offered_mbps": t.offered_mbps, "delivered_mbps": t.delivered_mbps, "text": t.text}}
        if len(self.direct_latency_ms):
            out["cp"]["direct_latency_ms"] = stats(self.direct_latency_ms)
        out["cp"]["rejected"] = dict(self.rejected)
        if self.capacity is not None:
            out["capacity"] = dict(self.capacity)
        out["downloads"] = [dict(d) for d in self.downloads]
        if self.world is not None:
            out["world"] = dict(self.world)
        if self.passes:
            out["passes"] = [{k: p.row[k] for k in _PASS_KEEP if k in p.row} for p in self.passes]
        if self.control is not None:
            out["control"] = dict(self.control)
        if self.emulator.measured:
            out["emulator"] = self.emulator.rows()
        return out

    def _cp_trust_note(self) -> str:
        """What the CP KPIs leave out, said beside them: refused messages by reason, unexplained rows,
        empty steps while the RSU had objects to see (empty when there is nothing to say)."""
        parts = []
        if self.rejected:
            parts.append("refused, not measured: " + ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())))
        unmatched = sum(c.unmatched_rx for c in self.cavs.values())
        if unmatched:
            parts.append(f"{unmatched} cp_rx rows no RSU message explains, left out")
        stream = (self.control or {}).get("cp_stream") or {}
        if stream.get("empty_with_truth"):
            parts.append(f"{stream['empty_with_truth']} steps in range with an empty CP stream while the RSU's "
                         "range held objects")
        return f" ({'; '.join(parts)})" if parts else ""

    # ---- one Measurement per KPI
    def kpis(self) -> dict[str, Measurement]:
        out: dict[str, Measurement] = {}
        pdrs = [c.pdr * 100 for c in self.cavs.values() if c.pdr is not None]
        traffic = self.cp_traffic.text + self._cp_trust_note()
        out["cp.reliability"] = Measurement(np.array(pdrs), None if self.pdr is None else self.pdr * 100,
                                            self.sent_in_range, f"PDR over the messages sent in range: {traffic}")
        lat = self.cp_latency_ms
        out["cp.latency_ms"] = Measurement(lat, None, len(lat), f"one-way, publish call to receipt: {traffic}"
                                           if len(lat) else f"no CP message was received: {traffic}")
        windows = [c.rate_windows_mbps for c in self.cavs.values() if len(c.rate_windows_mbps)]
        rates = np.concatenate(windows) if windows else np.zeros(0)
        out["cp.data_rate_mbps"] = Measurement(
            rates, self.cp_traffic.delivered_mbps if len(rates) else None, len(rates),
            f"CP bytes received per 1 s window sliding by 100 ms while in range (value: the mean in range): {traffic}"
            if len(rates) else f"no 1 s window in range: {traffic}")
        cap = self.capacity
        out["link.wifi_capacity_mbps"] = Measurement(
            np.array([cap["mbps"]]) if cap and cap.get("mbps") else np.zeros(0), cap.get("mbps") if cap else None,
            int(cap["messages"]) if cap else 0,
            f"link capacity: the saturating probe of the first CAV's Wi-Fi link before the drive "
            f"({cap['offered_mbps']:g} Mbit/s offered for {cap['span_s']:.2g} s), not CP traffic"
            if cap else "no capacity probe ran")
        dls = self.downloads
        ok = [d for d in dls if d.get(S.OK)]

        def col(key: str) -> np.ndarray:
            return np.array([float(d[key]) for d in ok if _num(d.get(key)) is not None])

        size = np.array([float(_num(d.get(S.IMAGE_BYTES)) or d.get(S.BYTES)) / 1e6 for d in ok])
        out["download.data_size_mb"] = Measurement(size, None, len(size), "transfer image of each verified bundle")
        for key, name in ((S.LATENCY_TO_LAST_BYTE_MS, "download.latency_ms"),
                          (S.LATENCY_TO_LOADED_MS, "download.loaded_latency_ms"),
                          (S.RATE_MBPS, "download.data_rate_mbps")):
            v = col(key)
            out[name] = Measurement(v, None, len(v), "per download")
        share = 100.0 * len(ok) / len(dls) if dls else None
        out["download.reliability"] = Measurement(np.array([share]) if dls else np.zeros(0), share, len(dls),
                                                  f"{len(ok)} of {len(dls)} downloads verified and loaded")
        inf = self.inference_ms
        out["control.inference_ms"] = Measurement(inf, None, len(inf), "steps driven by the local agent")
        misses = self.deadline_misses
        out["control.deadline_misses"] = Measurement(
            np.array([misses]) if misses is not None else np.zeros(0), misses, self.world_frames,
            "world steps at 10 Hz that ended late, and closed-loop controls that came after their step")
        for kpi in KPI_PATHS:
            out[kpi].emulator = self.emulator_for(kpi)
        return out


_PASS_KEEP = (S.CAV, S.STARTED, S.ENDED_BY, S.STEPS, S.NORMALIZED_REWARD, S.MEAN_SAFETY, S.MEAN_EFFI, S.MEAN_DEV,
              S.TRAVEL_TIME_S, S.MIN_TTC_S, S.COLLISIONS, S.COLLIDED_WITH, S.NEAR_MISSES, S.COMPLETED, S.TIMED_OUT,
              S.LOCAL_STEPS, S.CONTROL_MISSES, S.DRIVE_COLLISIONS, S.DRIVE_COLLIDED_WITH, S.ENTER_WALL_NS,
              S.EXIT_WALL_NS, S.START_EPISODE, S.START_DENSITY_CLASS, S.START_OBJECTS_IN_AREA, S.START_MATCHED)


def _ns(v: Any) -> int | None:
    """A nanosecond stamp, exact (an int stays an int: a float has 53 bits, a stamp about 61); None for
    None / NaN."""
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return int(v)
    f = _num(v)
    return None if f is None else int(f)


def _num(v: Any) -> float | None:
    """A number, or None for None / NaN / a value that is not one."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return None if np.isnan(f) else f


# ----------------------------------------------------------------------------- the emulator's own error

#: the statistic a row judges of a KPI's samples -> the statistic of the emulator's error weighed against it
#: (docs/kpi.md, "The emulator's error"): the same quantile (where a link's own delay is narrow, a latency's
#: quantile is the error's quantile plus a constant), the max for the max and for a single value, p99 for the
#: mean (the table holds no mean; the mean lies below the p99 unless the top 1 % carries most of the error)
ERROR_STATISTIC = {"min": "p50", "p50": "p50", "mean": "p99", "p99": "p99", "max": "max", "value": "max"}
#: the KPIs whose samples cross an emulated link, and which link rows they crossed (``_kpi_paths``)
KPI_PATHS = {
    "cp.latency_ms": "each CAV's Wi-Fi link, UDP, RSU -> CAV (down)",
    "cp.reliability": "each CAV's Wi-Fi link, UDP, RSU -> CAV (down)",
    "download.latency_ms": "the links that carried each verified download's bytes (mmWave unless the downloads "
                           "table says otherwise), TCP, a request up plus its reply down",
    "download.loaded_latency_ms": "as download.latency_ms",
}
#: a transport of ``schema.BYTES_PER_TRANSPORT`` -> the link transport of its relay (None: whichever it has:
#: the mmWave link is TCP, or UDP under QUIC)
_DOWNLOAD_TRANSPORT = {"mmwave": None, "wifi": "tcp", "cellular": "tcp"}

Crossing = tuple[str, str, "str | None"]
"""(link, direction, transport or None for any) that a sample crossed."""


@dataclass(frozen=True)
class LinkTiming:
    """One ``link_timing`` row: what the emulator did to the packets of one link, direction and transport."""

    COLUMNS: ClassVar[tuple[str, ...]] = S.TABLES[S.LINK_TIMING].names
    """The table's columns, in order, as ``testbed.runs.schema`` declares them: the fields below are named
    alike, so ``row()`` is a row of it."""

    link: str
    direction: str
    transport: str
    release: str | None
    """The path that read and sent them (``testbed.net.timing.RELEASE_PATHS``; None: the writer did not say)."""
    packets: int
    delivered: int
    emulated_drops: int
    """Dropped by the link model (loss, queue, outage, MTU): the emulation, not a fault."""
    kernel_drops: int
    send_errors: int
    late: int | None
    """Delivered more than ``late_after_ms`` after scheduled (None: a log without scheduled egress)."""
    late_after_ms: float
    err_p50_ms: float
    err_p99_ms: float
    err_max_ms: float

    @property
    def faults(self) -> int:
        """Packets the emulator lost by its own fault (dropped by the kernel before the relay read them, or a
        failed send): a loss the link model never decided."""
        return self.kernel_drops + self.send_errors

    @property
    def name(self) -> str:
        return f"{self.link} {self.transport} {self.direction}"

    def error_ms(self, stat: str) -> float | None:
        """|actual - scheduled egress| at ``stat`` (p50, p99, max), ms; None without a delivered packet."""
        v = {"p50": self.err_p50_ms, "p99": self.err_p99_ms, "max": self.err_max_ms}[stat]
        f = _num(v)
        return None if f is None else abs(f)

    def matches(self, crossing: Crossing) -> bool:
        link, direction, transport = crossing
        return self.link == link and self.direction == direction and transport in (None, self.transport)

    def row(self) -> dict[str, Any]:
        """The row as the table has it (an error without a value: None)."""
        return {k: (_num(getattr(self, k)) if k.endswith("_ms") else getattr(self, k)) for k in self.COLUMNS}


@dataclass(frozen=True)
class KpiEmulatorError:
    """The emulator's error that applies to one KPI's samples.

    ``paths``: the ways a sample went, each the series of link rows it crossed (a download's request up and
    its reply down); the samples of the KPI pool several (one per CAV), so the error of a statistic is the
    worst path's sum of its crossings' errors."""

    kpi: str
    measured: bool
    """False: the run has no ``link_timing`` table, or no row for any path the KPI's samples took."""
    paths: tuple[tuple[LinkTiming, ...], ...] = ()
    note: str = ""
    """Why it is not measured, or the crossings the table has no row for."""

    def error_ms(self, statistic: str) -> float | None:
        """The error (ms) weighed against the KPI's ``statistic`` (``ERROR_STATISTIC``); None: not measured."""
        stat = ERROR_STATISTIC.get(statistic, "max")
        sums = []
        for path in self.paths:
            errs = [r.error_ms(stat) for r in path]
            if errs and all(e is not None for e in errs):
                sums.append(sum(errs))
        return max(sums) if sums else None

    def basis(self, statistic: str) -> str:
        """"err p99 of cav-1.wifi udp down": which error of which links."""
        stat = ERROR_STATISTIC.get(statistic, "max")
        names = sorted({" + ".join(r.name for r in path) for path in self.paths})
        return f"emulator error {stat} of {', '.join(names)}" if names else "emulator error not measured"

    @property
    def links(self) -> tuple[LinkTiming, ...]:
        """Each row the KPI's samples crossed, once."""
        out: list[LinkTiming] = []
        for path in self.paths:
            out.extend(r for r in path if r not in out)
        return tuple(out)

    @property
    def faults(self) -> int:
        """Packets the emulator lost by its own fault on those rows (kernel drops and send errors)."""
        return sum(r.faults for r in self.links)

    @property
    def late(self) -> int:
        return sum(r.late or 0 for r in self.links)


@dataclass(frozen=True)
class EmulatorError:
    """The emulator's own timing error in one run: the ``link_timing`` rows, or "not measured"."""

    links: tuple[LinkTiming, ...] = ()
    measured: bool = False
    note: str = "emulator error not measured: the run has no link_timing table (recorded before the emulator " \
                "measured itself)"

    def for_kpi(self, kpi: str, paths: list[list[Crossing]]) -> KpiEmulatorError:
        """The error on the ``paths`` (each a series of crossings) the KPI's samples took."""
        if not self.measured:
            return KpiEmulatorError(kpi, False, note=self.note)
        found, missing = [], []
        for path in paths:
            rows = []
            for c in path:
                hit = [r for r in self.links if r.matches(c)]
                if not hit:
                    missing.append(f"{c[0]} {c[2] or ''} {c[1]}".replace("  ", " "))
                    break
                rows.append(max(hit, key=lambda r: r.error_ms("max") or 0.0))
            else:
                found.append(tuple(rows))
        note = f"no link_timing row for {', '.join(missing)}" if missing else ""
        if not found:
            note = "emulator error not measured: " + (note or "the KPI's samples crossed no link in the table")
        return KpiEmulatorError(kpi, bool(found), tuple(found), note)

    def rows(self) -> list[dict[str, Any]]:
        return [r.row() for r in self.links]


def link_timings(df: pd.DataFrame) -> list[LinkTiming]:
    """The ``link_timing`` table's rows (a count without a value reads as 0, an error as NaN)."""
    def i(v: Any) -> int:
        f = _num(v)
        return 0 if f is None else int(f)

    def maybe(v: Any) -> int | None:
        f = _num(v)
        return None if f is None else int(f)

    def f(v: Any) -> float:
        x = _num(v)
        return float("nan") if x is None else x

    def text(v: Any) -> str | None:
        return None if v is None or (isinstance(v, float) and v != v) else str(v)

    return [LinkTiming(str(r[S.LINK]), str(r[S.DIRECTION]), str(r[S.TRANSPORT]), text(r.get(S.RELEASE)),
                       i(r[S.PACKETS]),
                       i(r[S.DELIVERED]), i(r[S.EMULATED_DROPS]), i(r[S.KERNEL_DROPS]), i(r[S.SEND_ERRORS]),
                       maybe(r[S.LATE]), f(r[S.LATE_AFTER_MS]), f(r[S.ERR_P50_MS]), f(r[S.ERR_P99_MS]),
                       f(r[S.ERR_MAX_MS]))
            for r in _records(df)]


def emulator_error(run: RunFolder) -> EmulatorError:
    """The run's ``link_timing`` table as an :class:`EmulatorError`; "not measured" for a run without it."""
    if not (run.path / TABLES_DIR / S.LINK_TIMING).is_dir():
        return EmulatorError()
    return EmulatorError(tuple(link_timings(run.table(S.LINK_TIMING))), True, "")


def _kpi_paths(run: RunFolder, downloads: list[dict[str, Any]]) -> dict[str, list[list[Crossing]]]:
    """KPI -> the paths its samples took (``KPI_PATHS``), from the plan's CAVs and the downloads' bytes."""
    cp = [[(f"{cav}.wifi", "down", "udp")] for cav in run.cavs]
    dl: list[list[Crossing]] = []
    for d in downloads:
        if not d.get(S.OK):
            continue  # its latency is no sample
        cav = d.get(S.CAV)
        used = [t for t, col in S.BYTES_PER_TRANSPORT.items() if (_num(d.get(col)) or 0) > 0] or ["mmwave"]
        for t in used:
            path = [(f"{cav}.{t}", "up", _DOWNLOAD_TRANSPORT[t]), (f"{cav}.{t}", "down", _DOWNLOAD_TRANSPORT[t])]
            if path not in dl:
                dl.append(path)
    return {"cp.latency_ms": cp, "cp.reliability": cp, "download.latency_ms": dl, "download.loaded_latency_ms": dl}


# ----------------------------------------------------------------------------- link logs


def link_packets(run_dir: Path, link: str, intervals: list[tuple[int, int]], direction: str = "down",
                 min_bytes: int = 0) -> pd.DataFrame:
    """The link's delivered packets that entered it in ``intervals`` (``ingress_ns``, ``egress_ns``,
    ``bytes``; ``min_bytes``: leave out smaller packets, e.g. zenoh's keep-alives), by ingress."""
    empty = pd.DataFrame({"ingress_ns": [], "egress_ns": [], "bytes": []})
    path = Path(run_dir) / "links" / f"{link}.parquet"
    if not path.exists():
        return empty
    try:
        log = read_packet_log(path)
    except Exception:  # noqa: BLE001 - a damaged log must not stop the summary
        return empty
    df = log if isinstance(log, pd.DataFrame) else pd.DataFrame(log)
    if not len(df):
        return empty
    d = df[(df["direction"] == direction) & (df["fate"] == "delivered")]
    # in range only: the capacity probe before the drive saturates the queue on purpose
    d = d[within(d["ingress_ns"].to_numpy(), intervals) & (d["bytes"].to_numpy() >= min_bytes)]
    return d[["ingress_ns", "egress_ns", "bytes"]].sort_values("ingress_ns", kind="stable")


def link_delays(run_dir: Path, link: str, intervals: list[tuple[int, int]], direction: str = "down",
                min_bytes: int = 0) -> np.ndarray:
    """Delays (ms) the link applied to its delivered packets that entered it in ``intervals``."""
    d = link_packets(run_dir, link, intervals, direction, min_bytes)
    return ((d["egress_ns"] - d["ingress_ns"]) / 1e6).to_numpy(dtype=float)


# ----------------------------------------------------------------------------- measure


def measure(run: RunFolder) -> RunMeasures:
    """Every KPI of the run folder ``run`` (it judges nothing: ``run.completeness()`` says whether the
    folder holds the whole run)."""
    rx_all, tx_all = run.table(S.CP_RX), run.table(S.CP_TX)
    cavs: dict[str, CavCp] = {}
    for cav_id, cav in run.cavs.items():
        rx, unmatched = _explained(rx_all[rx_all[S.CAV] == cav_id], tx_all, cav.rsu)
        intervals = run.cp_intervals(cav_id)
        sent = run.cp_sent_in_range(cav_id)
        got = set(rx[S.SEQ].tolist()) & sent
        rate = np.zeros(0)
        t = rx[S.RECV_NS].to_numpy(dtype=np.int64)
        nbytes = rx[S.BYTES].to_numpy(dtype=np.float64)
        if len(rx):
            w = ((t - t.min()) // 1_000_000_000).astype(int)
            rate = (pd.Series(nbytes).groupby(w).sum() * 8 / 1e6).to_numpy(dtype=float)
        tx = tx_all[(tx_all[S.NODE] == cav.rsu) & _sent(tx_all)] if len(tx_all) else tx_all
        offered = int(tx[S.BYTES][within(tx[S.SEND_NS].to_numpy(dtype=np.int64), intervals)].sum()) if len(tx) else 0
        cavs[cav_id] = CavCp(cav_id, cav.rsu, sum(b - a for a, b in intervals) / 1e9, len(sent), len(got),
                             rx[S.LATENCY_MS].to_numpy(dtype=float), rate,
                             link_delays(run.path, f"{cav_id}.wifi", intervals),
                             rate_windows_mbps=sliding_rates_mbps(t, nbytes, intervals),
                             received_bytes_in_range=int(nbytes[within(t, intervals)].sum()),
                             offered_bytes_in_range=offered, unmatched_rx=unmatched,
                             check_ms=(rx[S.CHECK_MS].dropna().to_numpy(dtype=float) if S.CHECK_MS in rx
                                       else np.zeros(0)))
    direct = run.table(S.CP_DIRECT)
    rejects = run.table(S.CP_REJECTS)
    ticks = run.table(S.WORLD_TICKS)
    world, misses = None, None
    if len(ticks):
        world = {"frames": len(ticks), "deadline_misses": int(ticks[S.DEADLINE_MISS].sum()),
                 "step_ms": stats(ticks[S.STEP_MS])}
        misses = float(ticks[S.DEADLINE_MISS].sum())
        if S.CONTROL_ON_TIME in ticks:  # a closed-loop CAV: steps whose control had not arrived
            late = _late_controls(ticks)
            world["control_deadline_misses"] = late
            hits = ticks[S.EGO_COLLISIONS].fillna("").astype(str) if S.EGO_COLLISIONS in ticks else []
            world["ego_collision_partners"] = sorted({h for row in hits for h in row.split(",") if h})
            misses += late
    cs = run.table(S.CAV_STATE)
    control = None
    if len(cs):
        control = {"steps": len(cs), "local_range_steps": int(_bools(cs[S.IN_LOCAL_RANGE]).sum()),
                   "local_mode_steps": int((cs[S.MODE] == "local").sum()),
                   "inference_ms": stats(cs[S.INFERENCE_MS]),
                   "cp_silent_steps_in_range": int((_bools(cs[S.IN_RANGE]) & ~_bools(cs[S.CP_FRESH])).sum())}
        control["cp_stream"] = _cp_stream(cs)
    dls = run.table(S.DOWNLOADS)
    downloads = _records(dls)
    return RunMeasures(
        cavs=cavs, direct_latency_ms=direct[S.LATENCY_MS].to_numpy(dtype=float),
        rejected={str(k): int(v) for k, v in rejects[S.REASON].value_counts().items()} if len(rejects) else {},
        capacity=_capacity(run.table(S.CAPACITY)), downloads=downloads, world=world,
        passes=[_pass(run, p, downloads) for p in _records(run.table(S.PASSES))], control=control,
        inference_ms=cs[S.INFERENCE_MS].dropna().to_numpy(dtype=float), deadline_misses=misses,
        world_frames=len(ticks), cp_traffic=_traffic(run, tx_all, cavs), emulator=emulator_error(run),
        kpi_paths=_kpi_paths(run, downloads))


def _explained(rx: pd.DataFrame, tx: pd.DataFrame, rsu: str) -> tuple[pd.DataFrame, int]:
    """The ``cp_rx`` rows a message ``rsu`` stamped explains (same seq and send stamp), and how many it does not."""
    if not len(rx):
        return rx, 0
    sent = tx[tx[S.NODE] == rsu] if len(tx) else tx
    if not len(sent):
        return rx.iloc[:0], len(rx)
    keys = set(zip(sent[S.SEQ].astype("int64").tolist(), sent[S.SEND_NS].astype("int64").tolist()))
    ok = np.array([(int(q), int(n)) in keys for q, n in zip(rx[S.SEQ].tolist(), rx[S.SEND_NS].tolist())], dtype=bool)
    return rx[ok], int((~ok).sum())


def _cp_stream(cs: pd.DataFrame) -> dict[str, Any]:
    """Steps in range per ``cp_state`` and the empty ones while the truth had objects in the RSU's range
    ({} for a run from before the column)."""
    if S.CP_STATE not in cs or cs[S.CP_STATE].isna().all():
        return {}
    inr = cs[_bools(cs[S.IN_RANGE])]
    states = inr[S.CP_STATE].fillna("none").astype(str)
    out: dict[str, Any] = {state: int((states == state).sum()) for state in ("fresh", "empty", "stale", "none")}
    truth = pd.to_numeric(inr[S.TRUTH_IN_CP_RANGE], errors="coerce") if S.TRUTH_IN_CP_RANGE in inr else None
    out["empty_with_truth"] = int(((states == "empty") & (truth > 0)).sum()) if truth is not None else None
    return out


def _traffic(run: RunFolder, tx: pd.DataFrame, cavs: dict[str, CavCp]) -> CpTraffic:
    """What the CP stream carried: the plan's mode, the mean size of the messages sent, and the rates
    offered and delivered in range (over all CAVs: bytes over the time in range)."""
    mode = run.plan.cp.mode if run.plan is not None else _legacy_cp_mode(run.path)
    sent = tx[_sent(tx)] if len(tx) else tx
    size = float(sent[S.BYTES].mean()) if len(sent) else None
    in_range_s = sum(c.in_range_s for c in cavs.values())
    offered = delivered = None
    if in_range_s > 0:
        offered = sum(c.offered_bytes_in_range for c in cavs.values()) * 8 / in_range_s / 1e6
        delivered = sum(c.received_bytes_in_range for c in cavs.values()) * 8 / in_range_s / 1e6
    encoding = run.plan.cp.encoding if run.plan is not None else "compact"
    return CpTraffic(mode, size, offered, delivered, encoding)


def _sent(tx: pd.DataFrame) -> pd.Series:
    """The cp_tx rows of frames sent: ``sent`` true, or no value (a table from before the column, when
    every row was a frame sent)."""
    return tx[S.SENT].astype(object).fillna(True).astype(bool)


def _legacy_cp_mode(run_dir: Path) -> str:
    """``cp.mode`` of a plan.json older than the typed plan ("" when it does not say)."""
    try:
        mode = json.loads((Path(run_dir) / "plan.json").read_text(encoding="utf-8"))["cp"]["mode"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return mode if mode in ("objects", "raw") else ""


def _bools(s: pd.Series) -> pd.Series:
    """A bool column, a missing value read as false."""
    return s.astype(object).fillna(False).astype(bool)


def _late_controls(ticks: pd.DataFrame) -> int:
    """World steps whose closed-loop control had not arrived: an explicit false (the rows of a world without
    a closed-loop CAV have no value and are not counted)."""
    on_time = ticks[S.CONTROL_ON_TIME]
    return int((on_time.notna() & ~_bools(on_time)).sum())


def _records(df: pd.DataFrame) -> list[dict[str, Any]]:
    """The rows as dicts (none for an empty frame)."""
    return df.to_dict(orient="records") if len(df) else []


def _capacity(cap: pd.DataFrame) -> dict[str, Any] | None:
    if not len(cap):
        return None
    t = cap[S.RECV_NS].to_numpy()
    span = (t.max() - t.min()) / 1e9
    w = ((t - t.min()) // 100_000_000).astype(int)
    per = pd.Series(cap[S.BYTES].to_numpy()).groupby(w).sum() * 8 / 0.1 / 1e6  # Mbps per 100 ms window
    full = per.iloc[:-1] if len(per) > 2 else per  # the last window is partial
    return {"mbps": float(cap[S.BYTES].sum() * 8 / span / 1e6) if span > 0 else None,
            "window_min_mbps": float(full.min()), "window_max_mbps": float(full.max()),
            "offered_mbps": float(cap[S.OFFERED_MBPS].iloc[0]), "messages": len(cap), "span_s": float(span)}


def _pass(run: RunFolder, p: dict[str, Any], downloads: list[dict[str, Any]]) -> PassMeasure:
    cav = p.get(S.CAV)
    enter, exit_ = _ns(p.get(S.ENTER_WALL_NS)), _ns(p.get(S.EXIT_WALL_NS))
    window = (enter, exit_) if enter is not None and exit_ is not None else None
    cs = run.table(S.CAV_STATE)
    cs = cs[cs[S.CAV] == cav]
    times = np.zeros(0)
    if len(cs) and window is not None:
        inp = cs[(cs[S.WALL_NS] >= window[0]) & (cs[S.WALL_NS] <= window[1])]
        times = np.concatenate([inp[S.INFERENCE_MS].to_numpy(float), inp[S.PLANNER_MS].to_numpy(float)])
        times = times[np.isfinite(times)]
    rsu = run.cavs[cav].rsu if cav in run.cavs else p.get(S.RSU)
    tx, rx = run.table(S.CP_TX), run.table(S.CP_RX)
    tx, rx = tx[tx[S.NODE] == rsu], rx[rx[S.CAV] == cav]
    sent_n, got_n, pdr, lat, rate = 0, 0, None, np.zeros(0), float("nan")
    if window is not None and len(tx):
        sent = set(tx[S.SEQ][(tx[S.SEND_NS] >= window[0]) & (tx[S.SEND_NS] <= window[1])].tolist())
        got = rx[rx[S.SEQ].isin(sent)]
        sent_n, got_n = len(sent), int(got[S.SEQ].nunique())
        pdr = (got_n / sent_n) if sent_n else None
        lat = got[S.LATENCY_MS].to_numpy(float)
        span_s = max((window[1] - window[0]) / 1e9, 1e-9)
        rate = float(got[S.BYTES].sum() * 8 / span_s / 1e6)
    mine = [d for d in downloads if d.get(S.CAV) == cav]
    return PassMeasure(p, window, times, sent_n, got_n, pdr, lat, rate, mine[0] if mine else {})
