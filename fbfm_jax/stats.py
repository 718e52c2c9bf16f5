"""Honest statistics for paired closed-loop evaluations (NumPy, host side).

Success rates get Wilson score intervals; paired method comparisons (same
initial states, same noise) get the exact two-sided McNemar test, i.e. a
binomial test on the discordant pairs, as the paper reports (App. E).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["wilson_interval", "mcnemar_exact", "PairedSummary", "paired_summary", "RateSummary", "rate_summary"]


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Args:
      successes: number of successes, 0 <= successes <= n.
      n: number of trials, >= 0 (n = 0 gives the uninformative (0, 1)).
      confidence: two-sided level in (0, 1).
    Returns:
      (low, high) in [0, 1].
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence}")
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n] with n >= 0; got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    z = _normal_quantile(0.5 + confidence / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> tuple[float, int, int]:
    """Exact two-sided McNemar test for paired binary outcomes.

    Args:
      a, b: [n] bool outcomes of two methods on the same n paired episodes.
    Returns:
      (p_value, b_only, a_only): p-value of H0 "equal success", the count of
      pairs where only `b` succeeded and where only `a` succeeded.
    """
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"a and b must be 1-D with equal shapes; got {a.shape} and {b.shape}")
    a_only = int(np.sum(a & ~b))
    b_only = int(np.sum(b & ~a))
    n = a_only + b_only
    if n == 0:
        return 1.0, b_only, a_only
    k = min(a_only, b_only)
    # P(X <= k) for X ~ Binomial(n, 1/2), doubled, in log space for large n.
    log_terms = [_log_comb(n, i) - n * math.log(2.0) for i in range(k + 1)]
    m = max(log_terms)
    tail = math.exp(m) * sum(math.exp(t - m) for t in log_terms)
    return min(1.0, 2.0 * tail), b_only, a_only


class RateSummary(NamedTuple):
    """A success rate with its Wilson interval."""

    successes: int
    n: int
    rate: float
    low: float
    high: float


def rate_summary(success: np.ndarray, confidence: float = 0.95) -> RateSummary:
    """Rate and Wilson interval of a [n] bool array."""
    s = np.asarray(success, bool)
    k, n = int(s.sum()), int(s.size)
    low, high = wilson_interval(k, n, confidence)
    return RateSummary(k, n, k / n if n else float("nan"), low, high)


class PairedSummary(NamedTuple):
    """Paired comparison of method B against method A on the same episodes."""

    rate_a: float
    rate_b: float
    difference: float  # rate_b - rate_a
    b_only: int  # episodes only B solved
    a_only: int  # episodes only A solved
    p_value: float  # exact two-sided McNemar


def paired_summary(a: np.ndarray, b: np.ndarray) -> PairedSummary:
    """Rates, difference and exact McNemar p-value of B vs A."""
    p, b_only, a_only = mcnemar_exact(a, b)
    ra, rb = float(np.mean(a)), float(np.mean(b))
    return PairedSummary(ra, rb, rb - ra, b_only, a_only, p)


def _log_comb(n: int, k: int) -> float:
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def _normal_quantile(q: float) -> float:
    """Inverse standard normal CDF by bisection on math.erf (exact to ~1e-12)."""
    lo, hi = -10.0, 10.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1 + math.erf(mid / math.sqrt(2))) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
