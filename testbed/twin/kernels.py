"""Compiled inner loops of RSU perception: occlusion geometry and the tracker's Kalman steps.

Why compiled: a frame holds 5-30 objects, and numpy spends more time starting
each of its ~150 small array operations per frame than doing the arithmetic;
that overhead, not the maths, set the twin's recording speed. The loops here
do the same arithmetic element by element (numba, ``cache=True``: compiled
once per machine into ``__pycache__``, a few seconds the first time).

Each kernel is the literal form of the model documented in
``testbed.twin.perception.covered_fraction`` and ``testbed.twin.tracking``;
the tests check them against direct numpy transcriptions of those formulas.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TWO_PI = 2.0 * math.pi

# The tracker's state table (``testbed.twin.tracking.Tracker``), one row per track.
# float columns: position, velocity, shared covariance [p00, p01, p11], heading (unwrapped), size
X, Y, VX, VY, P00, P01, P11, YAW, LEN, WID = range(10)
# integer columns: id (-1 while tentative), hits, age (frames), consecutive misses
ID, HITS, AGE, MISS = range(4)


@njit(cache=True)
def _wrap1(a: float) -> float:
    return a - _TWO_PI * np.rint(a * (1.0 / _TWO_PI))


@njit(cache=True)
def covered_fraction_kernel(x, y, yaw, length, width, occluder, height, use_height, sensor_height_m,
                            min_visible_m):
    """Per object, the fraction of its angular interval seen from the origin that nearer occluders hide.

    ``occluder`` (bool per object) says who can block; with ``use_height`` a nearer
    object *j* blocks *i* only if its shadow reaches within ``min_visible_m`` of
    *i*'s top. An object whose box holds the sensor blocks everything behind it.
    """
    n = x.shape[0]
    out = np.zeros(n)
    if n < 2:
        return out
    lo = np.empty(n)
    hi = np.empty(n)
    r2 = np.empty(n)
    rr = np.empty(n)
    b = np.empty(n)
    inside = np.zeros(n, dtype=np.bool_)
    cl = (0.5, 0.5, -0.5, -0.5)
    cw = (0.5, -0.5, -0.5, 0.5)
    for i in range(n):
        c = math.cos(yaw[i])
        s = math.sin(yaw[i])
        xi = x[i]
        yi = y[i]
        r2[i] = xi * xi + yi * yi
        rr[i] = math.sqrt(max(r2[i], 1e-12))
        b[i] = math.atan2(yi, xi)
        lmin = math.inf
        lmax = -math.inf
        for k in range(4):
            hl = length[i] * cl[k]
            hw = width[i] * cw[k]
            ox = hl * c - hw * s
            oy = hl * s + hw * c
            # bearing of the corner relative to the centre's bearing: no wrapping needed
            a = math.atan2(xi * oy - yi * ox, r2[i] + xi * ox + yi * oy)
            lmin = min(lmin, a)
            lmax = max(lmax, a)
        lx = xi * c + yi * s
        ly = yi * c - xi * s
        if abs(lx) <= 0.5 * length[i] and abs(ly) <= 0.5 * width[i]:
            inside[i] = True
            lmin = -math.pi
            lmax = math.pi
        lo[i] = lmin
        hi[i] = lmax
    starts = np.empty(n)
    ends = np.empty(n)
    for i in range(n):
        m = 0
        for j in range(n):
            if j == i:
                continue
            if inside[j]:
                starts[m] = lo[i]
                ends[m] = hi[i]
                m += 1
                continue
            if not (r2[j] < r2[i]) or not occluder[j]:
                continue
            if use_height:
                shadow = sensor_height_m - (sensor_height_m - height[j]) * (rr[i] / rr[j])
                if not shadow > height[i] - min_visible_m:
                    continue
            d = _wrap1(b[j] - b[i])
            a = max(d + lo[j], lo[i])
            e = min(d + hi[j], hi[i])
            if e > a:
                starts[m] = a
                ends[m] = e
                m += 1
        if m == 0:
            continue
        order = np.argsort(starts[:m])
        covered = 0.0
        reach = -math.inf
        for k in range(m):
            a = starts[order[k]]
            e = ends[order[k]]
            if a < reach:
                a = reach
            if e > a:
                covered += e - a
            if e > reach:
                reach = e
        out[i] = min(covered / max(hi[i] - lo[i], 1e-12), 1.0)
    return out


@njit(cache=True)
def predict_and_cost(M, I, cat, Z, dcat, dt, q00, q01, q11, r2, gate_chi2, gate_max2, tentative_penalty,
                     unknown, big):
    """Predict every track by ``dt`` (in place) and build the association cost of every
    (track, detection) pair: ``d2 + 2 ln S`` (+ the tentative penalty), ``big`` outside the
    gate or across categories. Returns (cost, S, ok, any_ok)."""
    nt = M.shape[0]
    nd = Z.shape[0]
    S = np.empty(nt)
    cost = np.full((nt, nd), big)
    ok = np.zeros((nt, nd), dtype=np.bool_)
    any_ok = False
    for i in range(nt):
        # x += dt vx, y += dt vy; [p00, p01, p11] -> [p00 + 2 dt p01 + dt^2 p11, p01 + dt p11, p11] + q
        M[i, X] += dt * M[i, VX]
        M[i, Y] += dt * M[i, VY]
        p01 = M[i, P01]
        p11 = M[i, P11]
        M[i, P00] += 2.0 * dt * p01 + dt * dt * p11 + q00
        M[i, P01] = p01 + dt * p11 + q01
        M[i, P11] = p11 + q11
        I[i, AGE] += 1
        I[i, MISS] += 1
        s = M[i, P00] + r2
        S[i] = s
        gate = min(gate_chi2 * s, gate_max2)
        bias = 2.0 * math.log(s) + (tentative_penalty if I[i, ID] < 0 else 0.0)
        tc = cat[i]
        for j in range(nd):
            dc = dcat[j]
            if tc != dc and tc != unknown and dc != unknown:
                continue
            ex = Z[j, 0] - M[i, X]
            ey = Z[j, 1] - M[i, Y]
            e2 = ex * ex + ey * ey
            if e2 <= gate:
                ok[i, j] = True
                cost[i, j] = e2 / s + bias
                any_ok = True
    return cost, S, ok, any_ok


@njit(cache=True)
def update_tracks(M, I, cat, Z, dcat, rows, cols, S, heading_gain, size_gain, unknown):
    """Kalman update of the assigned tracks (shared isotropic covariance), heading and size
    low-pass, hit counting; a track of unknown class takes the class of its detection."""
    for k in range(rows.shape[0]):
        r = rows[k]
        c = cols[k]
        s = S[r]
        k0 = M[r, P00] / s
        k1 = M[r, P01] / s
        ix = Z[c, 0] - M[r, X]
        iy = Z[c, 1] - M[r, Y]
        M[r, X] += k0 * ix
        M[r, Y] += k0 * iy
        M[r, VX] += k1 * ix
        M[r, VY] += k1 * iy
        M[r, P11] -= k1 * M[r, P01]
        M[r, P00] *= 1.0 - k0
        M[r, P01] *= 1.0 - k0
        M[r, YAW] += heading_gain * _wrap1(Z[c, 2] - M[r, YAW])
        M[r, LEN] += size_gain * (Z[c, 3] - M[r, LEN])
        M[r, WID] += size_gain * (Z[c, 4] - M[r, WID])
        I[r, HITS] += 1
        I[r, MISS] = 0
        if cat[r] == unknown and dcat[c] != unknown:
            cat[r] = dcat[c]


@njit(cache=True)
def life_cycle(I, next_id, confirm_hits, confirm_window, max_coast_frames):
    """Confirm tentative tracks that reached M hits in N frames (ids in row order), and mark
    for deletion tentative tracks out of time and confirmed ones coasting too long.
    Returns (next id, keep mask, anything to delete)."""
    n = I.shape[0]
    keep = np.ones(n, dtype=np.bool_)
    drop = False
    for i in range(n):
        if I[i, ID] < 0:
            if I[i, HITS] >= confirm_hits and I[i, AGE] <= confirm_window:
                I[i, ID] = next_id
                next_id += 1
            elif I[i, AGE] >= confirm_window:
                keep[i] = False
                drop = True
                continue
        if I[i, ID] >= 0 and I[i, MISS] > max_coast_frames:
            keep[i] = False
            drop = True
    return next_id, keep, drop
