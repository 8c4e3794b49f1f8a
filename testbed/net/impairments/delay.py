"""Delay with jitter: base + jitter * X, X from a named shape, correlated by a Gaussian copula."""

from __future__ import annotations

import math

import numpy as np

from testbed.net.distributions import SHAPES, copula_rho, shape_vec
from testbed.net.profile import DelaySpec
from testbed.net.rng import NormalStream


class JitterDelay:
    """Samples one-way delays in integer nanoseconds; negative samples are clamped to 0 (as netem)."""

    def __init__(self, spec: DelaySpec, normals: NormalStream, z0: float | None = None) -> None:
        """``z0`` carries the latent state over a profile swap (no draw, so the stream stays put)."""
        self.spec = spec
        self.normals = normals
        self.base_ns = int(round(spec.base_ms * 1e6))
        self.jitter_ns = spec.jitter_ms * 1e6
        self.constant = spec.jitter_ms == 0.0
        self.rho = copula_rho(spec.dist, spec.correlation)
        self.innovation = math.sqrt(1.0 - self.rho**2)
        self.shape = SHAPES[spec.dist]
        if z0 is not None:
            self._z = z0
        else:
            self._z = 0.0 if self.rho == 0.0 else normals.next()

    @property
    def z(self) -> float:
        """The latent normal of the last sample (the copula's state)."""
        return self._z

    def sample_ns(self) -> int:
        if self.constant:
            return self.base_ns
        e = self.normals.next()
        z = self._z = self.rho * self._z + self.innovation * e if self.rho else e
        d = self.base_ns + self.jitter_ns * self.shape(z)
        return int(d) if d > 0.0 else 0

    def sample_many_ns(self, n: int) -> np.ndarray:
        """``n`` consecutive samples, the same sequence ``n`` calls of ``sample_ns`` give."""
        if self.constant:
            return np.full(n, self.base_ns, dtype=np.int64)
        e = self.normals.take(n)
        if self.rho:
            rho, c, prev = self.rho, self.innovation, self._z
            out = []
            for x in e.tolist():
                prev = rho * prev + c * x
                out.append(prev)
            self._z = prev
            z = np.array(out)
        else:
            z = e
        d = self.base_ns + self.jitter_ns * shape_vec(self.spec.dist, z)
        return np.maximum(d, 0.0).astype(np.int64)
