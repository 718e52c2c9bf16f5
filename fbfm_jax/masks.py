"""Masks W as traced arrays: action overlap, dynamic state mask, joint blocks, modes.

All functions take traced integers (delay, end, solver step) and return arrays
of static shape, so changing a delay or a release time never recompiles.
Shapes: `horizon` H actions of size d_a; `n_slots` future state slots of size d_z.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from fbfm_jax import validation

__all__ = [
    "Mode",
    "MODES",
    "PREFIX_SCHEDULES",
    "ModeGates",
    "mode_gates",
    "prefix_weights",
    "prefix_weights_coded",
    "schedule_code",
    "action_weights",
    "state_weights",
    "JointChunk",
    "joint_weights",
    "active_count",
]


class Mode(enum.IntEnum):
    """The three modes of one code path; they differ only in masks (App. C)."""

    NONE = 0  # both masks zero: the native sampler
    RTC = 1  # previous-action mask only
    FBFM = 2  # previous-action mask and dynamic state mask


MODES = tuple(m.name for m in Mode)
PREFIX_SCHEDULES = ("zeros", "ones", "linear", "exp")


class ModeGates(NamedTuple):
    """Multipliers of the action and state masks for a (traced) mode."""

    action: jax.Array  # []: 1.0 in RTC and FBFM, else 0.0
    state: jax.Array  # []: 1.0 in FBFM, else 0.0


def mode_gates(mode: jax.Array | int) -> ModeGates:
    """Gates for `mode` (an int or traced int32 holding a `Mode` value)."""
    validation.check_in_range("mode", mode, 0, len(Mode) - 1)
    mode = jnp.asarray(mode, jnp.int32)
    return ModeGates(
        action=(mode >= Mode.RTC).astype(jnp.float32),
        state=(mode == Mode.FBFM).astype(jnp.float32),
    )


def schedule_code(schedule: str) -> int:
    """Integer code of a prefix schedule, for passing the schedule as traced data."""
    validation.check_choice("schedule", schedule, PREFIX_SCHEDULES)
    return PREFIX_SCHEDULES.index(schedule)


def prefix_weights_coded(delay, end, horizon: int, code) -> jax.Array:
    """`prefix_weights` with the schedule as a (traced) integer code.

    Returns:
      [horizon] float32 weights.
    """
    i = jnp.arange(horizon)
    delay = jnp.asarray(delay, jnp.int32)
    end = jnp.maximum(jnp.asarray(end, jnp.int32), delay)
    # RTC's ramp: 1 before `delay`, (end - i) / (end - delay + 1) inside, 0 from `end` on.
    ramp = jnp.clip((end - i) / (end - delay + 1.0), 0.0, 1.0)
    ramp = jnp.where(i < delay, 1.0, jnp.where(i >= end, 0.0, ramp))
    # Committed steps keep weight exactly 1 (expm1(1) / (e - 1) rounds below 1 in float32).
    expo = jnp.where(i < delay, 1.0, ramp * jnp.expm1(ramp) / (math.e - 1.0))
    hard = (i < delay).astype(jnp.float32)
    ones = (i < end).astype(jnp.float32)
    code = jnp.asarray(code, jnp.int32)
    return jnp.select([code == 0, code == 1, code == 2], [hard, ones, ramp], expo).astype(jnp.float32)


def prefix_weights(delay, end, horizon: int, schedule: str) -> jax.Array:
    """RTC's soft prefix over a chunk of `horizon` steps.

    Weight 1 before `delay`, a ramp towards 0 on [delay, end), and 0 from `end` on.
    Schedules: "zeros" (RTC's hard prefix: 1 on the `delay` committed steps only),
    "ones" (1 on the whole aligned overlap [0, end): eq. hard-overlap-action-mask,
    whose support is the overlap "independently of the current execution pointer"),
    "linear" (the ramp w), "exp" (w * expm1(w) / (e - 1)). "zeros" and "ones"
    coincide when `end == delay` (d = H - s, both of the paper's settings).

    Args:
      delay: number of committed actions executed during generation; int, may be traced.
      end: end of the overlap with the previous chunk (exclusive), `horizon - s`
        for execution horizon s; int, may be traced; `delay <= end <= horizon`.
      horizon: chunk length H (static).
      schedule: one of PREFIX_SCHEDULES.
    Returns:
      [horizon] float32 weights in [0, 1].
    """
    validation.check_choice("schedule", schedule, PREFIX_SCHEDULES)
    validation.check_in_range("delay", delay, 0, horizon)
    validation.check_in_range("end", end, 0, horizon)
    d, e = validation.concrete_value(delay), validation.concrete_value(end)
    if d is not None and e is not None and (e < d).any():
        raise ValueError(f"end must lie in [delay, horizon] = [{d.tolist()}, {horizon}]; got {e.tolist()}")
    return prefix_weights_coded(delay, end, horizon, schedule_code(schedule))


def action_weights(delay, execution, horizon: int, schedule: str | int = "zeros") -> jax.Array:
    """Previous-action weights W^A for the new chunk (eq. general-action-weight).

    The previous chunk overlaps the new one on its first `horizon - execution`
    steps; `delay` of those are committed (they execute during generation).

    Args:
      delay: int (traced ok), in [0, horizon].
      execution: execution horizon s (traced ok), in [delay, horizon - delay].
      horizon: H (static).
      schedule: prefix schedule name or its integer code (traced ok).
    Returns:
      [horizon] float32 weights; broadcast with `[:, None]` over d_a.
    """
    validation.check_delay_and_execution(delay, execution, horizon)
    code = schedule_code(schedule) if isinstance(schedule, str) else schedule
    end = horizon - jnp.asarray(execution, jnp.int32)
    return prefix_weights_coded(delay, end, horizon, code)


def state_weights(release_steps: jax.Array, k, confidence: jax.Array | float = 1.0) -> jax.Array:
    """Dynamic state mask at solver evaluation k (eq. dynamic-state-mask).

    Slot i is observed at evaluation k iff its release step is <= k; its weight
    is then its confidence in [0, 1] (1 for hard inpainting), else 0.

    Args:
      release_steps: [n_slots] int32, first evaluation that sees slot i (a value
        larger than the number of evaluations means never).
      k: solver evaluation index (traced ok).
      confidence: [n_slots] or scalar weights in [0, 1].
    Returns:
      [n_slots] float32 weights; broadcast with `[:, None]` over d_z.
    """
    validation.check_unit_interval("confidence", confidence)
    observed = jnp.asarray(release_steps) <= jnp.asarray(k)
    return jnp.where(observed, jnp.asarray(confidence, jnp.float32), 0.0).astype(jnp.float32)


class JointChunk(NamedTuple):
    """A joint state-action chunk X = [Z; A] (eq. joint-wam-chunk), as a pytree."""

    z: jax.Array  # [n_slots, d_z]: future latent state slots
    a: jax.Array  # [H, d_a]: actions


def joint_weights(state_w: jax.Array, action_w: jax.Array, d_z: int, d_a: int) -> JointChunk:
    """The block-diagonal joint mask W^X = blkdiag(W^Z, W^A) (eq. joint-feedback-mask).

    Args:
      state_w: [n_slots] per-slot state weights.
      action_w: [H] per-step action weights.
    Returns:
      JointChunk(z=[n_slots, d_z], a=[H, d_a]) of weights.
    """
    return JointChunk(
        z=jnp.broadcast_to(state_w[:, None], state_w.shape + (d_z,)),
        a=jnp.broadcast_to(action_w[:, None], action_w.shape + (d_a,)),
    )


def active_count(weight: jax.Array) -> jax.Array:
    """Number of active (nonzero-weight) scalar coordinates, as float32."""
    return jnp.sum(jnp.asarray(weight) != 0).astype(jnp.float32)
