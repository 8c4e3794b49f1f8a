"""The matrix's statistics: censored travel times by hand, the hierarchical bootstrap, the power formula."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import CensoredData, binom, ecdf, norm
from scipy.stats import logrank as scipy_logrank

from testbed.drive.stats import (
    _hierarchical_draws,
    hierarchical_bootstrap,
    kaplan_meier,
    logrank,
    paired_bootstrap,
    runs_for_power,
)

# A hand-worked case (times in s; "+" = censored: the pass did not complete):
#   local A: 2, 3, 4+, 6        conventional B: 3, 5, 7+, 8
A_T, A_E = [2.0, 3.0, 4.0, 6.0], [True, True, False, True]
B_T, B_E = [3.0, 5.0, 7.0, 8.0], [True, True, False, True]


def test_kaplan_meier_median_and_band_by_hand():
    """A's Kaplan-Meier curve, by hand:
        t = 2: 4 at risk, 1 completes: S = 3/4;  Greenwood sum 1/(4*3) = 1/12
        t = 3: 3 at risk, 1 completes: S = 3/4 * 2/3 = 1/2;  sum 1/12 + 1/(3*2) = 1/4
        (4+ leaves the risk set without an event)
        t = 6: 1 at risk, 1 completes: S = 0
    Median: the first t with S <= 1/2: 3 s. Log-log band at t = 3: se = sqrt(1/4) / |ln 1/2| = 0.72135,
    S^exp(+-1.95996 * 0.72135) = 0.5^4.1118 = 0.057847 and 0.5^0.24320 = 0.844861; at t = 2:
    se = sqrt(1/12) / |ln 3/4| = 1.003466, 0.75^7.1410 = 0.127947, 0.75^0.140036 = 0.960549.
    The median's interval: the lower edge is <= 1/2 from t = 2 on, the upper edge from t = 6."""
    km = kaplan_meier(A_T, A_E)
    assert list(km.times) == [2.0, 3.0, 6.0] and km.survival == pytest.approx([0.75, 0.5, 0.0])
    assert km.lower[:2] == pytest.approx([0.127947, 0.057847], abs=1e-6)
    assert km.upper[:2] == pytest.approx([0.960549, 0.844861], abs=1e-6)
    assert (km.median, km.median_lo, km.median_hi, km.n, km.events) == (3.0, 2.0, 6.0, 4, 3)
    # scipy's estimator agrees on the curve and on the log-log band where it is defined
    res = ecdf(CensoredData(uncensored=[2, 3, 6], right=[4]))
    assert res.sf.evaluate(np.array([2.0, 3.0, 6.0])) == pytest.approx(km.survival)
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        band = res.sf.confidence_interval(method="log-log")
    assert band.low.evaluate(np.array([2.0, 3.0])) == pytest.approx(km.lower[:2])
    # more than half never complete: the median is infinite, not the cap
    assert math.isinf(kaplan_meier([60.0, 60.0, 5.0], [False, False, True]).median)
    with pytest.raises(ValueError, match="finite"):
        kaplan_meier([math.inf], [False])


def test_logrank_statistic_by_hand():
    """A against B, at each completion time t of either (n_A, n_B at risk; d_A, d of them complete):
        t=2: 4, 4; d_A=1, d=1: E_A = 1*4/8 = 0.5;      V = 1 * 4/8 * 4/8 * 7/7 = 0.25
        t=3: 3, 4; d_A=1, d=2: E_A = 2*3/7 = 0.857143; V = 2 * 3/7 * 4/7 * 5/6 = 0.408163
        t=5: 1, 3; d_A=0, d=1: E_A = 1/4 = 0.25;       V = 1 * 1/4 * 3/4 * 3/3 = 0.1875
        t=6: 1, 2; d_A=1, d=1: E_A = 1/3;              V = 1/3 * 2/3 = 0.222222
        t=8: 0, 1: E_A = 0, V = 0
    O_A = 3, E_A = 1.940476, V = 1.067885: chi2 = (1.059524)^2 / 1.067885 = 1.05123, z = +1.02529
    (A completes sooner than B would have it), p = P(chi2_1 > 1.05123) = 0.30522."""
    r = logrank(A_T, A_E, B_T, B_E)
    assert (r.observed_a, r.expected_a, r.variance) == pytest.approx((3.0, 1.940476, 1.067885), abs=1e-6)
    assert (r.chi2, r.z, r.pvalue) == pytest.approx((1.05123, 1.02529, 0.30522), abs=1e-5)
    ref = scipy_logrank(CensoredData(uncensored=[2, 3, 6], right=[4]), CensoredData(uncensored=[3, 5, 8], right=[7]))
    assert abs(ref.statistic) == pytest.approx(r.z) and ref.pvalue == pytest.approx(r.pvalue)
    assert logrank(B_T, B_E, A_T, A_E).z == pytest.approx(-r.z)  # the sign says which group is faster


def test_stratified_logrank_sums_the_strata():
    """Pooled over densities, the test compares within a density: a slow density where B is over-represented
    must not make A look faster. Stratified: O - E and V are the strata's sums."""
    lo = logrank(A_T, A_E, B_T, B_E)
    hi_a, hi_b = [20.0, 30.0], [21.0, 31.0]
    hi = logrank(hi_a, [True, True], hi_b, [True, True])
    both = logrank(A_T + hi_a, A_E + [True, True], B_T + hi_b, B_E + [True, True],
                   ["low"] * 4 + ["high"] * 2, ["low"] * 4 + ["high"] * 2)
    o_e = (lo.observed_a - lo.expected_a) + (hi.observed_a - hi.expected_a)
    assert both.variance == pytest.approx(lo.variance + hi.variance)
    assert both.z == pytest.approx(o_e / math.sqrt(lo.variance + hi.variance))
    # confounded: A's passes all at the fast density, B's all at the slow one; unstratified A looks faster
    fa = logrank([2, 3, 4], [True] * 3, [20, 21, 22], [True] * 3)
    sa = logrank([2, 3, 4, 20], [True] * 4, [3, 20, 21, 22], [True] * 4,
                 ["low"] * 3 + ["high"], ["low"] + ["high"] * 3)
    assert fa.pvalue < 0.05 and sa.pvalue > fa.pvalue


def _paired_sample(rng, n=12):
    conv = 0.9 + 0.05 * rng.standard_normal(n)
    return conv + 0.02 + 0.03 * rng.standard_normal(n), conv


def test_one_seed_is_the_paired_bootstrap():
    rng = np.random.default_rng(5)
    local, conv = _paired_sample(rng)
    for stat in ("pct", "diff"):
        flat = paired_bootstrap(local, conv, np.random.default_rng(1), 4000, stat)
        one = hierarchical_bootstrap([local], [conv], np.random.default_rng(1), 4000, stat)
        assert one[:4] == flat and one[4] == 1
        # the two-level draws themselves, with one seed, give the paired bootstrap's interval (Monte Carlo error:
        # the 2.5 / 97.5 % points of 4000 draws move by ~0.05 sd of the bootstrap distribution)
        est, lo, hi = _hierarchical_draws([(local, conv)], np.random.default_rng(2), 4000, stat)
        width = flat[2] - flat[1]
        assert est == pytest.approx(flat[0]) and lo == pytest.approx(flat[1], abs=0.08 * width)
        assert hi == pytest.approx(flat[2], abs=0.08 * width)


def test_hierarchical_bootstrap_covers_a_known_difference():
    """Synthetic seeds: each seed's agent differs from the planner by mu + b_j (b_j ~ N(0, 0.03): seeds
    differ), runs add N(0, 0.02). The 95 % interval covers mu. With S = 10 seeds the percentile
    bootstrap's seed-level variance is (S - 1) / S of the truth, so its coverage is about
    P(|Z| < 1.96 sqrt(0.9)) = 0.937 (less the within-seed share, which it estimates well). Over R = 150
    replications the count is Binomial(150, p); we accept p >= 0.90: the count must reach Binomial(150,
    0.90)'s 0.1 % quantile (123; this seed gives 133). The flat bootstrap over all (seed, run) pairs
    ignores the seed spread and covers far less (this seed: 82): below that quantile."""
    rng = np.random.default_rng(20261221)
    mu, S, n, R = 0.05, 10, 10, 150
    hier = flat = 0
    for _ in range(R):
        b = 0.03 * rng.standard_normal(S)
        conv = [0.9 + 0.05 * rng.standard_normal(n) for _ in range(S)]
        local = [c + mu + b[j] + 0.02 * rng.standard_normal(n) for j, c in enumerate(conv)]
        _, lo, hi, pairs, seeds = hierarchical_bootstrap(local, conv, rng, 1000, "diff")
        assert (pairs, seeds) == (S * n, S)
        hier += lo <= mu <= hi
        _, lo, hi, _ = paired_bootstrap(np.concatenate(local), np.concatenate(conv), rng, 1000, "diff")
        flat += lo <= mu <= hi
    assert hier >= binom.ppf(0.001, R, 0.90), hier
    assert flat < binom.ppf(0.001, R, 0.90), flat


def test_power_formula_and_its_simulated_power():
    """One seed: n = ((z_0.975 + z_0.80) sd / delta)^2 = ((1.95996 + 0.84162) * 0.1 / 0.05)^2 = 31.4 -> 32
    runs. A paired t-test with 32 runs of that sd then rejects a true delta in about 80 % of
    replications (z-approximation; 32 runs' t is slightly wider): the count of rejections over 400 lies
    within Binomial(400, 0.78)'s 0.1 % and Binomial(400, 0.82)'s 99.9 % quantiles."""
    rng = np.random.default_rng(3)
    d = 0.1 * rng.standard_normal(2000)
    p = runs_for_power([d], 0.05)
    z = norm.ppf(0.975) + norm.ppf(0.8)
    assert p.runs == math.ceil((z * np.std(d, ddof=1) / 0.05) ** 2) and 28 <= p.runs <= 36
    n, R = 32, 400
    x = 0.05 + 0.1 * rng.standard_normal((R, n))
    t = x.mean(axis=1) / (x.std(axis=1, ddof=1) / math.sqrt(n))
    from scipy.stats import t as student

    rejected = int((np.abs(t) > student.ppf(0.975, n - 1)).sum())
    assert binom.ppf(0.001, R, 0.78) <= rejected <= binom.ppf(0.999, R, 0.82), rejected
    # seeds: the between-seed spread adds sd_b^2 / S to the mean's variance; too wide and no number of runs
    # per seed reaches the power (more seeds are needed)
    few = [0.4 * rng.standard_normal() + 0.01 * rng.standard_normal(10) for _ in range(3)]
    assert math.isinf(runs_for_power(few, 0.05).runs) and runs_for_power(few, 0.05).sd_between > 0.1
    calm = [0.0005 * rng.standard_normal() + 0.1 * rng.standard_normal(50) for _ in range(4)]
    p4 = runs_for_power(calm, 0.05)
    assert p4.runs == math.ceil(p4.sd_within ** 2 / (4 * ((0.05 / z) ** 2 - p4.sd_between ** 2 / 4)))
    assert 6 <= p4.runs <= 10  # about 32 / 4 seeds
