"""Jitter shapes, their exact CDFs and moments, the Gaussian-copula correlation, and the seeded streams.

Every statistical check runs on a fixed seed, so a run is deterministic; the
bounds are the ones a correct implementation passes with the stated
probability for a random seed (noted beside each), so a failure means the code
moved, not that the dice were unlucky.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, signal, special, stats

from testbed.net import distributions as D
from testbed.net.rng import COMPONENTS, NormalStream, UniformStream, component_rng

DISTS = tuple(D.SHAPES)
PARETO_SD = math.sqrt(0.75)
#: the cap of the standardised Pareto in the units of the underlying Pareto(3, x_m=1) variable Y
PARETO_Y_CAP = D.TAIL_CAP * PARETO_SD + 1.5
#: exact mass of the atom at TAIL_CAP: P(Y >= c) = c^-3
PARETO_ATOM = PARETO_Y_CAP**-3.0

KS_ALPHA = 0.01
N_KS = 100_000


def _normals(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(n)


def _ar1_latent(seed: int, n: int, rho: float) -> np.ndarray:
    """Stationary Gaussian AR(1) z_n = rho z_{n-1} + sqrt(1 - rho^2) e_n (independent of the code under test)."""
    e = _normals(seed, n)
    c = math.sqrt(1.0 - rho * rho)
    # z_0 = e_0 ~ N(0, 1) is already stationary; the filter continues from it
    rest, _ = signal.lfilter([c], [1.0, -rho], e[1:], zi=[rho * e[0]])
    return np.concatenate(([e[0]], rest))


def _lag1(x: np.ndarray) -> float:
    return float(np.corrcoef(x[:-1], x[1:])[0, 1])


def _lag1_batch_se(x: np.ndarray, batches: int = 50) -> float:
    """Standard error of the lag-1 autocorrelation by batch means.

    The series is not Gaussian (pareto has a heavy, capped tail), so Bartlett's
    formula does not apply; contiguous batches much longer than the correlation
    time (1 / (1 - 0.9) = 10 samples here vs 8000-sample batches) are nearly
    independent, and the spread of their estimates gives the SE of the pooled one.
    """
    parts = np.array_split(x, batches)
    r = np.array([_lag1(p) for p in parts])
    return float(r.std(ddof=1) / math.sqrt(batches))


def _pareto_reference_cdf(x: np.ndarray) -> np.ndarray:
    """CDF of (Y - 1.5) / sqrt(3/4), Y ~ Pareto(shape 3, x_m 1), uncapped, from scipy.stats."""
    return stats.pareto(b=3.0).cdf(np.asarray(x) * PARETO_SD + 1.5)


# ----------------------------------------------------------------------------- marginals


@pytest.mark.parametrize("dist", ["uniform", "normal", "paretonormal"])
def test_shape_of_standard_normal_matches_cdf_ks(dist):
    x = D.shape_vec(dist, _normals(11, N_KS))
    res = stats.kstest(x, lambda v: D.cdf(dist, v))
    # alpha = 0.01: a correct implementation fails with probability 1 % for a random seed
    assert res.pvalue > KS_ALPHA, (dist, res)


@pytest.mark.parametrize(
    "dist, reference",
    [
        ("uniform", stats.uniform(loc=-1.0, scale=2.0).cdf),
        ("normal", stats.norm().cdf),
    ],
)
def test_shape_matches_independent_reference_law(dist, reference):
    """The samples follow the textbook law too, not only the module's own cdf."""
    x = D.shape_vec(dist, _normals(12, N_KS))
    assert stats.kstest(x, reference).pvalue > KS_ALPHA  # alpha = 0.01
    grid = np.linspace(-3.0, 3.0, 601)
    np.testing.assert_allclose(D.cdf(dist, grid), reference(grid), atol=1e-12)  # same closed form


def test_pareto_below_cap_ks_and_atom_at_cap():
    """Pareto has an atom of mass c^-3 at TAIL_CAP; KS on the continuous part, binomial on the atom."""
    x = D.shape_vec("pareto", _normals(13, N_KS))
    assert x.max() == D.TAIL_CAP
    assert x.min() >= (1.0 - 1.5) / PARETO_SD  # support starts at Y = x_m = 1

    at_cap = int(np.count_nonzero(x == D.TAIL_CAP))
    lo, hi = stats.binom.interval(0.99, N_KS, PARETO_ATOM)  # 99 % binomial interval of the atom's count
    assert lo <= at_cap <= hi, (at_cap, lo, hi, N_KS * PARETO_ATOM)
    # nothing lands in (cap - eps, cap): the cap is a clean atom, not a pile-up of near values
    assert np.count_nonzero((x > D.TAIL_CAP - 1e-9) & (x < D.TAIL_CAP)) == 0

    below = x[x < D.TAIL_CAP]
    f_cap = 1.0 - PARETO_ATOM  # P(X < cap)
    # conditional law of X given X < cap, from scipy's Pareto (independent of D.cdf)
    res = stats.kstest(below, lambda v: _pareto_reference_cdf(v) / f_cap)
    assert res.pvalue > KS_ALPHA, res  # alpha = 0.01
    # and the module's cdf agrees with that law below the cap and jumps to 1 at it
    grid = np.linspace(-0.6, 3.999, 500)
    np.testing.assert_allclose(D.cdf("pareto", grid), _pareto_reference_cdf(grid), atol=1e-12)
    assert D.cdf("pareto", np.array([D.TAIL_CAP, 10.0])).tolist() == [1.0, 1.0]
    assert D.cdf("pareto", np.array([-0.6, -5.0])).tolist() == [0.0, 0.0]  # -0.6 < -0.577 = lower end


def test_paretonormal_is_the_comonotone_mix():
    z = np.linspace(-8.0, 8.0, 4001)
    np.testing.assert_allclose(
        D.shape_vec("paretonormal", z), 0.25 * z + 0.75 * D.shape_vec("pareto", z), rtol=0, atol=1e-15
    )


@pytest.mark.parametrize("dist", DISTS)
def test_shape_is_non_decreasing_and_cdf_is_a_cdf(dist):
    z = np.linspace(-12.0, 12.0, 20001)
    q = D.shape_vec(dist, z)
    assert np.all(np.isfinite(q))
    assert np.all(np.diff(q) >= 0.0)  # a quantile map: order of z is kept (needed by the copula)
    f = D.cdf(dist, np.linspace(-10.0, 10.0, 2001))
    assert np.all(np.diff(f) >= 0.0)
    assert f[0] == pytest.approx(0.0, abs=1e-15) and f[-1] == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("dist", DISTS)
def test_scalar_shape_equals_vectorised(dist):
    z = np.concatenate((np.linspace(-9.0, 9.0, 3601), [-40.0, -8.5, 0.0, 8.5, 40.0], _normals(14, 2000)))
    scalar = np.array([D.SHAPES[dist](float(v)) for v in z])
    vec = D.shape_vec(dist, z)
    # math.erf/erfc and scipy's ndtr/erfc are different implementations, each within a few ulp;
    # the pareto map z -> upper^(-1/3) divides relative error by 3. 1e-12 is ~4500 ulp of 1.
    np.testing.assert_allclose(scalar, vec, rtol=1e-12, atol=1e-13)
    # the cap (an exact constant) must agree exactly where it is reached
    np.testing.assert_array_equal(scalar == D.TAIL_CAP, vec == D.TAIL_CAP)


def test_unknown_distribution_is_rejected():
    with pytest.raises(ValueError, match="unknown jitter distribution"):
        D.shape_vec("laplace", np.zeros(3))
    with pytest.raises(ValueError, match="unknown jitter distribution"):
        D.cdf("laplace", np.zeros(3))


# ----------------------------------------------------------------------------- moments


def _pareto_capped_moments() -> tuple[float, float]:
    """Closed form: E[min(Y, c)] = 1.5 - 0.5 c^-2, E[min(Y, c)^2] = 3 - 2/c for Y ~ Pareto(3, 1)."""
    c = PARETO_Y_CAP
    m1 = 1.5 - 0.5 * c**-2
    m2 = 3.0 - 2.0 / c
    return (m1 - 1.5) / PARETO_SD, math.sqrt(m2 - m1 * m1) / PARETO_SD


@pytest.mark.parametrize("dist", DISTS)
def test_moments_match_sample_mean_and_sd(dist):
    n = 200_000
    x = D.shape_vec(dist, _normals(21, n))
    mean, sd = D.moments(dist)
    m_hat, s_hat = float(x.mean()), float(x.std(ddof=1))
    se_mean = s_hat / math.sqrt(n)  # SE of the sample mean
    mu4 = float(np.mean((x - m_hat) ** 4))
    se_sd = math.sqrt(max(mu4 - s_hat**4, 0.0) / n) / (2.0 * s_hat)  # delta method: Var(s^2) ~ (mu4 - s^4)/n
    assert abs(m_hat - mean) < 4.0 * se_mean, (dist, m_hat, mean, se_mean)  # 4 SE: two-sided p ~ 6e-5
    assert abs(s_hat - sd) < 4.0 * se_sd, (dist, s_hat, sd, se_sd)


@pytest.mark.parametrize(
    "dist, exact",
    [("uniform", (0.0, 1.0 / math.sqrt(3.0))), ("normal", (0.0, 1.0))],
)
def test_moments_closed_form_smooth_shapes(dist, exact):
    # 120-node Gauss-Hermite is exact for polynomials of degree < 240 and converges
    # geometrically for these analytic integrands: 1e-10 is far above its error
    assert D.moments(dist) == pytest.approx(exact, abs=1e-10)


def test_moments_pareto_closed_form():
    mean, sd = _pareto_capped_moments()
    # 1e-4: an order of magnitude below the SE of a 1M-sample fidelity check of the sd (~7e-4)
    assert D.moments("pareto") == pytest.approx((mean, sd), abs=1e-4)


# ----------------------------------------------------------------------------- correlation


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("corr", [0.2, 0.5, 0.9])
def test_copula_rho_gives_configured_lag1_correlation(dist, corr):
    n = 400_000
    rho = D.copula_rho(dist, corr)
    assert 0.0 < rho < 1.0
    x = D.shape_vec(dist, _ar1_latent(1000 + int(corr * 10), n, rho))
    r = _lag1(x)
    se = _lag1_batch_se(x)
    # sanity of the SE itself: Bartlett for a Gaussian AR(1), sqrt((1 - rho^2)/n), is the
    # right order of magnitude; a degenerate SE would make the 4-SE check vacuous or impossible
    bartlett = math.sqrt((1.0 - corr * corr) / n)
    assert 0.3 * bartlett < se < 5.0 * bartlett, (se, bartlett)
    # 4 SE with a 50-batch SE estimate: t_49 two-sided p ~ 2e-4
    assert abs(r - corr) < 4.0 * se, (dist, corr, r, se)


@pytest.mark.parametrize("dist", DISTS)
def test_zero_correlation_gives_independent_samples(dist):
    assert D.copula_rho(dist, 0.0) == 0.0
    assert D.lag1_correlation(dist, 0.0) == 0.0
    n = 200_000
    x = D.shape_vec(dist, _ar1_latent(31, n, D.copula_rho(dist, 0.0)))
    bound = 4.0 / math.sqrt(n)  # under independence r_k ~ N(-1/n, 1/n): 4 SE
    for lag in (1, 2, 5):
        assert abs(float(np.corrcoef(x[:-lag], x[lag:])[0, 1])) < bound, (dist, lag)
    sq = (x - x.mean()) ** 2  # dependence in magnitude (volatility clustering) would show here
    assert abs(_lag1(sq)) < bound


def test_copula_rho_closed_forms_and_monotonicity():
    for c in (0.1, 0.5, 0.9, 0.99):
        assert D.copula_rho("normal", c) == c
        # corr(Phi(z1), Phi(z2)) = (6/pi) asin(rho/2) (Pearson 1907): the inverse in closed form
        assert D.copula_rho("uniform", c) == pytest.approx(2.0 * math.sin(math.pi * c / 6.0), rel=1e-15)
        # the numeric lag-1 map agrees with the closed form; the uniform shape is analytic, so
        # 120-node quadrature is accurate far below 1e-6
        assert D.lag1_correlation("uniform", D.copula_rho("uniform", c)) == pytest.approx(c, abs=1e-6)
    for dist in DISTS:
        rhos = [D.copula_rho(dist, c) for c in (0.1, 0.3, 0.5, 0.7, 0.9)]
        assert all(a < b for a, b in zip(rhos, rhos[1:])), (dist, rhos)
        # |corr(f(z1), f(z2))| <= |rho_z| for any f (maximal correlation of a Gaussian pair)
        assert all(r >= c - 1e-9 for r, c in zip(rhos, (0.1, 0.3, 0.5, 0.7, 0.9)))


def _lag1_fine(dist: str, rho: float) -> float:
    """corr(Q(z1), Q(z2)) by adaptive quadrature split at the cap's kink: an independent reference."""
    # the pareto cap is reached where the upper tail 1 - Phi(z) equals c^-3
    kink = float(special.ndtri(1.0 - PARETO_ATOM))
    pdf = stats.norm.pdf

    def q(z):
        return D.SHAPES[dist](z)

    def integral(f):
        parts = [(-12.0, kink), (kink, 12.0)]
        return sum(integrate.quad(lambda z: f(z) * pdf(z), a, b, limit=200, epsabs=1e-12)[0] for a, b in parts)

    mean = integral(q)
    var = integral(lambda z: (q(z) - mean) ** 2)
    c = math.sqrt(1.0 - rho * rho)
    # E[(Q(z1)-m)(Q(z2)-m)] = E_z1[(Q(z1)-m) E_e[Q(rho z1 + c e) - m]]; the inner one on a fixed grid
    e = np.linspace(-10.0, 10.0, 40001)
    w = stats.norm.pdf(e) * (e[1] - e[0])

    def inner(z1):
        return float(w @ (D.shape_vec(dist, rho * z1 + c * e) - mean))

    cov = integral(lambda z: (q(z) - mean) * inner(z))
    return cov / var


def test_copula_rho_pareto_calibration_exact():
    rho = D.copula_rho("pareto", 0.9)
    # 5e-4 ~ 2 SE of a 10M-sample fidelity run (batch-means SE of r1 for pareto at 0.9 is
    # ~0.71/sqrt(n), measured above): a calibration error must stay below what such a run resolves
    assert _lag1_fine("pareto", rho) == pytest.approx(0.9, abs=5e-4)


# ----------------------------------------------------------------------------- rng


def test_component_rng_reproducible_and_distinct():
    draws = {}
    for seed in (0, 1):
        for direction in (0, 1):
            for comp in COMPONENTS:
                a = component_rng(seed, direction, comp).random(8)
                b = component_rng(seed, direction, comp).random(8)
                np.testing.assert_array_equal(a, b)  # same key -> same stream
                draws[(seed, direction, comp)] = tuple(a)
    # every (seed, direction, component) stream is different from every other one
    assert len(set(draws.values())) == len(draws) == 2 * 2 * len(COMPONENTS)
    with pytest.raises(ValueError):
        component_rng(0, 0, "no-such-component")


def test_component_streams_are_uncorrelated():
    """Independent streams: the loss and duplicate uniforms of one direction show no correlation."""
    n = 200_000
    a = component_rng(7, 0, "loss").random(n)
    b = component_rng(7, 0, "duplicate").random(n)
    c = component_rng(7, 1, "loss").random(n)
    bound = 4.0 / math.sqrt(n)  # Pearson r of independent samples ~ N(0, 1/n): 4 SE
    assert abs(float(np.corrcoef(a, b)[0, 1])) < bound
    assert abs(float(np.corrcoef(a, c)[0, 1])) < bound


def test_uniform_stream_take_equals_next_and_interleaves():
    n_total = 3 * 4096 + 123  # crosses several 4096-value blocks
    ref = np.random.default_rng(99).random(n_total)  # the stream is the generator's own sequence
    s = UniformStream(np.random.default_rng(99))
    got = [s.next() for _ in range(10)]
    got += s.take(4090).tolist()  # ends 4 values past the first block boundary
    got += [s.next() for _ in range(3)]
    got += s.take(0).tolist()
    got += s.take(5000).tolist()
    got += [s.next() for _ in range(n_total - len(got) - 1000)]
    got += s.take(1000).tolist()
    assert len(got) == n_total
    np.testing.assert_array_equal(np.array(got), ref)
    assert all(0.0 <= v < 1.0 for v in got)


def test_normal_stream_take_equals_next():
    a = NormalStream(np.random.default_rng(5))
    b = NormalStream(np.random.default_rng(5))
    seq_a = [a.next() for _ in range(9000)]
    seq_b = b.take(100).tolist() + [b.next() for _ in range(4000)] + b.take(4900).tolist()
    assert seq_a == seq_b
    # and it is N(0, 1): mean within 4 SE (1/sqrt(n)), variance within 4 SE (sqrt(2/n))
    x = np.array(seq_a)
    assert abs(x.mean()) < 4.0 / math.sqrt(x.size)
    assert abs(x.var() - 1.0) < 4.0 * math.sqrt(2.0 / x.size)
