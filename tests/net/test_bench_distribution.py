"""The distribution check's verdict: void only where a measurement puts the excess outside the relay.

Pure functions on hand-made inputs (fixed seeds; the bounds are the KS critical distance at
alpha 0.01, 1.63 / sqrt(n))."""

from __future__ import annotations

import functools
import math

import numpy as np

from testbed.net.bench import distribution_verdict, relay_own_shape
from testbed.net.distributions import cdf
from testbed.net.profile import DelaySpec

SPEC = DelaySpec(base_ms=5.0, jitter_ms=0.5, dist="normal", correlation=0.0)
NORMAL = functools.partial(cdf, "normal")
N = 2000
CRIT = 1.63 / math.sqrt(N)
TOL = 4.0 / math.sqrt(N)


GAP_NS = 4_000_000  # the row's gap: 8 jitters


def log_of(delays_ms: np.ndarray, send_error_ms: np.ndarray, gaps_ns: np.ndarray | None = None) -> dict:
    """A relay log: arrivals GAP_NS apart (or ``gaps_ns``), the model's draw, the send error on top."""
    gaps = np.full(len(delays_ms), GAP_NS, dtype=np.int64) if gaps_ns is None else gaps_ns
    ingress = 1_700_000_000_000_000_000 + np.cumsum(gaps)
    scheduled = ingress + np.round(delays_ms * 1e6).astype(np.int64)
    egress = scheduled + np.round(send_error_ms * 1e6).astype(np.int64)
    return {"ingress": ingress.tolist(), "scheduled": scheduled.tolist(), "egress": egress.tolist()}


def draws(seed: int = 1) -> np.ndarray:
    return SPEC.base_ms + SPEC.jitter_ms * np.random.default_rng(seed).standard_normal(N)


def test_a_relay_that_sends_on_time_has_the_configured_shape():
    own = relay_own_shape(log_of(draws(), np.full(N, 0.005)), SPEC, NORMAL)
    assert own["n"] == N and own["ks_d"] <= CRIT and abs(own["lag1"]) <= TOL and own["ks_d_model"] <= CRIT


def test_a_relay_late_by_half_a_jitter_on_a_third_of_its_sends_does_not():
    late = np.where(np.random.default_rng(3).random(N) < 1 / 3, 0.25, 0.0)
    own = relay_own_shape(log_of(draws(), late), SPEC, NORMAL)
    assert own["ks_d"] > CRIT and own["ks_d_model"] <= CRIT  # the model was right, the sends were not


def test_void_when_the_relays_own_delays_pass_and_the_end_to_end_figure_fails():
    own = relay_own_shape(log_of(draws(), np.zeros(N)), SPEC, NORMAL)
    verdict, why = distribution_verdict(False, True, 0, 0.11, CRIT, 0.13, 0.0, TOL, 0.014, 0.0, own, N)
    assert verdict == "void" and "relay's own delays (its log) of the 2000 that kept the gap pass" in why


def test_fail_when_the_relays_own_delays_fail_too():
    late = np.where(np.random.default_rng(3).random(N) < 1 / 3, 0.25, 0.0)
    own = relay_own_shape(log_of(draws(), late), SPEC, NORMAL)
    verdict, why = distribution_verdict(False, True, 0, 0.11, CRIT, 0.0, 0.0, TOL, 0.014, 0.0, own, N)
    assert verdict == "FAIL" and "relay's own delays (its log) fail too" in why


def test_void_when_a_bursty_sender_not_the_relay_bent_the_shape():
    """A third of the datagrams arrive 0.1 ms after the one before (a descheduled sender catching up):
    order-keeping stretches their delays, so all of them together fail; those that kept the gap pass."""
    rng = np.random.default_rng(5)
    bunched = rng.random(N) < 1 / 3
    gaps = np.where(bunched, 100_000, GAP_NS).astype(np.int64)
    delay = draws().copy()
    for k in range(1, N):  # the model's order-keeping: never before the one ahead
        delay[k] = max(delay[k], delay[k - 1] - gaps[k] / 1e6)
    own = relay_own_shape(log_of(delay, np.zeros(N), gaps), SPEC, NORMAL, min_gap_ns=GAP_NS // 2)
    assert own["ks_d"] > CRIT and own["bunched"] == int(bunched[1:].sum())
    verdict, why = distribution_verdict(False, True, 0, own["ks_d"], CRIT, own["lag1"], 0.0, TOL, 0.0, 0.0, own, N)
    assert verdict == "void" and "closer than the row's gap" in why


def test_no_void_without_a_log_for_most_datagrams_or_with_reordering():
    own = relay_own_shape(log_of(draws()[: N // 2], np.zeros(N // 2)), SPEC, NORMAL)
    assert distribution_verdict(False, True, 0, 0.11, CRIT, 0.0, 0.0, TOL, 0.014, 0.0, own, N)[0] == "FAIL"
    assert relay_own_shape(None, SPEC, NORMAL)["n"] == 0
    full = relay_own_shape(log_of(draws(), np.zeros(N)), SPEC, NORMAL)
    assert distribution_verdict(False, True, 2, 0.11, CRIT, 0.0, 0.0, TOL, 0.014, 0.0, full, N)[0] == "FAIL"


def test_the_host_spread_rule_still_voids_and_a_pass_stays_a_pass():
    none = relay_own_shape(None, SPEC, NORMAL)
    assert distribution_verdict(False, True, 0, CRIT + 0.01, CRIT, 0.0, 0.0, TOL, 0.02, 0.0, none, N)[0] == "void"
    assert distribution_verdict(True, True, 0, 0.01, CRIT, 0.0, 0.0, TOL, 0.0, 0.0, none, N) == ("pass", "")
