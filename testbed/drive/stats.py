"""Statistics of the HiL matrix: censored travel times, the hierarchical bootstrap, power.

Why these and not plain means over completed pairs (issue 18, "Statistics"):

- **Travel time is censored.** A pass that times out did not take 60 s; it took *at least*
  60 s. Comparing means over the pairs where both agents completed throws away exactly the
  passes where one agent is stuck, and the comparison then rests on a handful of pairs.
  Here every pass counts: a completed pass is an event at its travel time, a pass that did
  not complete (timed out, left the route) is censored at the pass cap (it did not complete
  within the cap; censoring it at its own exit time would pretend it could still have
  completed later). The Kaplan-Meier estimate gives the median travel time with a 95 %
  interval (Greenwood's variance, log-log transform, the median's interval read off the
  pointwise band as Brookmeyer and Crowley do), and the log-rank test compares two agents,
  stratified by density when the densities are pooled.
- **Seeds are the unit an agent is sampled by.** Ten training seeds of one recipe are ten
  draws of "the agent"; the runs of one seed are draws of the traffic. A bootstrap that
  pools every (seed, run) pair as independent pretends the seed-to-seed spread does not
  exist. ``hierarchical_bootstrap`` resamples seeds, then runs within each drawn seed (each
  run paired with the conventional planner's run at the same start). With one seed it is
  the paired bootstrap over runs (``paired_bootstrap``), draw for draw.
- **Power.** ``runs_for_power`` says how many runs per cell detect a given change of the
  mean paired difference at a given power, from the measured variance (see its docstring
  for the formula), so a null result can be told from an under-powered one.

All of it is numpy / scipy (``scipy.stats.norm`` quantiles); no survival library: the
estimators are short, and ``tests/drive/test_stats.py`` checks them against a hand-computed
case and against ``scipy.stats.logrank`` / ``scipy.stats.ecdf``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2, norm

__all__ = ["KaplanMeier", "kaplan_meier", "LogRank", "logrank", "paired_bootstrap", "hierarchical_bootstrap",
           "Power", "runs_for_power", "Z_95"]

Z_95 = float(norm.ppf(0.975))


@dataclass(frozen=True)
class KaplanMeier:
    """The Kaplan-Meier survival curve of a time-to-completion sample and its median."""

    #: distinct event (completion) times, ascending
    times: np.ndarray
    #: S(t) just after each event time: the share not completed yet
    survival: np.ndarray
    #: pointwise 95 % band of S(t) (log-log transform)
    lower: np.ndarray
    upper: np.ndarray
    #: the median: the first event time with S(t) <= 0.5 (inf: more than half never completed)
    median: float
    #: its 95 % interval: first time the band's lower / upper edge is <= 0.5 (inf: never)
    median_lo: float
    median_hi: float
    n: int
    events: int


def kaplan_meier(times: Sequence[float], events: Sequence[bool], z: float = Z_95) -> KaplanMeier:
    """Kaplan-Meier estimate of ``times`` (``events`` True: completed there; False: censored there).

    S(t) = prod over event times t_i <= t of (1 - d_i / n_i), with n_i at risk just before t_i
    (a time censored at t_i is still at risk at t_i). Greenwood: Var log S = sum d / (n (n - d));
    the band is S^exp(+-z se / log S) (log-log), inside [0, 1]."""
    t = np.asarray(times, dtype=float)
    e = np.asarray(events, dtype=bool)
    if t.shape != e.shape or t.ndim != 1:
        raise ValueError("kaplan_meier: times and events must be 1-d and of one length")
    if not np.isfinite(t).all():
        raise ValueError("kaplan_meier: times must be finite (censor a pass at the cap instead)")
    ut = np.unique(t[e])
    s, lo, hi = [], [], []
    surv, gw = 1.0, 0.0
    for ti in ut:
        n_risk = int(np.sum(t >= ti))
        d = int(np.sum((t == ti) & e))
        surv *= 1.0 - d / n_risk
        gw = gw + d / (n_risk * (n_risk - d)) if n_risk > d else math.inf
        s.append(surv)
        if surv <= 0.0 or not math.isfinite(gw):
            lo.append(0.0)
            hi.append(0.0 if surv <= 0.0 else 1.0)
        else:
            se = math.sqrt(gw) / abs(math.log(surv))
            lo.append(surv ** math.exp(z * se))
            hi.append(surv ** math.exp(-z * se))
    s_a, lo_a, hi_a = np.array(s), np.array(lo), np.array(hi)

    def first_below(curve: np.ndarray) -> float:
        i = np.nonzero(curve <= 0.5 + 1e-12)[0]
        return float(ut[i[0]]) if len(i) else math.inf

    return KaplanMeier(times=ut, survival=s_a, lower=lo_a, upper=hi_a, median=first_below(s_a),
                       median_lo=first_below(lo_a), median_hi=first_below(hi_a), n=int(len(t)), events=int(e.sum()))


@dataclass(frozen=True)
class LogRank:
    """The log-rank test of group A against group B (events: completions)."""

    #: chi-square statistic, 1 degree of freedom: (O_A - E_A)^2 / V, summed over strata before squaring
    chi2: float
    #: (O_A - E_A) / sqrt(V): > 0 when A completes sooner than B would have it (A is faster)
    z: float
    pvalue: float
    observed_a: float
    expected_a: float
    variance: float


def logrank(times_a: Sequence[float], events_a: Sequence[bool], times_b: Sequence[float], events_b: Sequence[bool],
            strata_a: Sequence | None = None, strata_b: Sequence | None = None) -> LogRank:
    """Two-sample log-rank test, stratified when strata are given (O - E and V summed over strata).

    At each distinct event time t of a stratum with n = n_A + n_B at risk and d = d_A + d_B
    events: E_A = d n_A / n and V = d (n_A / n) (n_B / n) (n - d) / (n - 1). A p-value of nan
    means no event at all."""
    ta, ea = np.asarray(times_a, float), np.asarray(events_a, bool)
    tb, eb = np.asarray(times_b, float), np.asarray(events_b, bool)
    sa = np.zeros(len(ta), dtype=object) if strata_a is None else np.asarray(strata_a, dtype=object)
    sb = np.zeros(len(tb), dtype=object) if strata_b is None else np.asarray(strata_b, dtype=object)
    o = e = v = 0.0
    for stratum in set(sa.tolist()) | set(sb.tolist()):
        xa, da = ta[sa == stratum], ea[sa == stratum]
        xb, db = tb[sb == stratum], eb[sb == stratum]
        for t in np.unique(np.concatenate([xa[da], xb[db]])):
            na, nb = float(np.sum(xa >= t)), float(np.sum(xb >= t))
            dA, dB = float(np.sum((xa == t) & da)), float(np.sum((xb == t) & db))
            n, d = na + nb, dA + dB
            o += dA
            e += d * na / n
            if n > 1:
                v += d * (na / n) * (nb / n) * (n - d) / (n - 1)
    if v <= 0:
        return LogRank(math.nan, math.nan, math.nan, o, e, v)
    z = (o - e) / math.sqrt(v)
    stat = z * z
    return LogRank(float(stat), float(z), float(chi2.sf(stat, 1)), o, e, v)


def _change(lm: np.ndarray, cm: np.ndarray, stat: str) -> np.ndarray:
    if stat == "pct":
        with np.errstate(divide="ignore", invalid="ignore"):
            return 100.0 * (lm - cm) / np.abs(cm)
    return lm - cm


def paired_bootstrap(local: np.ndarray, conv: np.ndarray, rng: np.random.Generator, n_boot: int = 10_000,
                     stat: str = "pct") -> tuple[float, float, float, int]:
    """(estimate, 2.5 %, 97.5 %, pairs): the change of the mean over pairs, percentile bootstrap over pairs.

    ``stat`` "pct": 100 (mean local - mean conv) / |mean conv|; "diff": mean local - mean conv.
    Pairs with a nan on either side are dropped. The flat form, for one seed."""
    local, conv = np.asarray(local, float), np.asarray(conv, float)
    ok = np.isfinite(local) & np.isfinite(conv)
    local, conv = local[ok], conv[ok]
    if len(local) < 2 or (stat == "pct" and conv.mean() == 0):
        return math.nan, math.nan, math.nan, int(len(local))
    est = float(_change(np.array(local.mean()), np.array(conv.mean()), stat))
    idx = rng.integers(0, len(local), size=(n_boot, len(local)))
    boot = _change(local[idx].mean(axis=1), conv[idx].mean(axis=1), stat)
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    return est, float(lo), float(hi), int(len(local))


def hierarchical_bootstrap(local: Sequence[np.ndarray], conv: Sequence[np.ndarray], rng: np.random.Generator,
                           n_boot: int = 10_000, stat: str = "pct") -> tuple[float, float, float, int, int]:
    """(estimate, 2.5 %, 97.5 %, pairs, seeds): resample seeds, then pairs within each drawn seed.

    ``local[j]`` and ``conv[j]`` are seed j's paired values (run k of seed j against the
    conventional planner's run at the same start; nan pairs dropped). Each bootstrap draw picks
    S seeds with replacement, then, for each, n_j of its pairs with replacement, and computes
    the change of the mean over all the pairs drawn (the estimate: over all pairs, each seed
    weighted by its pairs). With one seed the seed level is fixed and the draws are
    ``paired_bootstrap``'s, one for one."""
    seeds = []
    for lv, cv in zip(local, conv, strict=True):
        lv, cv = np.asarray(lv, float), np.asarray(cv, float)
        ok = np.isfinite(lv) & np.isfinite(cv)
        if ok.any():
            seeds.append((lv[ok], cv[ok]))
    n_pairs = sum(len(lv) for lv, _ in seeds)
    S = len(seeds)
    if S == 0:
        return math.nan, math.nan, math.nan, 0, 0
    if S == 1:
        est, lo, hi, n = paired_bootstrap(seeds[0][0], seeds[0][1], rng, n_boot, stat)
        return est, lo, hi, n, 1
    est, lo, hi = _hierarchical_draws(seeds, rng, n_boot, stat)
    return est, lo, hi, n_pairs, S


def _hierarchical_draws(seeds: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator, n_boot: int,
                        stat: str) -> tuple[float, float, float]:
    """The two-level draws of ``hierarchical_bootstrap`` (any number of seeds, one included)."""
    S = len(seeds)
    all_l = np.concatenate([lv for lv, _ in seeds])
    all_c = np.concatenate([cv for _, cv in seeds])
    if len(all_l) < 2 or (stat == "pct" and all_c.mean() == 0):
        return math.nan, math.nan, math.nan
    est = float(_change(np.array(all_l.mean()), np.array(all_c.mean()), stat))
    ns = np.array([len(lv) for lv, _ in seeds])
    nmax = int(ns.max())
    L = np.full((S, nmax), np.nan)
    C = np.full((S, nmax), np.nan)
    for j, (lv, cv) in enumerate(seeds):
        L[j, :len(lv)], C[j, :len(cv)] = lv, cv
    sel = rng.integers(0, S, size=(n_boot, S))                       # the seeds drawn
    n_sel = ns[sel]                                                 # (B, S) pairs of each drawn seed
    u = rng.random((n_boot, S, nmax))
    within = np.minimum((u * n_sel[..., None]).astype(int), n_sel[..., None] - 1)
    used = np.arange(nmax)[None, None, :] < n_sel[..., None]         # draw n_j pairs of seed j
    lvals = np.where(used, L[sel[..., None], within], 0.0)
    cvals = np.where(used, C[sel[..., None], within], 0.0)
    count = used.sum(axis=(1, 2))
    boot = _change(lvals.sum(axis=(1, 2)) / count, cvals.sum(axis=(1, 2)) / count, stat)
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    return est, float(lo), float(hi)


@dataclass(frozen=True)
class Power:
    """Runs per cell for a two-sided test of the mean paired difference (see ``runs_for_power``)."""

    #: the change to detect, in the difference's units
    delta: float
    #: within-seed and between-seed standard deviations of the paired differences
    sd_within: float
    sd_between: float
    seeds: int
    #: runs per seed needed (inf: more seeds needed, the seed-to-seed spread alone is too wide; nan: no data)
    runs: float
    alpha: float
    power: float
    formula: str


POWER_FORMULA = ("n = sd_w^2 / (S * (V* - sd_b^2 / S)), V* = (delta / (z_{1-alpha/2} + z_{power}))^2; "
                 "one seed: n = ((z_{1-alpha/2} + z_{power}) * sd / delta)^2")


def runs_for_power(diffs_by_seed: Sequence[np.ndarray], delta: float, alpha: float = 0.05,
                   power: float = 0.80) -> Power:
    """How many runs per seed detect a mean paired difference of ``delta`` (two-sided ``alpha``, ``power``).

    Normal approximation: the mean over S seeds of n runs each has variance
    sd_b^2 / S + sd_w^2 / (S n) (between-seed and within-seed variances, one-way random-effects
    ANOVA by moments; with one seed sd_b = 0 and sd_w is the plain sd of the differences). The
    test detects delta with probability ``power`` when that variance is at most
    V* = (delta / (z_{1-alpha/2} + z_{power}))^2, so n = sd_w^2 / (S (V* - sd_b^2 / S)), and with
    one seed the textbook n = ((z_{1-alpha/2} + z_{power}) sd / delta)^2. Rounded up."""
    groups = [np.asarray(d, float)[np.isfinite(np.asarray(d, float))] for d in diffs_by_seed]
    groups = [g for g in groups if len(g)]
    S = len(groups)
    zsum = float(norm.ppf(1 - alpha / 2) + norm.ppf(power))
    nan = Power(delta, math.nan, math.nan, S, math.nan, alpha, power, POWER_FORMULA)
    if S == 0 or not delta or sum(len(g) for g in groups) < 2:
        return nan
    if S == 1:
        sw2, sb2 = float(np.var(groups[0], ddof=1)), 0.0
    else:
        k = np.array([len(g) for g in groups], float)
        means = np.array([g.mean() for g in groups])
        grand = np.concatenate(groups).mean()
        dfw = float(k.sum() - S)
        msw = float(sum(((g - g.mean()) ** 2).sum() for g in groups) / dfw) if dfw > 0 else 0.0
        msb = float((k * (means - grand) ** 2).sum() / (S - 1))
        n0 = float((k.sum() - (k ** 2).sum() / k.sum()) / (S - 1))
        sw2, sb2 = msw, max(0.0, (msb - msw) / n0)
    v_star = (abs(delta) / zsum) ** 2
    room = v_star - sb2 / S
    runs = math.inf if room <= 0 else float(math.ceil(max(sw2 / (S * room), 1.0)))
    return Power(abs(delta), math.sqrt(sw2), math.sqrt(sb2), S, runs, alpha, power, POWER_FORMULA)
