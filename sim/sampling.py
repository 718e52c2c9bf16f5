"""Jittable initial-state sampling: uniform draws and fixed-size rejection sampling."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

# Rejection sampling draws this many candidates at once and keeps the first
# valid one; with the acceptance rates used by the tasks (> 40 %) the chance
# that none is valid is below 1e-7, and then the last candidate is used.
NUM_CANDIDATES = 32


def uniform_box(key: jax.Array, half_width: float, shape: tuple[int, ...] = ()) -> jax.Array:
    """Points uniform in the square ``[-half_width, half_width]^2``.

    Args:
      key: PRNG key.
      half_width: half side of the square, metres.
      shape: leading batch shape.
    Returns:
      [*shape, 2] float32 points.
    """
    return jax.random.uniform(key, (*shape, 2), minval=-half_width, maxval=half_width)


def first_valid(candidates: jax.Array, valid: jax.Array) -> jax.Array:
    """The first candidate whose flag is set (the last one if none is).

    Args:
      candidates: [K, ...] candidate values.
      valid: [K] bool flags.
    Returns:
      [...] the chosen candidate.
    """
    index = jnp.where(jnp.any(valid), jnp.argmax(valid), valid.shape[0] - 1)
    return candidates[index]


def sample_away_from(
    key: jax.Array,
    half_width: float,
    others: list[jax.Array],
    min_distances: list[float],
) -> jax.Array:
    """A point uniform in the square, at least ``min_distances[i]`` from ``others[i]``.

    Args:
      key: PRNG key.
      half_width: half side of the sampling square, metres.
      others: points [2] to keep away from.
      min_distances: one minimum distance per point in ``others``.
    Returns:
      [2] float32 point.
    """
    candidates = uniform_box(key, half_width, (NUM_CANDIDATES,))
    valid = jnp.ones((NUM_CANDIDATES,), bool)
    for point, distance in zip(others, min_distances, strict=True):
        valid &= jnp.linalg.norm(candidates - point, axis=-1) >= distance
    return first_valid(candidates, valid)


def sample_where(
    key: jax.Array, draw: Callable[[jax.Array], jax.Array], accept: Callable[[jax.Array], jax.Array]
) -> jax.Array:
    """Generic fixed-size rejection sampling.

    Args:
      key: PRNG key.
      draw: key -> one candidate [...]; vmapped over NUM_CANDIDATES keys.
      accept: candidate -> bool []; vmapped likewise.
    Returns:
      [...] the first accepted candidate.
    """
    candidates = jax.vmap(draw)(jax.random.split(key, NUM_CANDIDATES))
    return first_valid(candidates, jax.vmap(accept)(candidates))
