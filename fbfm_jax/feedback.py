"""Versioned feedback state and the rolling causal state target (App. C).

During a wave, encoded observations arrive one transition at a time. They are
kept in causal order in a rolling buffer whose entry 0 is the launch
observation. A state slot's target is installed only once the slot's time has
been reached (its stride offset), from a window of the buffer that ends at that
time; missing left history is padded with the launch observation, and an
observation is never copied forward into a slot that has not been observed.

Installing a slot bumps the version; a duplicate, out-of-range or non-finite
install is rejected and counted, never silently applied ("versioned chunk
context"). The state is a pytree, so a solver evaluation always reads one
consistent (target, mask, version) snapshot: the value of the carry.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["FeedbackState", "feedback_init", "install", "observe", "slot_weights"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FeedbackState:
    """Feedback of one wave: targets Y^Z, which slots are observed, and the stream."""

    target: jax.Array  # [n_slots, d_z]: installed slot targets (zeros where unobserved)
    observed: jax.Array  # [n_slots] bool: slot installed in this wave
    version: jax.Array  # [] int32: number of accepted installs
    rejected: jax.Array  # [] int32: duplicate / out-of-range / non-finite installs
    stream: jax.Array  # [horizon + 1, d_obs_latent]: causal buffer, entry 0 = launch latent
    n_stream: jax.Array  # [] int32: transitions received (entries 1..n_stream are valid)


def feedback_init(launch_latent: jax.Array, n_slots: int, slot_size: int, horizon: int) -> FeedbackState:
    """Empty feedback for a wave launched at `launch_latent` ([d] latent of z_t).

    Args:
      launch_latent: [d] encoded solver-start observation z_t.
      n_slots: number of future state slots in the chunk.
      slot_size: size d_z of one slot's target (window * d for a windowed slot).
      horizon: H, maximum number of transitions in the wave.
    """
    d = launch_latent.shape[-1]
    stream = jnp.zeros((horizon + 1, d), launch_latent.dtype).at[0].set(launch_latent)
    return FeedbackState(
        target=jnp.zeros((n_slots, slot_size), launch_latent.dtype),
        observed=jnp.zeros((n_slots,), bool),
        version=jnp.zeros((), jnp.int32),
        rejected=jnp.zeros((), jnp.int32),
        stream=stream,
        n_stream=jnp.zeros((), jnp.int32),
    )


def install(state: FeedbackState, slot, value: jax.Array) -> FeedbackState:
    """Installs `value` ([d_z]) as the target of `slot`, or rejects and counts it.

    Rejected: `slot` outside [0, n_slots), a slot already installed in this wave
    (duplicate), or a value with a non-finite entry.
    """
    n = state.observed.shape[0]
    slot = jnp.asarray(slot, jnp.int32)
    in_range = (slot >= 0) & (slot < n)
    idx = jnp.clip(slot, 0, n - 1)
    ok = in_range & ~state.observed[idx] & jnp.all(jnp.isfinite(value))
    return dataclasses.replace(
        state,
        target=state.target.at[idx].set(jnp.where(ok, value, state.target[idx])),
        observed=state.observed.at[idx].set(state.observed[idx] | ok),
        version=state.version + ok.astype(jnp.int32),
        rejected=state.rejected + (~ok).astype(jnp.int32),
    )


def observe(state: FeedbackState, latent: jax.Array, offsets: jax.Array, window: int = 1) -> FeedbackState:
    """Appends one transition's latent and installs every slot whose time it reaches.

    Args:
      state: current feedback.
      latent: [d] encoded observation after the next transition.
      offsets: [n_slots] int32 transition count realizing each slot (stride multiples).
      window: number of consecutive stream entries forming one slot target (static);
        the slot target is their concatenation, oldest first, size window * d.
    Returns:
      Feedback with the stream extended and at most the reached slots installed.
    """
    j = state.n_stream + 1
    stream = state.stream.at[jnp.minimum(j, state.stream.shape[0] - 1)].set(latent)
    state = dataclasses.replace(state, stream=stream, n_stream=j)
    reached = offsets == j  # [n_slots]
    # Causal window ending at j; indices below 0 fall back to the launch latent (entry 0).
    idx = jnp.clip(j - window + 1 + jnp.arange(window), 0, None)
    value = stream[idx].reshape(-1)
    # The vectorised form of `install` for every reached slot at once.
    ok = reached & ~state.observed & jnp.all(jnp.isfinite(value))
    return dataclasses.replace(
        state,
        target=jnp.where(ok[:, None], value[None, :], state.target),
        observed=state.observed | ok,
        version=state.version + jnp.sum(ok).astype(jnp.int32),
        rejected=state.rejected + jnp.sum(reached & ~ok).astype(jnp.int32),
    )


def slot_weights(state: FeedbackState, confidence: jax.Array | float = 1.0) -> jax.Array:
    """Per-slot weights of the dynamic state mask: confidence where observed ([n_slots])."""
    return jnp.where(state.observed, jnp.asarray(confidence, jnp.float32), 0.0)
