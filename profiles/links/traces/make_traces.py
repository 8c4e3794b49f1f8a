#!/usr/bin/env python3
"""Regenerate the Mahimahi capacity traces of the shipped link profiles.

Run from anywhere: ``python3 profiles/links/traces/make_traces.py``. It rewrites
``wifi-5ghz.trace`` and ``mmwave-60ghz.trace`` beside this file. The output is a
pure function of the constants below (fixed seeds, numpy's PCG64), so a rerun
gives byte-identical files; ``tests/net/test_shipped_profiles.py`` checks that.

Format (Mahimahi): one integer millisecond timestamp per line, non-decreasing;
each line is one delivery opportunity for one MTU-sized IP packet; the trace
loops with period = the last timestamp; many lines may share a millisecond.

How a trace is made from a capacity process c(t) [Mbps], t = 1..P ms:
opportunities per ms a(t) = c(t) * 125 / MTU (125 = 1e6 bit/s / 8 bit / 1000 ms,
bytes per ms per Mbps); the running sum of a(t) is scaled so that the period
holds exactly N = round(target_mbps * P / (8 * MTU) * 1000) opportunities, and
an opportunity is written at ms t each time the running sum passes an integer.
The mean rate of the trace is therefore N * MTU * 8 / P, the target to within
one opportunity.

wifi-5ghz (MTU 1500, P = 20 s): 802.11ac/n rate adaptation seen as delivered
goodput. The MAC's rate control (Minstrel-HT style) re-selects the MCS about
every 100 ms; the goodput of each 100 ms interval is mean + s * d_k where d_k is
a stationary AR(1) sequence (lag-1 coefficient 0.9 per 100 ms, i.e. ~1 s
correlation time: fading and interference change as the CAV moves) with its
sample mean removed, so the trace mean is exactly 32.1 Mbps (the paper's mean
CP data rate). The scale s is then found by bisection so that the lowest 1 s
sliding window (circular, the trace loops) is exactly WIFI_MIN_1S_MBPS = 26.2
Mbps: about 1 % above the paper's measured minimum of 25.9 Mbps, so the
emulated link is as variable as the measured one and never worse. Inside an
interval the opportunities are spread evenly (A-MPDU batching at sub-ms scale
is below the trace's 1 ms resolution). P = 20 s covers one whole pass through
the 30 m V2I range (60 m at 20 km/h = 10.8 s) without the trace repeating.

mmwave-60ghz (MTU 7920 = the 802.11ad maximum MSDU, P = 5 s): 802.11ad
line-of-sight goodput with small MCS dithering (AR(1) at 10 ms steps,
coefficient 0.8, 3 % sd) plus body-blockage events: one per 2.5 s slot (two per
period), onset uniform inside its slot, duration uniform in 250-450 ms (human or
vehicle bodies crossing a 60 GHz beam shadow it by roughly 20-30 dB for
hundreds of ms). A blockage is modelled as: 3 ms with no capacity while the
beam is lost and re-trained towards a reflected path, the blocked-state
goodput C_lo (with the same 3 % dithering) for the rest of the event, and
another 3 ms gap when the link switches back to the line-of-sight beam. C_lo
is found by bisection so that the worst 100 ms window of the whole trace
(circular) delivers MMWAVE_MIN_100MS_MBPS = 750 Mbps, about 5 % above the
paper's minimum download rate of 711 Mbps; the line-of-sight level is then set
so that the period's mean is 1240 Mbps (the paper's mean download rate). The
3 ms gaps and the C_lo-above-711 choice are engineering assumptions: the
paper measured >= 711 Mbps over every download, so its blockages (if any)
never pushed a whole download below that.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

WIFI_SEED = 5_180  # channel 36 centre frequency, MHz: just a fixed number
WIFI_MTU_BYTES = 1500
WIFI_PERIOD_MS = 20_000
WIFI_MEAN_MBPS = 32.1
WIFI_MIN_1S_MBPS = 26.2
WIFI_INTERVAL_MS = 100
WIFI_AR1 = 0.9

MMWAVE_SEED = 60_480  # channel 2 centre frequency, MHz
MMWAVE_MTU_BYTES = 7920
MMWAVE_PERIOD_MS = 5_000
MMWAVE_MEAN_MBPS = 1240.0
MMWAVE_MIN_100MS_MBPS = 750.0
MMWAVE_DITHER_STEP_MS = 10
MMWAVE_DITHER_AR1 = 0.8
MMWAVE_DITHER_SD = 0.03
MMWAVE_BLOCKAGE_SLOT_MS = 2_500
MMWAVE_BLOCKAGE_MS = (250, 450)
MMWAVE_BEAM_GAP_MS = 3


def opportunities(rate_mbps: np.ndarray, mtu_bytes: int, mean_mbps: float) -> np.ndarray:
    """Per-ms capacity (Mbps, index 0 = ms 1) -> Mahimahi timestamps with the exact mean."""
    period_ms = len(rate_mbps)
    total = round(mean_mbps * 1e6 * period_ms / 1e3 / (8 * mtu_bytes))
    running = np.cumsum(rate_mbps * 125.0 / mtu_bytes)
    running *= total / running[-1]
    passed = np.floor(running + 1e-9).astype(np.int64)
    passed[-1] = total  # the period ends on an opportunity: the loop length is exact
    per_ms = np.diff(passed, prepend=0)
    return np.repeat(np.arange(1, period_ms + 1), per_ms)


def window_mbps(stamps: np.ndarray, period_ms: int, mtu_bytes: int, window_ms: int) -> np.ndarray:
    """Delivered rate of every circular window of ``window_ms`` ms (one per start ms)."""
    per_ms = np.bincount(stamps - 1, minlength=period_ms)[:period_ms]
    looped = np.concatenate([per_ms, per_ms[: window_ms - 1]])
    sums = np.convolve(looped, np.ones(window_ms, dtype=np.int64), mode="valid")
    return sums * mtu_bytes * 8 / (window_ms * 1e3)


def _ar1(rng: np.random.Generator, n: int, coefficient: float) -> np.ndarray:
    """Stationary AR(1) with unit variance."""
    out = np.empty(n)
    out[0] = rng.standard_normal()
    noise = rng.standard_normal(n) * np.sqrt(1.0 - coefficient**2)
    for i in range(1, n):
        out[i] = coefficient * out[i - 1] + noise[i]
    return out


def _bisect(f, lo: float, hi: float, target: float, increasing: bool, steps: int = 60) -> float:
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if (f(mid) < target) == increasing:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def wifi_trace() -> np.ndarray:
    rng = np.random.default_rng(WIFI_SEED)
    intervals = WIFI_PERIOD_MS // WIFI_INTERVAL_MS
    dev = _ar1(rng, intervals, WIFI_AR1)
    dev -= dev.mean()  # the trace mean stays exactly WIFI_MEAN_MBPS whatever the scale

    def build(scale: float) -> np.ndarray:
        levels = WIFI_MEAN_MBPS + scale * dev
        return opportunities(np.repeat(levels, WIFI_INTERVAL_MS), WIFI_MTU_BYTES, WIFI_MEAN_MBPS)

    def lowest(scale: float) -> float:
        return float(window_mbps(build(scale), WIFI_PERIOD_MS, WIFI_MTU_BYTES, 1000).min())

    # a wider spread lowers the worst window: bisect the scale (Mbps per unit deviation)
    scale = _bisect(lowest, 0.0, 10.0, WIFI_MIN_1S_MBPS, increasing=False)
    stamps = build(scale)
    worst = window_mbps(stamps, WIFI_PERIOD_MS, WIFI_MTU_BYTES, 1000).min()
    assert worst >= 25.9, worst
    return stamps


def _mmwave_shape(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(dither factor per ms, blocked mask, beam-gap mask) for one period."""
    n = MMWAVE_PERIOD_MS
    steps = n // MMWAVE_DITHER_STEP_MS
    dither = 1.0 + MMWAVE_DITHER_SD * np.repeat(_ar1(rng, steps, MMWAVE_DITHER_AR1), MMWAVE_DITHER_STEP_MS)
    blocked = np.zeros(n, dtype=bool)
    gap = np.zeros(n, dtype=bool)
    lo_ms, hi_ms = MMWAVE_BLOCKAGE_MS
    for slot_start in range(0, n, MMWAVE_BLOCKAGE_SLOT_MS):
        duration = int(rng.integers(lo_ms, hi_ms + 1))
        onset = slot_start + int(rng.integers(0, MMWAVE_BLOCKAGE_SLOT_MS - duration))
        blocked[onset : onset + duration] = True
        gap[onset : onset + MMWAVE_BEAM_GAP_MS] = True
        gap[onset + duration - MMWAVE_BEAM_GAP_MS : onset + duration] = True
    return dither, blocked, gap


def mmwave_trace() -> np.ndarray:
    rng = np.random.default_rng(MMWAVE_SEED)
    dither, blocked, gap = _mmwave_shape(rng)
    clear = ~blocked

    def build(c_lo: float) -> np.ndarray:
        # line-of-sight level that keeps the period mean at MMWAVE_MEAN_MBPS
        blocked_mbit = c_lo * dither[blocked & ~gap].sum()
        c_hi = (MMWAVE_MEAN_MBPS * MMWAVE_PERIOD_MS - blocked_mbit) / dither[clear].sum()
        rate = np.where(clear, c_hi, c_lo) * dither
        rate[gap] = 0.0
        return opportunities(rate, MMWAVE_MTU_BYTES, MMWAVE_MEAN_MBPS)

    def lowest(c_lo: float) -> float:
        return float(window_mbps(build(c_lo), MMWAVE_PERIOD_MS, MMWAVE_MTU_BYTES, 100).min())

    c_lo = _bisect(lowest, 100.0, MMWAVE_MEAN_MBPS, MMWAVE_MIN_100MS_MBPS, increasing=True)
    stamps = build(c_lo)
    worst = window_mbps(stamps, MMWAVE_PERIOD_MS, MMWAVE_MTU_BYTES, 100).min()
    assert worst >= 711.0, worst
    return stamps


def render(stamps: np.ndarray) -> str:
    return "".join(f"{int(t)}\n" for t in stamps)


#: trace file name -> builder; the profiles name these files in `rate.trace`.
TRACES = {"wifi-5ghz.trace": wifi_trace, "mmwave-60ghz.trace": mmwave_trace}


def main() -> None:
    for name, build in TRACES.items():
        text = render(build())
        (HERE / name).write_text(text)
        print(f"{name}: {text.count(chr(10))} opportunities, {len(text)} bytes")


if __name__ == "__main__":
    main()
