"""Versioned feedback state and the rolling causal state target (App. C).

During a wave, encoded observations arrive one transition at a time. They are
kept in causal order in a rolling buffer whose entry 0 is the launch
observation. A slot's target is a window of `window` buffer entries spaced by
the encoder stride, ending at the newest transition; missing left history is
padded with the launch observation, and an observation is never copied forward
into a slot whose span has not begun. The target is installed, and refreshed,
only at offsets aligned with the encoder stride inside the slot's span
(offsets[i - 1], offsets[i]]: with DreamZero's three-action stride and a
five-entry window, slot 0 gets [0, 0, 0, 0, 3] after action 3 and
[0, 0, 0, 3, 6] after action 6 (App. C, "Rolling Causal State Target"). The
default stride is the slot's own span: one install, when the slot's time is
reached.

Installing a slot bumps the version; a duplicate, out-of-range or non-finite
install is rejected and counted, never silently applied ("versioned chunk
context"). The state is a pytree, so a solver evaluation always reads one
consistent (target, mask, version) snapshot: the value of the carry.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from fbfm_jax import validation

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
    encoder_stride: jax.Array  # [] int32: transitions between a window's entries; 0: each slot's own span


def feedback_init(launch_latent: jax.Array, n_slots: int, slot_size: int, horizon: int,
                  encoder_stride=0) -> FeedbackState:
    """Empty feedback for a wave launched at `launch_latent` ([d] latent of z_t).

    Args:
      launch_latent: [d] encoded solver-start observation z_t.
      n_slots: number of future state slots in the chunk.
      slot_size: size d_z of one slot's target (window * d for a windowed slot).
      horizon: H, maximum number of transitions in the wave.
      encoder_stride: transitions between the observations of one target window,
        and between the refreshes of a slot's target (traced ok, >= 0); 0 uses
        each slot's span, so a slot is installed once, when its time is reached.
    """
    validation.check_in_range("encoder_stride", encoder_stride, 0, horizon)
    d = launch_latent.shape[-1]
    stream = jnp.zeros((horizon + 1, d), launch_latent.dtype).at[0].set(launch_latent)
    return FeedbackState(
        target=jnp.zeros((n_slots, slot_size), launch_latent.dtype),
        observed=jnp.zeros((n_slots,), bool),
        version=jnp.zeros((), jnp.int32),
        rejected=jnp.zeros((), jnp.int32),
        stream=stream,
        n_stream=jnp.zeros((), jnp.int32),
        encoder_stride=jnp.asarray(encoder_stride, jnp.int32),
    )


def install(state: FeedbackState, slot, value: jax.Array) -> FeedbackState:
    """Installs `value` ([d_z]) as the target of `slot`, or rejects and counts it.

    Rejected: `slot` outside [0, n_slots), a slot already installed in this wave
    (duplicate), or a value with a non-finite entry. (The stride-aligned
    refreshes of a slot's rolling target are `observe`'s, one per transition.)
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
    """Appends one transition's latent and (re)installs every slot due at this transition.

    Slot i spans transitions (offsets[i - 1], offsets[i]] (offsets[-1] = 0). With
    encoder stride e (the slot's span when `state.encoder_stride` is 0) it is due
    at the transitions j of its span with (j - offsets[i - 1]) % e == 0, and at
    j = offsets[i]; its target is then stream[j - (window - 1) e], ...,
    stream[j - e], stream[j], entries before the launch replaced by the launch
    latent. A refresh replaces the slot's earlier target and bumps the version.

    Args:
      state: current feedback.
      latent: [d] encoded observation after the next transition.
      offsets: [n_slots] int32 transition count realizing each slot (increasing).
      window: number of stream entries forming one slot target (static);
        the slot target is their concatenation, oldest first, size window * d.
    Returns:
      Feedback with the stream extended and the due slots installed; a due slot
      whose window holds a non-finite entry keeps its target and is counted in
      `rejected`.
    """
    j = state.n_stream + 1
    stream = state.stream.at[jnp.minimum(j, state.stream.shape[0] - 1)].set(latent)
    state = dataclasses.replace(state, stream=stream, n_stream=j)
    offsets = jnp.asarray(offsets, jnp.int32)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), offsets[:-1]])  # [n_slots]
    stride = jnp.where(state.encoder_stride > 0, state.encoder_stride, jnp.maximum(offsets - start, 1))
    due = (start < j) & (j <= offsets) & (((j - start) % stride == 0) | (j == offsets))  # [n_slots]
    # Causal window ending at j, one entry per stride; indices below 0 fall back to the launch latent (entry 0).
    idx = jnp.clip(j - stride[:, None] * (window - 1 - jnp.arange(window)), 0, None)  # [n_slots, window]
    value = stream[idx].reshape(idx.shape[0], -1)  # [n_slots, window * d]
    ok = due & jnp.all(jnp.isfinite(value), axis=-1)
    return dataclasses.replace(
        state,
        target=jnp.where(ok[:, None], value, state.target),
        observed=state.observed | ok,
        version=state.version + jnp.sum(ok).astype(jnp.int32),
        rejected=state.rejected + jnp.sum(due & ~ok).astype(jnp.int32),
    )


def slot_weights(state: FeedbackState, confidence: jax.Array | float = 1.0) -> jax.Array:
    """Per-slot weights of the dynamic state mask: confidence where observed ([n_slots])."""
    return jnp.where(state.observed, jnp.asarray(confidence, jnp.float32), 0.0)
