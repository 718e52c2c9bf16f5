"""The world inside the solver scan: committed actions executed at clock ticks.

Under the pseudo-asynchronous protocol (Section 4.2) the environment does not
wait for a chunk: while the sampler integrates, it executes the committed
overlap actions, and the clock (`Schedule.released`) says how many transitions
have happened before each solver evaluation. Each transition's latent enters
the rolling feedback stream (`feedback.observe`) and installs the state slots
it realizes (App. C). The samplers and the closed loop share this machinery.

A world is one callable `step(state, action) -> (state, latent)` with a pytree
state, so a MuJoCo task, a model of one, or a replayed latent stream
(`replay_world`, the prediction-only use of Section 5.4) plug in alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from fbfm_jax import feedback as fb

__all__ = ["World", "replay_world", "ExecState", "transition", "execute", "Run"]

PyTree = Any


class World(NamedTuple):
    """The environment as a sampler sees it: `step(state, action) -> (state, latent)`."""

    step: Callable[[PyTree, jax.Array], tuple[PyTree, jax.Array]]


def replay_world() -> World:
    """A world that replays precomputed latents: its state is `(latents [D, d], index)`."""

    def step(state, action):
        del action
        latents, j = state
        return (latents, j + 1), latents[jnp.minimum(j, latents.shape[0] - 1)]

    return World(step=step)


class ExecState(NamedTuple):
    """Environment side of the scan carry."""

    world: PyTree  # the world's own state
    feedback: fb.FeedbackState  # feedback received so far in this wave
    done: jax.Array  # [] int32: transitions executed


def transition(world: World, ex: ExecState, action, offsets, window: int) -> tuple[ExecState, jax.Array]:
    """One environment step from `ex` with `action`, its latent observed as feedback; also returns the latent."""
    state, latent = world.step(ex.world, action)
    return ExecState(state, fb.observe(ex.feedback, latent, offsets, window), ex.done + 1), latent


def execute(world: World | None, ex: ExecState, actions, offsets, window: int, upto) -> ExecState:
    """Executes committed actions until `upto` transitions have happened, observing each.

    Args:
      world: the environment (None: nothing happens).
      ex: world state, feedback and the count of transitions done.
      actions: [H, d_a] committed actions in the world's units.
      offsets: [n_slots] slot realization counts; window: slot window (static).
      upto: target count of transitions (traced).
    """
    if world is None:
        return ex
    chex.assert_rank(actions, 2)  # [H, d_a]: one committed action per transition

    def body(e: ExecState) -> ExecState:
        return transition(world, e, actions[jnp.minimum(e.done, actions.shape[0] - 1)], offsets, window)[0]

    return jax.lax.while_loop(lambda e: e.done < upto, body, ex)


class Run(NamedTuple):
    """The execution side bound for one solve (static callables, traced arrays)."""

    world: World | None
    actions: jax.Array | None  # [H, d_a] committed overlap actions, in the world's units
    offsets: jax.Array  # [n_slots] int32
    window: int  # static

    def release(self, ex: ExecState, upto) -> ExecState:
        """Executes until the clock's count `upto` (a no-op once it is reached, or without a world)."""
        return execute(self.world, ex, self.actions, self.offsets, self.window, upto)
