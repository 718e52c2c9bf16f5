"""Closed-loop rollouts of a policy in a task, as one ``lax.scan`` (jittable, vmappable).

The executed action can be perturbed by time-correlated Gaussian noise (an
AR(1) process) while the policy's clean action is recorded as the label: this
is how demonstrations with recoveries are generated (see ``sim.data``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from sim.env import MjxTask, State

Policy = Callable[[State], jax.Array]


@dataclasses.dataclass(frozen=True)
class ActionNoise:
    """AR(1) Gaussian noise on executed actions.

    ``n_t = rho * n_{t-1} + sqrt(1 - rho^2) * std * eps_t`` so the stationary
    std is ``std`` and the correlation time is about ``1 / (1 - rho)`` steps.
    """

    std: float = 0.0
    correlation: float = 0.0


def rollout(
    env: MjxTask,
    policy: Policy,
    state: State,
    noise_key: jax.Array | None = None,
    noise: ActionNoise = ActionNoise(),
    num_steps: int | None = None,
    action_delay: int = 0,
) -> dict[str, jax.Array]:
    """Run ``policy`` closed-loop from ``state`` for ``num_steps`` control steps.

    Args:
      env: the task.
      policy: jittable ``State -> action [d_a]`` (the clean label).
      state: the starting State (usually ``env.reset(key)``).
      noise_key: PRNG key for the action noise (ignored when ``noise.std == 0``).
      noise: executed-action noise.
      num_steps: steps to run (default: the episode length).
      action_delay: execute the action computed ``action_delay`` steps earlier
        (zeros until then): a feedback delay, to measure how much the world
        moves during an inference delay.
    Returns:
      dict with ``obs`` [T+1, d_obs] (obs[0] = ``state.obs``), ``action`` [T, d_a]
      (executed, clipped to [-1, 1]), ``label`` [T, d_a] (the policy's action at
      obs[t]), ``reward`` [T], ``success`` [T+1] (latched metric) and
      ``final_state`` (the State after T steps).
    """
    steps = env.episode_length if num_steps is None else num_steps
    key = jax.random.PRNGKey(0) if noise_key is None else noise_key
    d_a = env.action_size
    scale = jnp.sqrt(1.0 - noise.correlation**2) * noise.std

    def body(carry, step_key):
        current, previous_noise, queue = carry
        label = policy(current).astype(jnp.float32)
        queue = jnp.concatenate([queue, label[None]])  # [action_delay + 1, d_a]
        eps = jax.random.normal(step_key, (d_a,))
        action_noise = noise.correlation * previous_noise + scale * eps
        executed = jnp.clip(queue[0] + action_noise, -1.0, 1.0)
        following = env.step(current, executed)
        record = {
            "obs": following.obs,
            "action": executed,
            "label": label,
            "reward": following.reward,
            "success": following.metrics["success"],
        }
        return (following, action_noise, queue[1:]), record

    # The first noise sample is drawn at the stationary std.
    first_key, scan_key = jax.random.split(key)
    initial_noise = noise.std * jax.random.normal(first_key, (d_a,))
    initial_queue = jnp.zeros((action_delay, d_a), jnp.float32)
    (final, _, _), records = jax.lax.scan(
        body, (state, initial_noise, initial_queue), jax.random.split(scan_key, steps)
    )
    records["obs"] = jnp.concatenate([state.obs[None], records["obs"]], axis=0)
    records["success"] = jnp.concatenate([state.metrics["success"][None], records["success"]])
    records["final_state"] = final
    return records
