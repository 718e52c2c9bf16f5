"""PID feedback across the solver evaluations of one flow (a law richer than eq. fbfm-guided-field).

The paper's residual is already a proportional law on the endpoint. Write the
masked endpoint error eps = W (Y - x1_hat) (target Y and mask W held between
two evaluations), so that e = P W (Y - x1_hat) = P eps. Along the guided flow
dx/dtau = v + lam J^T u the endpoint x1_hat(x, tau) moves by

    d x1_hat / dtau = d_nat + lam J J^T u,

with d_nat = J v + d_tau x1_hat its drift along the native flow (how the model
alone revises its prediction). Hence, with G = W J J^T (about W near the data
end, where J -> I) and c = lam G P (per coordinate, for diagonal P and G),

- P, the paper (u = e): d eps / dtau = -c eps - W d_nat. The endpoint is pulled
  toward the target at rate c, flow time being the loop's clock. A drift the
  model keeps up (its prior disagreeing with the observation) leaves the
  offset eps = -W d_nat / c: the larger the gain the smaller the offset, which
  is why a gain search keeps raising kp until the loop breaks.
- I (u = e + ki P integral_0^tau eps): at a rest point of the loop the integral
  stops changing, so eps = 0: the integral removes the offset of a constant
  drift without a larger kp. Within one flow (the integral starts at zero for
  every chunk and every stage) it is the residual remembered from earlier
  evaluations: coordinates the proportional term leaves open keep being
  pushed, the more the longer they stay open. The loop becomes second order,
  eps'' + c eps' + c ki eps = 0, and overshoots once ki > c / 4.
- D (u = e + kd P d eps / dtau): in the continuous limit
  d eps / dtau = -c / (1 + c kd) eps, a damper whose rate saturates at 1 / kd.
  The solver differences consecutive evaluations, though: with a backward
  difference over the step h the error obeys
  eps_{k+1} = (1 - c h - c kd) eps_k + c kd eps_{k-1}, whose roots multiply to
  -c kd, so the loop is unstable once c kd > 1. D damps a moderate gain; it
  does not tame an arbitrary one (that is `fbfm_jax.safeguard`'s job).

Discretely, at evaluation k with flow time tau_k and step h_k = tau_{k+1} - tau_k:

    I_k = sum_{j <= k} h_j e_j                          (rectangle rule of integral_0^tau_{k+1} e)
    D_k = P W_k (x1_hat_{k-1} - x1_hat_k) / (tau_k - tau_{k-1}),   D_0 = 0
    u_k = e_k + ki I_k + kd D_k,        v_guided = v + lam J^T u_k.

D_k is the change of the residual between the two evaluations measured under
evaluation k's target and mask ("derivative on measurement"): a slot that the
dynamic state mask (eq. dynamic-state-mask) opens, or a refreshed target, steps
e by a whole residual at once, and differencing e itself would add that step
divided by a flow-time step (a kick of about K residuals) exactly where new
feedback arrives. Step-size weights make ki and kd rates in flow time, so their
meaning does not change with the number of solver steps. All three terms are
vectors shaped like the sample, weighted by P W, so the correction stays one
vector-Jacobian product of the endpoint map (J^T u_k), as for the proportional
law; with ki = kd = 0 the combined residual is selected to be e_k itself, so the
field is bitwise the proportional one.

`pid_init` / `pid_update` are the (init, update) pair the samplers carry in
their scan; a rejected (non-finite) evaluation leaves the state as it was.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import validation

__all__ = ["PIDGains", "pid_gains", "check_gain", "PIDState", "pid_init", "pid_update"]

PyTree = Any


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PIDGains:
    """Traced integral and derivative gains of one sample (the proportional gain is kp, in P)."""

    ki: jax.Array  # []: integral gain, >= 0 (per unit of flow time)
    kd: jax.Array  # []: derivative gain, >= 0 (in units of flow time)


def check_gain(name: str, value: Any) -> None:
    """Raises ValueError naming `name` unless every concrete value is finite and >= 0."""
    v = validation.concrete_value(value)
    if v is not None and v.size and (np.any(~np.isfinite(v)) or np.any(v < 0)):
        raise ValueError(f"{name} must be finite and >= 0 (allowed range [0, inf)); got {v.tolist()}")


def pid_gains(ki: Any = 0.0, kd: Any = 0.0) -> PIDGains:
    """PIDGains from Python or array values, validated where concrete."""
    check_gain("ki", ki)
    check_gain("kd", kd)
    return PIDGains(ki=jnp.asarray(ki, jnp.float32), kd=jnp.asarray(kd, jnp.float32))


class PIDState(NamedTuple):
    """What the law remembers between the evaluations of one flow."""

    integral: PyTree  # like x: I_{k-1} = sum_{j < k} h_j e_j
    x1_prev: PyTree  # like x: the previous evaluation's endpoint estimate x1_hat_{k-1}
    tau_prev: jax.Array  # []: the previous evaluation's flow time
    started: jax.Array  # [] bool: whether x1_prev holds a real evaluation


def pid_init(x: PyTree) -> PIDState:
    """The state before a flow's first evaluation: nothing accumulated, no previous endpoint."""
    zeros = jax.tree.map(jnp.zeros_like, x)
    return PIDState(integral=zeros, x1_prev=zeros, tau_prev=jnp.zeros((), jnp.float32),
                    started=jnp.zeros((), bool))


def pid_update(gains: PIDGains, state: PIDState, e: PyTree, de: PyTree, x1_hat: PyTree, tau, h):
    """The combined residual u_k of one evaluation and the next state.

    Args:
      gains: ki, kd.
      state: the state after evaluation k - 1 (`pid_init` before the first).
      e: e_k = P W_k (Y_k - x1_hat_k), like x.
      de: P W_k (x1_hat_{k-1} - x1_hat_k), like x: the residual's change under this
        evaluation's target and mask (`guidance.masked_residual(state.x1_prev, x1_hat, W_k, P)`).
      x1_hat: x1_hat_k, like x; tau: [] tau_k; h: [] the step to tau_{k+1}.
    Returns:
      (u_k like x, PIDState after evaluation k).
    """
    integral = jax.tree.map(lambda i, ek: i + (h * ek).astype(ek.dtype), state.integral, e)
    dt = tau - state.tau_prev
    live = state.started & (dt > 0)
    inv_dt = jnp.where(live, 1.0 / jnp.where(live, dt, 1.0), 0.0)
    off = (gains.ki == 0) & (gains.kd == 0)

    def combine(ek, ik, dk):
        u = ek + (gains.ki * ik).astype(ek.dtype) + (gains.kd * inv_dt * dk).astype(ek.dtype)
        return jnp.where(off, ek, u)  # selected, not added: ki = kd = 0 is bitwise e_k

    u = jax.tree.map(combine, e, integral, de)
    new = PIDState(integral=integral, x1_prev=x1_hat, tau_prev=jnp.asarray(tau, jnp.float32),
                   started=jnp.ones((), bool))
    return u, new
