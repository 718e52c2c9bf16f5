"""Quantile normalisation of latents, actions and task conditions.

Each coordinate's 1st and 99th percentiles on the training data map to -1 and
+1 (the paper normalises LingBot-VA and DreamZero actions this way). The
statistics live in the checkpoint and the model wrapper applies them, so users
only ever see environment units.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Coordinates that barely vary (a flag that is always 0) keep a unit span.
MIN_SPAN = 1e-3


class Normalizer(NamedTuple):
    """Per-coordinate affine maps [lo, hi] -> [-1, 1]."""

    z_lo: jax.Array  # [d_z]
    z_hi: jax.Array  # [d_z]
    a_lo: jax.Array  # [d_a]
    a_hi: jax.Array  # [d_a]
    c_lo: jax.Array  # [d_c]
    c_hi: jax.Array  # [d_c]

    def z(self, z):
        return _fwd(z, self.z_lo, self.z_hi)

    def z_inv(self, zn):
        return _inv(zn, self.z_lo, self.z_hi)

    def a(self, a):
        return _fwd(a, self.a_lo, self.a_hi)

    def a_inv(self, an):
        return _inv(an, self.a_lo, self.a_hi)

    def c(self, c):
        return _fwd(c, self.c_lo, self.c_hi)

    def to_numpy(self) -> dict:
        return {k: np.asarray(v, np.float32) for k, v in self._asdict().items()}

    @classmethod
    def from_numpy(cls, d: dict) -> Normalizer:
        missing = set(cls._fields) - set(d)
        if missing:
            raise ValueError(f"normalizer is missing {sorted(missing)}")
        return cls(**{k: jnp.asarray(d[k], jnp.float32) for k in cls._fields})


def _span(lo, hi):
    return jnp.where(hi - lo > MIN_SPAN, hi - lo, 2.0)


def _fwd(x, lo, hi):
    span = _span(lo, hi)
    centre = jnp.where(hi - lo > MIN_SPAN, lo + 0.5 * span, 0.5 * (lo + hi))
    return (x - centre) / (0.5 * span)


def _inv(xn, lo, hi):
    span = _span(lo, hi)
    centre = jnp.where(hi - lo > MIN_SPAN, lo + 0.5 * span, 0.5 * (lo + hi))
    return xn * (0.5 * span) + centre


def fit(z: np.ndarray, a: np.ndarray, c: np.ndarray, q: float = 1.0) -> Normalizer:
    """Fits the q-th / (100 - q)-th percentiles of z [..., d_z], a [..., d_a], c [..., d_c]."""

    def qs(x):
        d = np.shape(x)[-1]
        if d == 0 or np.size(x) == 0:  # no actions (world model) or no task condition
            return np.zeros(d, np.float32), np.zeros(d, np.float32)
        x = np.asarray(x, np.float64).reshape(-1, d)
        return np.percentile(x, q, axis=0).astype(np.float32), np.percentile(x, 100 - q, axis=0).astype(np.float32)

    (zl, zh), (al, ah), (cl, ch) = qs(z), qs(a), qs(c)
    return Normalizer(*(jnp.asarray(v) for v in (zl, zh, al, ah, cl, ch)))
