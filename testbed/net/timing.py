"""The emulator's own timing error, per link, direction and transport, from its packet log.

The link model decides each packet's egress time exactly; the relay then has to
send it at that time, on a host that also runs everything else of the run.
Every delivered row of the packet log carries both: ``scheduled_ns`` (what the
model decided) and ``egress_ns`` (the relay's clock right before the send). Their
difference is the emulator's error, and every latency a run measures through an
emulated link sits on top of it. This module sums it up, together with the
faults that are the emulator's rather than the link's (kernel drops, failed
sends), into the rows of the run table ``link_timing`` (testbed/runs/schema.py,
docs/links.md "The emulator's own error"), which the links process writes at
the end of a run and ``ldt link run`` prints at exit.

Fates the link model decides (lost, queue_drop, outage, mtu_drop) are the
emulated link's behaviour and are counted as ``emulated_drops``; kernel drops
(a relay socket's buffer overflowed because the relay did not read in time)
and send errors are counted apart, so that a starved relay never passes for a
lossy link.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from testbed.net.packet_log import DIRECTIONS, FATES

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["COLUMNS", "EMULATED_DROP_FATES", "LATE_AFTER_NS", "RELEASE_PATHS", "TRANSPORTS", "timing_rows"]

#: A delivered packet sent more than this after its scheduled egress is *late*.
#: 0.3 ms is the floor of issue 23's target for the emulator's |error| p99
#: (max(0.3 ms, 1.5 x the direct path's p99)): a packet later than that is
#: outside what the emulator promises even on a quiet host, so it is counted
#: rather than left to hide in a percentile. One place for the default: the link
#: runtime and ``ldt link run`` take it from here.
LATE_AFTER_NS = 300_000

#: Fates decided by the link model: the emulated link's own drops, not faults of the emulator.
EMULATED_DROP_FATES = ("lost", "queue_drop", "outage", "mtu_drop")
#: Transports, from the first word of a flow label ("udp 127.0.0.1:4000>127.0.0.1:7447"). ``ip`` is
#: every other IP packet, which only the link shell carries: its labels "icmp A>B", "ipN A>B" (another
#: IP protocol, N its number) and "ip other" (not IPv4) all count as ``ip``.
TRANSPORTS = ("udp", "tcp", "ip")
#: Keys of every row timing_rows returns, in table order.
COLUMNS = ("link", "direction", "transport", "release", "packets", "delivered", "emulated_drops", "kernel_drops",
           "send_errors", "late", "late_after_ms", "err_p50_ms", "err_p99_ms", "err_max_ms")
#: Which path read and sent a transport's packets (``Reactor.timing_info()["release_path"]``, the
#: ``release`` column): reactor timers, the compiled release thread, that thread for TCP records
#: read by the reactor, or the compiled TCP reader with it. The same error figure means different
#: things on different paths, so a row names its own.
RELEASE_PATHS = ("python", "compiled", "compiled-tcp", "compiled-reader")


def _kernel_drops(by_direction: Mapping[str, int] | Sequence[int] | None) -> dict[str, int]:
    """Kernel drops per direction name, from a {name: n} mapping or a sequence indexed by direction code."""
    if by_direction is None:
        return {d: 0 for d in DIRECTIONS}
    if isinstance(by_direction, Mapping):
        unknown = set(by_direction) - set(DIRECTIONS)
        if unknown:
            raise ValueError(f"kernel drops: unknown direction(s) {sorted(unknown)}; allowed: {', '.join(DIRECTIONS)}")
        return {d: int(by_direction.get(d, 0)) for d in DIRECTIONS}
    if len(by_direction) != len(DIRECTIONS):
        raise ValueError(f"kernel drops: {len(by_direction)} values, one per direction expected ({DIRECTIONS})")
    return {d: int(n) for d, n in zip(DIRECTIONS, by_direction)}


def _codes(series: pd.Series, categories: Sequence[str], name: str) -> np.ndarray:
    """Each row's index into ``categories`` (int8), from a categorical column (as read) or plain strings."""
    import pandas as pd

    if isinstance(series.dtype, pd.CategoricalDtype) and list(series.cat.categories) == list(categories):
        return series.cat.codes.to_numpy(dtype=np.int8)
    values = series.astype("category")
    unknown = set(map(str, values.cat.categories)) - set(categories)
    if unknown:
        raise ValueError(f"packet log: unknown {name} values {sorted(unknown)}; allowed: {', '.join(categories)}")
    return pd.Categorical(values.astype(str), categories=list(categories)).codes.astype(np.int8)


def _transport_of(word: str) -> str | None:
    """The transport of a flow label's first word: udp, tcp, ip (icmp, ipN, ip), None if it is none of them."""
    if word in ("udp", "tcp"):
        return word
    if word in ("icmp", "ip") or (word.startswith("ip") and word[2:].isdigit()):
        return "ip"
    return None


def _transport_codes(flows: pd.Series) -> np.ndarray:
    """Each row's index into TRANSPORTS, from the first word of its flow label."""
    labels = flows.astype("category")
    words = [str(c).split(" ", 1)[0] for c in labels.cat.categories]
    transports = [_transport_of(w) for w in words]
    unknown = {w for w, t in zip(words, transports) if t is None}
    if unknown:
        raise ValueError(f"packet log: flow labels of unknown transport {sorted(unknown)}; "
                         f"allowed: udp, tcp, and the link shell's icmp, ipN and ip")
    lookup = np.array([TRANSPORTS.index(t) for t in transports] or [0], dtype=np.int8)
    return lookup[labels.cat.codes.to_numpy()]


def _stamps(series: pd.Series) -> np.ndarray:
    """int64 values of a nullable ns column, -1 where missing (NA or negative)."""
    values = series.to_numpy(dtype=np.int64, na_value=-1)
    return np.where(values < 0, -1, values)


def timing_rows(log: pd.DataFrame, kernel_drops_by_direction: Mapping[str, int] | Sequence[int] | None = None,
                late_after_ns: int = LATE_AFTER_NS, *, link: str = "", model_retransmits: bool = True,
                kernel_drops_transport: str = "udp",
                release_paths: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """Rows of ``link_timing`` for one link: one per (direction, transport) that carried traffic.

    ``log`` is a packet-log frame (``read_packet_log``); ``kernel_drops_by_direction``
    the relay's kernel drops, ``{"down": n, "up": m}`` (``Counters.as_dict()``'s
    ``kernel_drops_by_direction``) or ``[down, up]``: datagrams that never reached
    the log, so they come from the counters and go to the ``udp`` row (TCP has
    none: the kernel's TCP never drops what it acknowledged). A direction with
    kernel drops has a row even if nothing else of it was logged.

    Where the packets are real (the link shell), pass ``model_retransmits=False``: a lost TCP
    segment is then a packet that entered and was lost (the sender's kernel resends it as a new
    one), not a transmission the socket relay's model repeated. ``kernel_drops_transport`` names
    the row that gets the kernel drops: the shell's TUN queues drop IP packets of any protocol,
    before anything reads their header, so it passes ``"ip"``. ``release_paths``: the path that read
    and sent each transport's packets, ``{"udp": "compiled", "tcp": "python"}``
    (``Reactor.timing_info()["release_path"]``), the ``release`` column; None where the writer does
    not say (the link shell has no such paths).

    Per row: ``packets`` entered the link (originals: a duplicate the link made
    is not one more packet in; a TCP segment counts once, its lost
    transmissions, which the model retransmits, are ``emulated_drops``);
    ``delivered`` rows sent on (duplicates included); ``err_*_ms`` of
    ``egress_ns - scheduled_ns`` over delivered rows, NaN when there is none;
    ``late`` delivered rows with an error over ``late_after_ns``. A log written
    before ``scheduled_ns`` existed has no error to give: ``err_*`` NaN and
    ``late`` None.
    """
    if isinstance(late_after_ns, bool) or not isinstance(late_after_ns, (int, np.integer)) or late_after_ns < 0:
        raise ValueError(f"late_after_ns must be a non-negative integer of nanoseconds, got {late_after_ns!r}")
    if kernel_drops_transport not in TRANSPORTS:
        raise ValueError(f"kernel_drops_transport must be one of {', '.join(TRANSPORTS)}, "
                         f"got {kernel_drops_transport!r}")
    drops = _kernel_drops(kernel_drops_by_direction)
    paths = dict(release_paths or {})
    bad = {t: p for t, p in paths.items() if t not in TRANSPORTS or p not in RELEASE_PATHS}
    if bad:
        raise ValueError(f"release_paths {bad}: transports {', '.join(TRANSPORTS)}, "
                         f"paths {', '.join(RELEASE_PATHS)}")
    n = len(log)
    if n:
        direction = _codes(log["direction"], DIRECTIONS, "direction")
        fate = _codes(log["fate"], FATES, "fate")
        transport = _transport_codes(log["flow"])
        copy = log["copy"].to_numpy()
        egress = _stamps(log["egress_ns"])
        scheduled = _stamps(log["scheduled_ns"]) if "scheduled_ns" in log else np.full(n, -1, np.int64)
    else:
        direction = fate = transport = copy = np.zeros(0, np.int8)
        egress = scheduled = np.zeros(0, np.int64)
    delivered_all = (fate == FATES.index("delivered")) & (egress >= 0)
    emulated_all = np.isin(fate, [FATES.index(f) for f in EMULATED_DROP_FATES])
    error_all = fate == FATES.index("error")
    lost_all = fate == FATES.index("lost")
    group = direction.astype(np.int16) * len(TRANSPORTS) + transport

    rows = []
    for di, d in enumerate(DIRECTIONS):
        for ti, t in enumerate(TRANSPORTS):
            sel = group == di * len(TRANSPORTS) + ti
            kernel = drops[d] if t == kernel_drops_transport else 0
            if not sel.any() and not kernel:
                continue
            # a TCP "lost" row is one lost transmission of a segment the model retransmitted
            entered = sel & (copy == 0)
            if t == "tcp" and model_retransmits:
                entered &= ~lost_all
            delivered = sel & delivered_all
            rows.append({
                "link": link, "direction": d, "transport": t, "release": paths.get(t),
                "packets": int(entered.sum()),
                "delivered": int(delivered.sum()),
                "emulated_drops": int((sel & emulated_all).sum()),
                "kernel_drops": kernel,
                "send_errors": int((sel & error_all).sum()),
                **_error_stats(egress[delivered], scheduled[delivered], late_after_ns),
            })
    return rows


def _error_stats(egress: np.ndarray, scheduled: np.ndarray, late_after_ns: int) -> dict[str, Any]:
    """late, late_after_ms and err_p50/p99/max_ms of delivered rows' ``egress - scheduled`` (-1: unknown)."""
    out: dict[str, Any] = {"late": None, "late_after_ms": late_after_ns / 1e6,
                           "err_p50_ms": math.nan, "err_p99_ms": math.nan, "err_max_ms": math.nan}
    known = scheduled >= 0
    if len(egress) and not known.any():  # delivered, but the log does not say when they were due
        return out
    err_ns = egress[known] - scheduled[known]
    out["late"] = int((err_ns > late_after_ns).sum())
    if len(err_ns):
        p50, p99 = np.percentile(err_ns, [50, 99])
        out.update(err_p50_ms=float(p50) / 1e6, err_p99_ms=float(p99) / 1e6, err_max_ms=float(err_ns.max()) / 1e6)
    return out
