"""Tests of Wilson intervals and the exact McNemar test."""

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


def test_mcnemar_large_counts_are_finite():
    rng = np.random.default_rng(0)
    a = rng.random(20000) < 0.5
    b = rng.random(20000) < 0.5
    p, _, _ = stats.mcnemar_exact(a, b)
    assert 0.0 <= p <= 1.0


def test_paired_summary_and_rate():
    s = stats.paired_summary(np.array([1, 0, 1, 0], bool), np.array([1, 1, 1, 0], bool))
    assert s.rate_a == 0.5 and s.rate_b == 0.75 and s.b_only == 1 and s.a_only == 0
    r = stats.rate_summary(np.array([1, 1, 0, 0], bool))
    assert (r.successes, r.n, r.rate) == (2, 4, 0.5) and r.low < 0.5 < r.high


def test_bad_input():
    with pytest.raises(ValueError, match="successes must lie in"):
        stats.wilson_interval(5, 3)
    with pytest.raises(ValueError, match="confidence must lie in"):
        stats.wilson_interval(1, 3, confidence=1.5)
    with pytest.raises(ValueError, match="1-D with equal shapes"):
        stats.mcnemar_exact(np.ones(3, bool), np.ones(4, bool))
