"""How a model reads the task condition: as given, or as a queue of goals; and the observed-window length.

A push_sequence condition holds two goals [g_A; g_B] for the whole episode,
and which of them is active depends on the stage flag (the last latent
coordinate, +1 once goal A has been reached). A model that reads the raw pair
must route the stage bit into a choice between two halves of one task token;
the diagnosis of the stage-4 joint model (`benchmarks/diagnose_push_sequence.py`,
results/diagnose_push_sequence/stage4.json) found goal A reached in 63 of 64
episodes but every failure after it parked the puck a median 0.145 m from
goal B, 0.123 m of it across the A->B line, as if the goal were reached: the
second half of the token is read imprecisely.

`goal_queue` hands the model the condition as "the goal now, then the next
goal": before the stage flag is set [g_A; g_B] (unchanged), after it
[g_B; g_B]. The active goal is then always the first half, so the skill that
brings the puck to goal A is the one that brings it to goal B. The map is a
deterministic function of the condition and the current latent z_t, applied in
environment units before normalisation, by the training windows and by the
policy alike, so nothing outside the model changes.

An observation-conditioned model (``WAMConfig.observe_max`` > 0) also reads
o, the number of leading chunk steps whose states the sampler will observe
while it generates the chunk (the delay d under state feedback; 0 for a
synchronous chunk and for methods that observe nothing): `with_observed`
appends o / observe_max to the normalised condition, the same way for the
training windows (o from the data's observed windows, sim.data) and the
policy (o from `fbfm_jax.rollout.Condition.observed`). Told o = 0 the model
generates the calm chunks it was trained on; told o > 0 it may expect an
event in those steps, which the state feedback then pins to what happened.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

CONDITION_MAPS = ("identity", "goal_queue")


def check(name: str, d_z: int, d_c: int) -> None:
    """Raises if `name` is unknown or does not fit the latent and condition sizes."""
    if name not in CONDITION_MAPS:
        raise ValueError(f"condition_map must be one of {CONDITION_MAPS}; got {name!r}")
    if name == "goal_queue" and (d_c < 2 or d_c % 2 or d_z < 1):
        raise ValueError(f"condition_map 'goal_queue' needs an even d_c >= 2 (two goals) and a stage latent; "
                         f"got d_c={d_c}, d_z={d_z}")


def with_observed(task: jax.Array, observed, observe_max: int) -> jax.Array:
    """The network's task input: `task` [..., d_c] and, if `observe_max` > 0, o / observe_max [..., 1] after it.

    `observed` is o, [...] (int or float; None counts as 0), broadcast against task's leading axes.
    """
    if not observe_max:
        return task
    o = jnp.zeros(task.shape[:-1]) if observed is None else jnp.asarray(observed, jnp.float32)
    o = jnp.broadcast_to(o / observe_max, task.shape[:-1])[..., None].astype(task.dtype)
    return jnp.concatenate([task, o], axis=-1)


def apply(name: str, condition: jax.Array, z_t: jax.Array) -> jax.Array:
    """The condition the model sees, in environment units.

    Args:
      name: one of CONDITION_MAPS (static).
      condition: [..., d_c] task condition as the environment gives it.
      z_t: [..., d_z] current latent (un-normalised); for `goal_queue` its last
        coordinate is the stage flag in {-1, +1}.
    Returns:
      [..., d_c] the mapped condition.
    """
    if name == "identity":
        return condition
    if name == "goal_queue":
        k = condition.shape[-1] // 2
        second = condition[..., k:]
        done = (z_t[..., -1] > 0.0)[..., None]
        return jnp.where(done, jnp.concatenate([second, second], axis=-1), condition)
    raise ValueError(f"condition_map must be one of {CONDITION_MAPS}; got {name!r}")
