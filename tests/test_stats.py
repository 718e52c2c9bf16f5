"""Tests of Wilson intervals and the exact McNemar test."""

import math
import statistics
from fractions import Fraction

import numpy as np
import pytest

from fbfm_jax import stats


def test_wilson_known_values():
    # 73/100 at 95%: (0.6357, 0.8073) (Wilson score interval, z = 1.95996).
    low, high = stats.wilson_interval(73, 100)
    np.testing.assert_allclose([low, high], [0.6357, 0.8073], atol=5e-4)
    assert stats.wilson_interval(0, 10)[0] < 1e-12 and stats.wilson_interval(10, 10)[1] > 1 - 1e-12
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)


def test_mcnemar_matches_the_paper():
    # App. E: L1-mass gains 21 successes over RMS and loses 7: exact two-sided p = 0.01254.
    a = np.array([True] * 7 + [False] * 21 + [True] * 50)
    b = np.array([False] * 7 + [True] * 21 + [True] * 50)
    p, b_only, a_only = stats.mcnemar_exact(a, b)
    assert (b_only, a_only) == (21, 7)
    np.testing.assert_allclose(p, 0.01254, atol=5e-5)
    assert stats.mcnemar_exact(a, a)[0] == 1.0


def _exact_two_sided(k: int, n: int) -> float:
    """2 P(X <= k), X ~ Binomial(n, 1/2), in exact integer arithmetic, rounded once to float."""
    term, total = 1, 1  # C(n, 0); C(n, i + 1) = C(n, i) (n - i) / (i + 1), exactly
    for i in range(k):
        term = term * (n - i) // (i + 1)
        total += term
    assert term == math.comb(n, k)
    return float(min(Fraction(1), Fraction(2 * total, 2**n)))


def test_mcnemar_large_counts_match_exact_arithmetic():
    rng = np.random.default_rng(0)
    a = rng.random(20000) < 0.5
    b = rng.random(20000) < 0.5
    p, b_only, a_only = stats.mcnemar_exact(a, b)
    assert (b_only, a_only) == (int(np.sum(b & ~a)), int(np.sum(a & ~b))) == (5091, 5036)
    # The library sums lgamma terms in log space: relative error ~1e-12 at n = 10127 (logs of size ~7e3).
    np.testing.assert_allclose(p, _exact_two_sided(5036, 10127), rtol=1e-9)
    # Far in the tail (~5 standard deviations: p ~ 1e-6), where 2^-n alone underflows a float.
    a, b = np.repeat([True, False], [4800, 5300]), np.repeat([False, True], [4800, 5300])
    p, b_only, a_only = stats.mcnemar_exact(a, b)
    assert (b_only, a_only) == (5300, 4800) and 2.0**-10100 == 0.0
    exact = _exact_two_sided(4800, 10100)
    assert 1e-8 < exact < 1e-4
    np.testing.assert_allclose(p, exact, rtol=1e-9)


def test_paired_summary_and_rate():
    s = stats.paired_summary(np.array([1, 0, 1, 0], bool), np.array([1, 1, 1, 0], bool))
    assert s.rate_a == 0.5 and s.rate_b == 0.75 and s.b_only == 1 and s.a_only == 0
    r = stats.rate_summary(np.array([1, 1, 0, 0], bool))
    assert (r.successes, r.n, r.rate) == (2, 4, 0.5)
    # Wilson's bounds are the roots p of n (p_hat - p)^2 = z^2 p (1 - p): (1 + z^2/n) p^2 - (2 p_hat + z^2/n) p
    # + p_hat^2 = 0, z the 97.5 % normal quantile; for 2 of 4, (0.150039..., 0.849961...).
    z2, p_hat, n = statistics.NormalDist().inv_cdf(0.975) ** 2, 0.5, 4
    qa, qb, qc = 1 + z2 / n, -(2 * p_hat + z2 / n), p_hat**2
    disc = math.sqrt(qb * qb - 4 * qa * qc)
    np.testing.assert_allclose([r.low, r.high], [(-qb - disc) / (2 * qa), (-qb + disc) / (2 * qa)], rtol=1e-12)
    np.testing.assert_allclose([r.low, r.high], [0.15003898915214958, 0.8499610108478504], rtol=1e-12)


def test_bad_input():
    with pytest.raises(ValueError, match="successes must lie in"):
        stats.wilson_interval(5, 3)
    with pytest.raises(ValueError, match="confidence must lie in"):
        stats.wilson_interval(1, 3, confidence=1.5)
    with pytest.raises(ValueError, match="1-D with equal shapes"):
        stats.mcnemar_exact(np.ones(3, bool), np.ones(4, bool))
