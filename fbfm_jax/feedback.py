"""Versioned feedback state and the rolling causal state target (App. C).

During a wave, encoded observations arrive one transition at a time. They are
kept in causal order in a rolling buffer whose entry 0 is the launch
observation. A slot's target is a window of `window` buffer entries ending at
the newest transition; missing left history is padded with the launch
observation, and an observation is never copied forward into a slot whose span
(offsets[i - 1], offsets[i]] has not begun. Two rules, by the encoder stride e:

- e = 0 (the default): the slot is installed once, when its time offsets[i] is
  reached, from the `window` consecutive observations ending there;
- e > 0, the rolling causal target of App. C: the window's entries are e
  transitions apart, and the target is installed and then refreshed at every
  transition of the slot's span that is a multiple of e. With DreamZero's
  three-action stride and a five-entry window slot 0 gets [0, 0, 0, 0, 3] after
  action 3 and [0, 0, 0, 3, 6] after action 6, and nothing at action 8. It
  suits slot encoders that read a causal window (a video latent); a slot that
  is one state at its time (window 1, the shipped models) wants e = 0, since a
  refresh before that time installs an earlier state as its target.

Installing a slot bumps the version; a duplicate, out-of-range or non-finite
install is rejected and counted, never silently applied ("versioned chunk
context"); a refresh (e > 0) is no duplicate: it replaces the slot's target.
The state is a pytree, so a solver evaluation always reads one consistent
(target, mask, version) snapshot: the value of the carry.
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
    rejected: jax.Array  # [] int32: refused installs and refreshes (duplicate / out of range / non-finite)
    stream: jax.Array  # [horizon + 1, d_obs_latent]: causal buffer, entry 0 = launch latent
    n_stream: jax.Array  # [] int32: transitions received (entries 1..n_stream are valid)
    encoder_stride: jax.Array  # [] int32: e of the rolling target (0: one install at the slot's time)


def feedback_init(launch_latent: jax.Array, n_slots: int, slot_size: int, horizon: int,
                  encoder_stride=0) -> FeedbackState:
    """Empty feedback for a wave launched at `launch_latent` ([d] latent of z_t).

    Args:
      launch_latent: [d] encoded solver-start observation z_t.
      n_slots: number of future state slots in the chunk.
      slot_size: size d_z of one slot's target (window * d for a windowed slot).
      horizon: H, maximum number of transitions in the wave.
      encoder_stride: e, transitions between the observations of one target window
        and between the refreshes of a slot's target (traced ok, in [0, horizon]);
        0: a slot is installed once, when its time is reached, from consecutive
        observations.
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
    """Appends one transition's latent and installs (or refreshes) every slot due at this transition.

    After transition j, slot i (span (offsets[i - 1], offsets[i]], offsets[-1] = 0)
    is due at j = offsets[i] when `state.encoder_stride` e is 0, and at every j of
    its span with j % e == 0 when e > 0. Its target is then stream[j - (window - 1) g],
    ..., stream[j - g], stream[j] with g = max(e, 1), entries before the launch
    replaced by the launch latent. With e = 0 a slot already installed is a
    duplicate (rejected); with e > 0 a refresh replaces its target.

    Args:
      state: current feedback.
      latent: [d] encoded observation after the next transition.
      offsets: [n_slots] int32 transition count realizing each slot (increasing,
        at most the horizon).
      window: number of stream entries forming one slot target (static);
        the slot target is their concatenation, oldest first, size window * d.
    Returns:
      Feedback with the stream extended and the due slots installed; a due slot
      whose window holds a non-finite entry (or, e = 0, that is already installed)
      keeps its target and is counted once in `rejected`.
    """
    j = state.n_stream + 1
    horizon = state.stream.shape[0] - 1
    stream = state.stream.at[jnp.minimum(j, horizon)].set(latent)
    state = dataclasses.replace(state, stream=stream, n_stream=j)
    offsets = jnp.asarray(offsets, jnp.int32)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), offsets[:-1]])  # [n_slots]
    e = state.encoder_stride
    rolling = e > 0
    aligned = jnp.where(rolling, j % jnp.maximum(e, 1) == 0, j == offsets)  # [n_slots]
    due = (start < j) & (j <= offsets) & aligned & (j <= horizon)
    # Causal window ending at j, one entry every g transitions; indices below 0 fall back to the launch latent.
    idx = jnp.clip(j - jnp.maximum(e, 1) * (window - 1 - jnp.arange(window)), 0, None)  # [window]
    value = stream[idx].reshape(-1)
    ok = due & (rolling | ~state.observed) & jnp.all(jnp.isfinite(value))
    return dataclasses.replace(
        state,
        target=jnp.where(ok[:, None], value[None, :], state.target),
        observed=state.observed | ok,
        version=state.version + jnp.sum(ok).astype(jnp.int32),
        rejected=state.rejected + jnp.sum(due & ~ok).astype(jnp.int32),
    )


def slot_weights(state: FeedbackState, confidence: jax.Array | float = 1.0) -> jax.Array:
    """Per-slot weights of the dynamic state mask: confidence where observed ([n_slots])."""
    return jnp.where(state.observed, jnp.asarray(confidence, jnp.float32), 0.0)
