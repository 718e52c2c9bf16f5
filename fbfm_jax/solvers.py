"""ODE solvers for flow sampling behind one step interface (eq. flow-matching-euler).

A solver is a frozen dataclass (static: hashable, closed over by `jit`) with

    init(x) -> state
    update(state, x, v_used, v_native, h) -> (x_next, state)

`v_used` is the velocity that moves the sample (the guided one, or the native
one when guidance is off or rejected); `v_native` is the model's own velocity.
Multistep solvers keep only native velocities in their history, so guidance
never propagates through the solver's memory (App. C: the cache "never stores
or recursively propagates" the guided field).

Native evaluations may be skipped: `native_schedule` marks which solver steps
evaluate the model; at the others the samplers reuse the latest native
velocity and endpoint Jacobian (DreamZero's rule).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "Euler",
    "AdamsBashforth2",
    "AB2State",
    "SOLVERS",
    "make_solver",
    "flow_times",
    "native_schedule",
]

PyTree = Any


class EulerState(NamedTuple):
    """Euler keeps no history."""


@dataclasses.dataclass(frozen=True)
class Euler:
    """Forward Euler: X^{k+1} = X^k + h v (eq. flow-matching-euler)."""

    def init(self, x: PyTree) -> EulerState:
        del x
        return EulerState()

    def update(self, state, x, v_used, v_native, h):
        del v_native
        return jax.tree.map(lambda xi, vi: xi + h * vi, x, v_used), state


class AB2State(NamedTuple):
    """History of the two-step Adams-Bashforth solver."""

    v_prev: PyTree  # like x: native velocity of the previous step
    h_prev: jax.Array  # []: previous step size
    started: jax.Array  # [] bool: whether v_prev holds a real evaluation


@dataclasses.dataclass(frozen=True)
class AdamsBashforth2:
    """Variable-step two-step Adams-Bashforth on native history.

    X^{k+1} = X^k + h [(1 + r/2) v_used^k - (r/2) v_native^{k-1}],  r = h / h_prev,
    and Euler at the first step. Only `v_native` enters the history.
    """

    def init(self, x: PyTree) -> AB2State:
        return AB2State(
            v_prev=jax.tree.map(jnp.zeros_like, x),
            h_prev=jnp.ones((), jnp.float32),
            started=jnp.zeros((), bool),
        )

    def update(self, state: AB2State, x, v_used, v_native, h):
        r = jnp.where(state.started, h / state.h_prev, 0.0)
        x_next = jax.tree.map(
            lambda xi, vu, vp: xi + h * ((1.0 + 0.5 * r) * vu - 0.5 * r * vp), x, v_used, state.v_prev
        )
        new_state = AB2State(v_prev=v_native, h_prev=jnp.asarray(h, jnp.float32), started=jnp.ones((), bool))
        return x_next, new_state


SOLVERS = {"euler": Euler, "ab2": AdamsBashforth2}


def make_solver(name: str):
    """Solver by name ("euler" or "ab2")."""
    if name not in SOLVERS:
        raise ValueError(f"solver must be one of {tuple(SOLVERS)}; got {name!r}")
    return SOLVERS[name]()


def flow_times(num_steps: int, shift: float = 1.0) -> jax.Array:
    """Flow times 0 = tau_0 < ... < tau_K = 1 ([K + 1] float32).

    `shift` > 1 spends more steps near the noise end, via tau -> tau / (shift - (shift - 1) tau)
    applied to a uniform grid (the time-shift used by rectified-flow samplers); 1 is uniform.
    """
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a Python int >= 1; got {num_steps!r}")
    if not shift > 0:
        raise ValueError(f"shift must be > 0; got {shift!r}")
    u = jnp.linspace(0.0, 1.0, num_steps + 1, dtype=jnp.float32)
    return u / (shift - (shift - 1.0) * u)


def native_schedule(num_steps: int, num_native: int) -> jax.Array:
    """Which solver steps evaluate the model: `num_native` evenly spaced, the first always.

    16 solver steps with 8 native evaluations gives [T, F, T, F, ...] (DreamZero's
    DiT cache schedule). Returns [num_steps] bool.
    """
    if not 1 <= num_native <= num_steps:
        raise ValueError(f"num_native must lie in [1, num_steps={num_steps}]; got {num_native}")
    k = jnp.arange(num_steps)
    # Step k evaluates when it starts a new block of num_steps / num_native steps.
    block = (k * num_native) // num_steps
    prev = ((k - 1) * num_native) // num_steps
    return (k == 0) | (block != prev)
