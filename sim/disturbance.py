"""Velocity-kick disturbances: sampled once per episode at reset, applied at one control step.

A disturbance is an instantaneous change of an object's planar velocity
(an impulse divided by its mass) at the start of control step
``disturb_time``; ``disturb_time = -1`` means the episode has none. Both the
time and the velocity change live in ``State.info``, so a rollout with the
disturbance removed is the same compiled program with ``disturb_time = -1``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sim import validation
from sim.mjx_import import mjx

NO_DISTURBANCE = -1


def validate(config) -> None:
    """Check the shared disturbance fields of a task config.

    Args:
      config: a task config with ``disturb_prob``, ``disturb_magnitude``,
        ``disturb_window`` and ``episode_length``.
    """
    validation.check_range("disturb_prob", config.disturb_prob, 0.0, 1.0)
    validation.check_nonnegative("disturb_magnitude", config.disturb_magnitude)
    validation.check_window("disturb_window", config.disturb_window, config.episode_length)


def sample(key: jax.Array, config) -> dict[str, jax.Array]:
    """Draw this episode's disturbance.

    The three random parts use separate sub-keys, so switching the probability
    between 0 and 1 with the same key changes only whether the kick happens,
    never its time or direction.

    Args:
      key: PRNG key.
      config: task config (see ``validate``).
    Returns:
      ``{"disturb_time": int32 [] (-1 if none), "disturb_velocity": float32 [2]}``.
    """
    active_key, time_key, angle_key = jax.random.split(key, 3)
    active = jax.random.bernoulli(active_key, config.disturb_prob)
    start, end = config.disturb_window
    time = jax.random.randint(time_key, (), start, end, dtype=jnp.int32)
    return {
        "disturb_time": jnp.where(active, time, NO_DISTURBANCE).astype(jnp.int32),
        "disturb_velocity": kick_velocity(angle_key, config.disturb_magnitude),
    }


def kick_velocity(key: jax.Array, magnitude: float) -> jax.Array:
    """A velocity change of `magnitude` in a uniformly drawn planar direction: float32 [2]."""
    angle = jax.random.uniform(key, (), minval=-jnp.pi, maxval=jnp.pi)
    return (magnitude * jnp.stack([jnp.cos(angle), jnp.sin(angle)])).astype(jnp.float32)


def rescheduled(info: dict, key: jax.Array, within: int, magnitude: float, prob: float | jax.Array = 1.0) -> dict:
    """``info`` whose disturbance is, at probability ``prob``, replaced by a kick of its own.

    The kick fires at control step ``info["step"] + k``, k ~ U{0..within-1}, with ``magnitude`` in a uniform
    direction: a fork (sim.data) or a launch (fbfm coupling) whose first ``within`` steps hold a kick, which
    the states realised in those steps reveal. Without the replacement, ``info`` is returned unchanged.
    """
    active_key, time_key, angle_key = jax.random.split(key, 3)
    active = jax.random.bernoulli(active_key, prob)
    time = info["step"] + jax.random.randint(time_key, (), 0, within)
    velocity = kick_velocity(angle_key, magnitude)
    info = dict(info)
    info["disturb_time"] = jnp.where(active, time, info["disturb_time"]).astype(info["disturb_time"].dtype)
    info["disturb_velocity"] = jnp.where(active, velocity, info["disturb_velocity"]).astype(
        info["disturb_velocity"].dtype)
    return info


def without_future_kick(info: dict) -> dict:
    """``info`` with the kick removed if it is still to come (``disturb_time >= step``).

    What a simulator copy that cannot foresee the episode's kick runs on: a calm fork (sim.data) or a kick-blind
    planner (benchmarks.measure_experts). A kick already past stays in the record; it changes nothing ahead.
    """
    info = dict(info)
    ahead = info["disturb_time"] >= info["step"]
    info["disturb_time"] = jnp.where(ahead, NO_DISTURBANCE, info["disturb_time"]).astype(info["disturb_time"].dtype)
    return info


def apply(data: mjx.Data, info: dict, dofs: tuple[int, int]) -> mjx.Data:
    """Add the episode's velocity kick to ``qvel[dofs]`` if this is the disturbance step.

    Args:
      data: physics state before this control step's substeps.
      info: ``State.info`` with ``step``, ``disturb_time``, ``disturb_velocity``.
      dofs: the two velocity indices (x, y) of the disturbed object.
    Returns:
      ``data`` with the kick added (unchanged on every other step).
    """
    fire = info["step"] == info["disturb_time"]
    kick = jnp.where(fire, info["disturb_velocity"], jnp.zeros_like(info["disturb_velocity"]))
    return data.replace(qvel=data.qvel.at[jnp.asarray(dofs)].add(kick))
