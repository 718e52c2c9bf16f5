"""The pseudo-asynchronous clock as data (Section 4.2, App. C).

A wave solves the next chunk with K solver evaluations while `delay` committed
actions of the previous chunk execute. The clock says how many of those
transitions have happened before each evaluation:

    released[k] = number of transitions executed before evaluation k, k < K
    released[K] = delay (all of them, before the chunk hand-off)

It is a traced int32 array, non-decreasing, so a new schedule (a new delay, a
different release rate) never recompiles. Feedback from transition j reaches
exactly the evaluations k with released[k] > j (eq. dynamic-feedback-set).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import validation

__all__ = ["CLOCKS", "lockstep_clock", "uniform_clock", "block_clock", "custom_clock", "slot_offsets",
           "slot_release_steps"]


def lockstep_clock(num_evals: int, delay) -> jax.Array:
    """Evaluation k runs once floor(k * delay / K) + 1 transitions are observed (DreamZero's clock).

    The first evaluation already sees one transition and the last sees all
    `delay` (8 native evaluations over 8 actions gives released = [1, 2, ..., 8]).

    Args:
      num_evals: K, static.
      delay: transitions in the wave (traced ok), >= 0.
    Returns:
      [K + 1] int32 released counts.
    """
    _check(num_evals, delay)
    k = jnp.arange(num_evals + 1)
    delay = jnp.asarray(delay, jnp.int32)
    released = jnp.minimum(delay, (k * delay) // num_evals + 1)
    released = jnp.where(delay > 0, released, 0)
    return released.at[num_evals].set(delay).astype(jnp.int32)


def uniform_clock(num_evals: int, delay) -> jax.Array:
    """Solver and environment run at constant rates over the same interval.

    Evaluation k starts at time k / K of the wave, when floor(k * delay / K)
    transitions have finished: the first evaluation sees none, and the last
    transition arrives only after the solve (at the hand-off). Unlike
    `block_clock` no transition leads its evaluations.

    Returns:
      [K + 1] int32 released counts.
    """
    _check(num_evals, delay)
    k = jnp.arange(num_evals + 1)
    delay = jnp.asarray(delay, jnp.int32)
    return ((k * delay) // num_evals).astype(jnp.int32)


def block_clock(num_evals: int, delay) -> jax.Array:
    """Each transition releases the next even block of evaluations (LingBot-VA's clock, App. C).

    Transition j (1-based) releases evaluations floor((j - 1) K / delay) to
    floor(j K / delay) - 1, so evaluation k sees released[k] = ceil((k + 1) delay / K)
    transitions. For LingBot-VA's 26 video evaluations over 16 transitions the
    first 15 transitions release 24 evaluations and the 16th the last two, so
    the 16th transition reaches evaluation 24, LingBot-VA's last numerical video
    update (its 26th call only refreshes a cache). It
    equals `lockstep_clock` when K is a multiple of `delay`; otherwise each
    evaluation sees at least as many transitions as under the lockstep clock.

    Returns:
      [K + 1] int32 released counts.
    """
    _check(num_evals, delay)
    k = jnp.arange(num_evals + 1)
    delay = jnp.asarray(delay, jnp.int32)
    # ceil(a / K) for a >= 0 in integers: (a + K - 1) // K.
    released = jnp.minimum(delay, ((k + 1) * delay + num_evals - 1) // num_evals)
    return released.at[num_evals].set(delay).astype(jnp.int32)


# The named clocks of `RolloutSpec.clock` and the apps' `--clock`.
CLOCKS = {"lockstep": lockstep_clock, "uniform": uniform_clock, "block": block_clock}


def custom_clock(released, delay) -> jax.Array:
    """Validates a user schedule of released counts ([K + 1], non-decreasing, ends at delay)."""
    released = jnp.asarray(released, jnp.int32)
    if released.ndim != 1 or released.shape[0] < 2:
        raise ValueError(f"released must have shape [num_evals + 1] with num_evals >= 1; got {released.shape}")
    r, d = validation.concrete_value(released), validation.concrete_value(delay)
    if r is not None:
        if np.any(np.diff(r) < 0) or r[0] < 0:
            raise ValueError(f"released must be non-negative and non-decreasing; got {r.tolist()}")
        if d is not None and (r[-1] != d or np.any(r > d)):
            raise ValueError(f"released must end at delay={int(d)} and never exceed it; got {r.tolist()}")
    return released


def slot_offsets(n_slots: int, state_stride: int) -> jax.Array:
    """Transition count at which slot i is realized: (i + 1) * stride ([n_slots] int32)."""
    return (jnp.arange(n_slots, dtype=jnp.int32) + 1) * state_stride


def slot_release_steps(released: jax.Array, offsets: jax.Array) -> jax.Array:
    """First solver evaluation that sees slot i; K means "after the solve" (never seen).

    Args:
      released: [K + 1] clock.
      offsets: [n_slots] transitions needed to realize each slot.
    Returns:
      [n_slots] int32 release steps in [0, K + 1]; K + 1 if the wave never realizes it.
    """
    seen = released[None, :] >= offsets[:, None]  # [n_slots, K + 1]
    first = jnp.argmax(seen, axis=1)
    return jnp.where(jnp.any(seen, axis=1), first, released.shape[0]).astype(jnp.int32)


def _check(num_evals: int, delay) -> None:
    if not isinstance(num_evals, (int, np.integer)) or num_evals < 1:
        raise ValueError(f"num_evals must be a Python int >= 1; got {num_evals!r}")
    validation.check_in_range("delay", delay, 0, np.iinfo(np.int32).max)
