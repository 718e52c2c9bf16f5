"""Closed-loop rollouts of a policy in a task, as one ``lax.scan`` (jittable, vmappable).

The executed action can be perturbed by time-correlated Gaussian noise (an
AR(1) process) while the policy's clean action is recorded as the label: this
is how demonstrations with recoveries are generated (see ``sim.data``).

``Forks`` launch side rollouts from the visited states every few steps and
record them without executing them: the self-consistent training chunks of
``sim.data`` (a chunk's states are the consequences of that chunk's actions).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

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


@dataclasses.dataclass(frozen=True)
class Forks:
    """Side rollouts from the visited states, every ``every`` control steps (t = 0, every, 2 every, ...).

    ``run(state, carry, key) -> (carry, record)`` is called at those steps with
    the current (pre-action) State; its ``carry`` passes from one fork to the
    next (e.g. the previous fork's plan) and starts as ``init``. The forks
    never change the main trajectory: it is bitwise the one without forks.
    """

    every: int
    run: Callable[[State, Any, jax.Array], tuple[Any, Any]]
    init: Any


def rollout(
    env: MjxTask,
    policy: Policy,
    state: State,
    noise_key: jax.Array | None = None,
    noise: ActionNoise = ActionNoise(),
    num_steps: int | None = None,
    action_delay: int = 0,
    forks: Forks | None = None,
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
      forks: side rollouts to record (their keys are folded from ``noise_key``,
        so the main trajectory's noise is the same with and without them).
    Returns:
      dict with ``obs`` [T+1, d_obs] (obs[0] = ``state.obs``), ``action`` [T, d_a]
      (executed, clipped to [-1, 1]), ``label`` [T, d_a] (the policy's action at
      obs[t]), ``reward`` [T], ``success`` [T+1] (latched metric) and
      ``final_state`` (the State after T steps); with ``forks``, also ``fork``:
      the forks' records stacked over the fork steps ``[ceil(T / every), ...]``.
    """
    steps = env.episode_length if num_steps is None else num_steps
    key = jax.random.PRNGKey(0) if noise_key is None else noise_key
    d_a = env.action_size
    scale = jnp.sqrt(1.0 - noise.correlation**2) * noise.std

    def launch(current, fork_carry, step_key, t):
        if forks is None:
            return fork_carry, None
        fork_key = jax.random.fold_in(step_key, 1)
        shapes = jax.eval_shape(forks.run, current, fork_carry, fork_key)
        # t is the scan index, the same for every vmapped episode: the cond stays a branch under vmap, so the
        # fork's H steps are simulated only at fork steps.
        return jax.lax.cond(
            t % forks.every == 0,
            lambda: forks.run(current, fork_carry, fork_key),
            lambda: (fork_carry, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes[1])),
        )

    def body(carry, inputs):
        current, previous_noise, queue, fork_carry = carry
        step_key, t = inputs
        fork_carry, fork_record = launch(current, fork_carry, step_key, t)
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
            "fork": fork_record,
        }
        return (following, action_noise, queue[1:], fork_carry), record

    # The first noise sample is drawn at the stationary std.
    first_key, scan_key = jax.random.split(key)
    initial_noise = noise.std * jax.random.normal(first_key, (d_a,))
    initial_queue = jnp.zeros((action_delay, d_a), jnp.float32)
    fork_init = None if forks is None else forks.init
    (final, _, _, _), records = jax.lax.scan(
        body,
        (state, initial_noise, initial_queue, fork_init),
        (jax.random.split(scan_key, steps), jnp.arange(steps)),
    )
    if forks is None:
        records.pop("fork")
    else:
        records["fork"] = jax.tree.map(lambda x: x[:: forks.every], records["fork"])
    records["obs"] = jnp.concatenate([state.obs[None], records["obs"]], axis=0)
    records["success"] = jnp.concatenate([state.metrics["success"][None], records["success"]])
    records["final_state"] = final
    return records
