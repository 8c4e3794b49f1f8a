"""The compiled perception kernels against direct numpy transcriptions of the documented model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.twin.kernels import covered_fraction_kernel, life_cycle, predict_and_cost, update_tracks
from testbed.twin.perception import covered_fraction

# ---------------------------------------------------------------------------------------------
# reference: the vectorised numpy form the kernel replaced (all pairs at once, one union sweep)

_CORNER_L = np.array([0.5, 0.5, -0.5, -0.5])
_CORNER_W = np.array([0.5, -0.5, -0.5, 0.5])
_TWO_PI = 2.0 * np.pi
#: no road user's half-diagonal exceeds this (m): closer to the RSU than this, check whether its box holds the RSU
_MAX_HALF_DIAGONAL_M = 12.0


def covered_fraction_numpy(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray,
                     occluder: np.ndarray | None = None, height: np.ndarray | None = None,
                     sensor_height_m: float | None = None, min_visible_m: float = 0.5) -> np.ndarray:
    """Fraction of each object's angular interval (seen from the origin) hidden by nearer occluders' boxes.

    ``occluder``: bool per object, whether it can block others (default: all). With
    ``sensor_height_m`` and ``height`` (per object), a nearer object *j* blocks *i* only if the
    shadow of *j*'s top, seen from the sensor, reaches within ``min_visible_m`` of *i*'s top at
    *i*'s range: ``H - (H - h_j) r_i / r_j > h_i - min_visible_m``. Intervals are
    measured relative to each object's centre bearing, so nothing wraps. Only
    the (few) overlapping nearer pairs go through the sorted-union sweep, all rows at once (each row's
    values offset by 8 rad so one running maximum serves every row).
    """
    n = len(x)
    out = np.zeros(n)
    if n < 2:
        return out
    c, s = np.cos(yaw), np.sin(yaw)
    hl = length[:, None] * _CORNER_L
    hw = width[:, None] * _CORNER_W
    ox = hl * c[:, None] - hw * s[:, None]  # corner offsets from the centre
    oy = hl * s[:, None] + hw * c[:, None]
    xc, yc = x[:, None], y[:, None]
    r2 = x * x + y * y
    # bearing of each corner relative to the centre's bearing: no wrapping needed
    rel = np.arctan2(xc * oy - yc * ox, r2[:, None] + xc * ox + yc * oy)
    lo = rel.min(axis=1)
    hi = rel.max(axis=1)
    inside = None
    if r2.min() < _MAX_HALF_DIAGONAL_M ** 2:
        lx = x * c + y * s  # minus the RSU's coordinates in each object's own frame
        ly = y * c - x * s
        inside = (np.abs(lx) <= 0.5 * length) & (np.abs(ly) <= 0.5 * width)
        if np.count_nonzero(inside):
            lo = np.where(inside, -np.pi, lo)
            hi = np.where(inside, np.pi, hi)
        else:
            inside = None
    b = np.arctan2(y, x)
    d = b - b[:, None]  # bearing of j relative to i, wrapped to [-pi, pi]
    d -= _TWO_PI * np.round(d * (1.0 / _TWO_PI))
    lo_i, hi_i = lo[:, None], hi[:, None]
    clo = np.maximum(d + lo, lo_i)
    chi = np.minimum(d + hi, hi_i)
    mask = (chi > clo) & (r2 < r2[:, None])
    if occluder is not None:
        mask &= occluder
    if sensor_height_m is not None and height is not None:
        r = np.sqrt(np.maximum(r2, 1e-12))
        shadow = sensor_height_m - (sensor_height_m - height) * (r[:, None] / r)
        mask &= shadow > (height - min_visible_m)[:, None]
    if inside is not None:
        mask |= inside & ~np.eye(n, dtype=bool)
        clo = np.where(inside, lo_i, clo)
        chi = np.where(inside, hi_i, chi)
    ii, jj = np.nonzero(mask)
    if len(ii) == 0:
        return out
    shift = 8.0 * ii - lo[ii]
    a = clo[ii, jj] + shift
    e = chi[ii, jj] + shift
    if len(ii) > 1:
        order = np.argsort(a)
        a, e, ii = a[order], e[order], ii[order]
        prev = np.empty_like(e)
        prev[0] = -1.0
        np.maximum.accumulate(e[:-1], out=prev[1:])
        a = np.maximum(a, prev)
    gain = np.maximum(e - a, 0.0)
    covered = np.bincount(ii, weights=gain, minlength=n)
    span = hi - lo
    return np.minimum(covered / np.maximum(span, 1e-12), 1.0)




def _scene(rng: np.random.Generator, n: int):
    x = rng.uniform(-40, 40, n)
    y = rng.uniform(-40, 40, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    length = rng.choice([0.5, 1.8, 4.5, 12.0], n)
    width = np.where(length > 1.0, rng.uniform(0.6, 2.5, n), 0.5)
    height = rng.choice([1.5, 1.7, 3.2], n)
    occluder = rng.random(n) < 0.8
    return x, y, yaw, length, width, height, occluder


@pytest.mark.parametrize("n", [2, 3, 8, 20, 40])
def test_covered_fraction_matches_the_numpy_form(n):
    rng = np.random.default_rng(n)
    for _ in range(200):
        x, y, yaw, length, width, height, occluder = _scene(rng, n)
        if rng.random() < 0.2:  # an object around the sensor
            x[0], y[0] = rng.uniform(-1, 1, 2)
        for occ, h in ((None, None), (occluder, height)):
            got = covered_fraction(x, y, yaw, length, width, occ, h, None if h is None else 5.0, 0.5)
            want = covered_fraction_numpy(x, y, yaw, length, width, occ, h, None if h is None else 5.0, 0.5)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_covered_fraction_accepts_strided_columns():
    rng = np.random.default_rng(1)
    x, y, yaw, length, width, _, _ = _scene(rng, 10)
    G = np.column_stack([x, y, yaw, length, width])
    np.testing.assert_array_equal(covered_fraction(G[:, 0], G[:, 1], G[:, 2], G[:, 3], G[:, 4]),
                                  covered_fraction(x, y, yaw, length, width))
    assert covered_fraction_kernel.signatures  # compiled, not run as Python


def _tracks(rng, n):
    M = np.zeros((n, 10))
    M[:, 0:2] = rng.uniform(-30, 30, (n, 2))
    M[:, 2:4] = rng.normal(0, 5, (n, 2))
    M[:, 4] = rng.uniform(0.01, 1.0, n)
    M[:, 5] = rng.uniform(-0.2, 0.5, n)
    M[:, 6] = rng.uniform(0.5, 25, n)
    M[:, 7] = rng.uniform(-10, 10, n)  # unwrapped heading
    M[:, 8:10] = rng.uniform(0.5, 5, (n, 2))
    I = np.zeros((n, 4), dtype=np.int64)
    I[:, 0] = np.where(rng.random(n) < 0.3, -1, np.arange(1, n + 1))
    I[:, 1] = rng.integers(1, 5, n)
    I[:, 2] = rng.integers(1, 6, n)
    I[:, 3] = rng.integers(0, 8, n)
    cat = rng.integers(0, 7, n).astype(np.int8)
    return M, I, cat


def test_predict_and_cost_match_the_filter_equations():
    rng = np.random.default_rng(7)
    dt, a2, r2, chi2, gmax2, pen, unk, big = 0.1, 2.5 ** 2, 0.15 ** 2, 13.8, 16.0, 20.0, 6, 1e9
    q = (0.25 * dt ** 4 * a2, 0.5 * dt ** 3 * a2, dt * dt * a2)
    for _ in range(50):
        M, I, cat = _tracks(rng, 12)
        Z = np.column_stack([M[:, 0:2][rng.permutation(12)] + rng.normal(0, 1.5, (12, 2)), rng.normal(0, 2, (12, 3))])
        dcat = rng.integers(0, 7, 12).astype(np.int8)
        M0, I0 = M.copy(), I.copy()
        cost, S, ok, any_ok = predict_and_cost(M, I, cat, Z, dcat, dt, *q, r2, chi2, gmax2, pen, unk, big)
        F = np.eye(10)
        F[2, 0] = F[3, 1] = dt
        F[5, 4], F[6, 4], F[6, 5] = 2 * dt, dt * dt, dt
        qv = np.zeros(10)
        qv[4:7] = q
        np.testing.assert_allclose(M, M0 @ F + qv, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(I, I0 + np.array([0, 0, 1, 1]))
        S_want = M[:, 4] + r2
        np.testing.assert_allclose(S, S_want, rtol=1e-14)
        e2 = ((M[:, None, 0:2] - Z[None, :, 0:2]) ** 2).sum(axis=2)
        same = (cat[:, None] == dcat) | (cat[:, None] == unk) | (dcat == unk)
        ok_want = (e2 <= np.minimum(chi2 * S_want, gmax2)[:, None]) & same
        np.testing.assert_array_equal(ok, ok_want)
        assert any_ok == bool(ok_want.any())
        cost_want = e2 / S_want[:, None] + (2 * np.log(S_want) + pen * (I[:, 0] < 0))[:, None]
        np.testing.assert_allclose(cost[ok], cost_want[ok], rtol=1e-12)
        assert (cost[~ok] == big).all()


def test_update_tracks_is_the_kalman_update():
    rng = np.random.default_rng(8)
    M, I, cat = _tracks(rng, 10)
    cat[:3] = 6
    Z = rng.normal(0, 10, (10, 5))
    dcat = rng.integers(0, 7, 10).astype(np.int8)
    S = M[:, 4] + 0.02
    rows = np.array([0, 2, 5, 9])
    cols = np.array([3, 1, 0, 7])
    M0, I0, cat0 = M.copy(), I.copy(), cat.copy()
    update_tracks(M, I, cat, Z, dcat, rows, cols, S, 0.5, 0.3, 6)
    for r, c in zip(rows, cols):
        k0, k1 = M0[r, 4] / S[r], M0[r, 5] / S[r]
        iv = Z[c, 0:2] - M0[r, 0:2]
        np.testing.assert_allclose(M[r, 0:2], M0[r, 0:2] + k0 * iv)
        np.testing.assert_allclose(M[r, 2:4], M0[r, 2:4] + k1 * iv)
        # P+ = (I - K H) P for the shared [p00, p01, p11]
        np.testing.assert_allclose(M[r, 4:7], [(1 - k0) * M0[r, 4], (1 - k0) * M0[r, 5], M0[r, 6] - k1 * M0[r, 5]])
        d = Z[c, 2] - M0[r, 7]
        d -= 2 * math.pi * round(d / (2 * math.pi))
        np.testing.assert_allclose(M[r, 7], M0[r, 7] + 0.5 * d)
        np.testing.assert_allclose(M[r, 8:10], M0[r, 8:10] + 0.3 * (Z[c, 3:5] - M0[r, 8:10]))
        assert I[r, 1] == I0[r, 1] + 1 and I[r, 3] == 0
        assert cat[r] == (dcat[c] if cat0[r] == 6 and dcat[c] != 6 else cat0[r])
    untouched = np.setdiff1d(np.arange(10), rows)
    np.testing.assert_array_equal(M[untouched], M0[untouched])


def test_life_cycle_confirms_in_row_order_and_deletes():
    # id, hits, age, misses
    I = np.array([[-1, 2, 2, 0],   # confirmed now: id 10
                  [-1, 1, 3, 1],   # tentative out of time: dropped
                  [4, 9, 30, 6],   # coasting too long: dropped
                  [-1, 2, 3, 0],   # confirmed now: id 11
                  [5, 9, 30, 5],   # coasting, kept
                  [-1, 1, 1, 0]])  # tentative, kept
    next_id, keep, drop = life_cycle(I, 10, 2, 3, 5)
    assert next_id == 12 and drop
    assert I[:, 0].tolist() == [10, -1, 4, 11, 5, -1]
    assert keep.tolist() == [True, False, False, True, True, True]
