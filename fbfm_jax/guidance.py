"""The FBFM guided field and its guidance weight (eq. fbfm-guided-field, App. B).

With flow time `tau` (0 = noise, 1 = data) and native velocity `v = field(x, tau)`,
the clean endpoint is `x1_hat = x + (1 - tau) v` (eq. clean-endpoint-estimate)
and the guided field is

    v_FBFM = v + lam_tau * J^T P W (Y - x1_hat),     J = d x1_hat / d x.

`J^T e` is one vector-Jacobian product of the endpoint map; `jax.vjp` with the
velocity as auxiliary output gives the endpoint, the pullback and the native
velocity in a single forward pass. Everything here works on arbitrary pytrees
(a joint chunk is a `(Z, A)` pair), so `weight` and `precond` are either one
array broadcast against every leaf or a pytree of the same structure as `x`.

Two optional extensions enter `guide_from_linearization` (and `guided_velocity`):
a PID law that replaces e by a combined residual u before the one pullback
(`fbfm_jax.pid`), and safeguards on the correction and the guided endpoint
(`fbfm_jax.safeguard`). Left as None they are absent from the program, which
is then exactly the proportional field of the paper.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from fbfm_jax import pid as pid_law
from fbfm_jax import safeguard as guards
from fbfm_jax import validation

__all__ = [
    "GuidanceAux",
    "guidance_weight",
    "constant_weight",
    "linearize_endpoint",
    "guide_from_linearization",
    "guided_velocity",
    "guided_velocity_sigma",
    "masked_residual",
]

PyTree = Any
Field = Callable[[PyTree, jax.Array], PyTree]


class GuidanceAux(NamedTuple):
    """What one guided evaluation computed besides the guided velocity."""

    x1_hat: PyTree  # like x: clean endpoint estimate at the current sample
    v: PyTree  # like x: native (unguided) velocity
    e: PyTree  # like x: preconditioned, masked residual P W (Y - x1_hat)
    g: PyTree  # like x: correction J^T u (before the weight lam and any safeguard)
    lam: jax.Array  # []: guidance weight at this flow time
    u: PyTree = None  # like x: residual pulled back (the PID law's combination; e without one)
    pid: Any = None  # pid.PIDState after this evaluation (None without a PID law)
    guarded: Any = None  # [] bool: a selected safeguard changed the guided velocity


def guidance_weight(tau: jax.Array, beta: jax.Array | float = 10.0) -> jax.Array:
    """Clipped pseudoinverse-guidance weight for few-step flow matching (App. B).

    lam = min(beta, (1 - tau) / (tau r2)),  r2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2),
    which simplifies to (tau^2 + (1 - tau)^2) / (tau (1 - tau)). It diverges at both
    ends of [0, 1], so it equals `beta` at tau = 0 and tau = 1, and never exceeds it.

    Args:
      tau: flow time(s) in [0, 1], any shape.
      beta: clip, > 0.
    Returns:
      lam with the broadcast shape of `tau` and `beta`, float32 or wider.
    """
    validation.check_positive("beta", beta)
    validation.check_in_range("tau", tau, 0.0, 1.0)
    tau = jnp.asarray(tau, dtype=jnp.promote_types(jnp.result_type(tau), jnp.float32))
    num = tau**2 + (1.0 - tau) ** 2
    den = tau * (1.0 - tau)
    # `where` on the denominator as well as on the result keeps gradients NaN-free.
    safe = num / jnp.where(den > 0, den, 1.0)
    return jnp.where(den > 0, jnp.minimum(beta, safe), beta).astype(tau.dtype)


def constant_weight(tau: jax.Array, beta: jax.Array | float = 1.0) -> jax.Array:
    """The constant schedule lam_tau = beta (the same signature as `guidance_weight`)."""
    validation.check_positive("beta", beta)
    tau = jnp.asarray(tau, dtype=jnp.promote_types(jnp.result_type(tau), jnp.float32))
    return jnp.zeros_like(tau) + beta


def _like(name: str, w: Any, x: PyTree) -> PyTree:
    """Broadcasts `w` (one array, or a pytree shaped like `x`) to the structure of `x`."""
    x_def = jax.tree.structure(x)
    if jax.tree.structure(w) == x_def:
        leaves = jax.tree.leaves(w)
    elif jax.tree.structure(w).num_leaves == 1 and not isinstance(w, (tuple, list, dict)):
        leaves = [w] * x_def.num_leaves
    else:
        raise ValueError(
            f"{name} must be an array broadcastable to x or a pytree with the structure of x "
            f"({x_def}); got structure {jax.tree.structure(w)}"
        )
    for i, (wi, xi) in enumerate(zip(leaves, jax.tree.leaves(x), strict=True)):
        validation.check_broadcastable(
            f"{name} (leaf {i})", jnp.shape(wi), jnp.shape(xi), f"x (leaf {i})"
        )
    return jax.tree.unflatten(x_def, leaves)


def masked_residual(
    target: PyTree, x1_hat: PyTree, weight: PyTree, precond: PyTree = 1.0
) -> PyTree:
    """e = P W (Y - x1_hat), exactly zero wherever the weight is zero.

    Unobserved target blocks "may be filled arbitrarily" (eq. dynamic-state-mask):
    a NaN or inf placeholder there must not leak into the residual through
    0 * NaN, so the residual is selected rather than multiplied where W = 0.
    """
    weight = _like("weight", weight, x1_hat)
    precond = _like("precond", precond, x1_hat)
    target_def = jax.tree.structure(target)
    if target_def != jax.tree.structure(x1_hat):
        raise ValueError(f"target must have the structure of x ({jax.tree.structure(x1_hat)}); got {target_def}")

    def one(y, xh, w, p):
        validation.check_same_shape("target", jnp.shape(y), jnp.shape(xh), "the shape of x")
        active = jnp.broadcast_to(w, jnp.shape(xh)) != 0
        diff = jnp.where(active, y - xh, 0.0)
        return (p * w * diff).astype(xh.dtype)

    return jax.tree.map(one, target, x1_hat, weight, precond)


def linearize_endpoint(field: Field, x: PyTree, tau: jax.Array):
    """One forward pass: native velocity, clean endpoint and the endpoint pullback.

    Returns:
      (v, x1_hat, pullback) where `pullback(e)` returns `(J^T e,)`.
    """

    def endpoint(x_):
        v = field(x_, tau)
        # A velocity that merely broadcasts against x would give a silently wrong endpoint.
        chex.assert_trees_all_equal_shapes(v, x_, custom_message="field(x, tau) must return a velocity shaped like x")
        x1 = jax.tree.map(lambda xi, vi: xi + (1.0 - tau) * vi, x_, v)
        return x1, v

    x1_hat, pullback, v = jax.vjp(endpoint, x, has_aux=True)
    return v, x1_hat, pullback


def guide_from_linearization(
    v: PyTree,
    pullback: Callable,
    x: PyTree,
    tau: jax.Array,
    target: PyTree,
    weight: PyTree,
    *,
    precond: PyTree = 1.0,
    beta: jax.Array | float = 10.0,
    schedule: Callable = guidance_weight,
    pid: tuple | None = None,
    safeguard: guards.SafeguardParams | None = None,
):
    """Guided velocity from a (possibly reused) native velocity and endpoint pullback.

    The endpoint, residual, correction and weight are always formed from the
    current sample `x` and flow time `tau`; only `v` and the Jacobian behind
    `pullback` may come from an earlier native evaluation (App. C, "Joint
    Endpoint Guidance": reuse at skipped model evaluations). At a fresh
    evaluation this is exactly eq. fbfm-guided-field.

    Args (beyond `guided_velocity`'s):
      pid: None (the proportional law), or `(gains, state, h)`: `pid.PIDGains`, the
        `pid.PIDState` after the previous evaluation of this flow, and the step h to the
        next flow time; the pullback then acts on the combined residual u (fbfm_jax.pid).
      safeguard: None, or `safeguard.SafeguardParams` (traced selection, rho, clip).
    Returns:
      (v_guided, GuidanceAux); `aux.pid` is the PID state after this evaluation.
    """
    x1_hat = jax.tree.map(lambda xi, vi: xi + (1.0 - tau) * vi, x, v)
    e = masked_residual(target, x1_hat, weight, precond)
    u, state = e, None
    if pid is not None:
        gains, prev, h = pid
        de = masked_residual(prev.x1_prev, x1_hat, weight, precond)
        u, state = pid_law.pid_update(gains, prev, e, de, x1_hat, tau, h)
    (g,) = pullback(u)
    lam = schedule(tau, beta)
    v_guided = jax.tree.map(lambda vi, gi: vi + (lam * gi).astype(vi.dtype), v, g)
    guarded = jnp.zeros((), bool)
    if safeguard is not None:
        v_guided, guarded = guards.apply_safeguard(safeguard, v, v_guided, lam, g, x, tau)
    return v_guided, GuidanceAux(x1_hat=x1_hat, v=v, e=e, g=g, lam=lam, u=u, pid=state, guarded=guarded)


def guided_velocity(
    field: Field,
    x: PyTree,
    tau: jax.Array,
    target: PyTree,
    weight: PyTree,
    *,
    precond: PyTree = 1.0,
    beta: jax.Array | float = 10.0,
    schedule: Callable = guidance_weight,
    pid: tuple | None = None,
    safeguard: guards.SafeguardParams | None = None,
):
    """The FBFM guided field v + lam_tau J^T P W (Y - x1_hat) (eq. fbfm-guided-field).

    Args:
      field: native velocity field `field(x, tau) -> v` (close over conditioning).
      x: current sample X^tau (array or pytree, e.g. a joint (Z, A) chunk).
      tau: flow time in [0, 1] (0 = noise, 1 = data), scalar.
      target: lifted feedback target Y, shaped like `x`; entries where the weight
        is zero are ignored (they may hold anything, NaN included).
      weight: W, mask or confidence weights in [0, 1], broadcastable to `x` (or a
        pytree of such); traced.
      precond: P, the modality preconditioner (e.g. `(kp * p_z, p_a)` for a joint
        chunk), broadcastable like `weight`; traced.
      beta: clip of the guidance weight, > 0.
      schedule: `schedule(tau, beta) -> lam`; `guidance_weight` or `constant_weight`.
      pid, safeguard: see `guide_from_linearization` (None: the paper's field).
    Returns:
      (v_guided, GuidanceAux(x1_hat, v, e, g, lam, u, pid, guarded)).
    """
    validation.check_positive("beta", beta)
    weight_checked = _like("weight", weight, x)
    for w in jax.tree.leaves(weight_checked):
        validation.check_unit_interval("weight", w)
    v, _, pullback = linearize_endpoint(field, x, tau)
    if safeguard is not None:
        guards.check_safeguard(safeguard.code, safeguard.rho, safeguard.clip)
    if pid is not None:
        pid_law.check_gain("ki", pid[0].ki)
        pid_law.check_gain("kd", pid[0].kd)
    return guide_from_linearization(
        v, pullback, x, tau, target, weight, precond=precond, beta=beta, schedule=schedule, pid=pid,
        safeguard=safeguard,
    )


def guided_velocity_sigma(
    field_sigma: Field,
    x: PyTree,
    sigma: jax.Array,
    target: PyTree,
    weight: PyTree,
    *,
    precond: PyTree = 1.0,
    beta: jax.Array | float = 10.0,
    schedule: Callable = guidance_weight,
):
    """The same guided field in the noise-level convention (DreamZero's form).

    Here sigma = 1 - tau is integrated from 1 to 0, the model returns
    `v_tilde = field_sigma(x, sigma) = -v`, the endpoint is `x - sigma v_tilde`
    (eq. clean-endpoint-estimate) and the guided field is
    `v_tilde - lam(sigma) J^T P W (Y - x1_hat)` (eq. dreamzero-guided-field),
    with lam evaluated at tau = 1 - sigma. It equals `-guided_velocity(...)` for
    `field(x, tau) = -field_sigma(x, 1 - tau)`.

    Returns:
      (v_tilde_guided, GuidanceAux) with `aux.v` the native v_tilde.
    """
    validation.check_positive("beta", beta)
    sigma = jnp.asarray(sigma, dtype=jnp.promote_types(jnp.result_type(sigma), jnp.float32))

    def endpoint(x_):
        vt = field_sigma(x_, sigma)
        return jax.tree.map(lambda xi, vi: xi - sigma * vi, x_, vt), vt

    x1_hat, pullback, vt = jax.vjp(endpoint, x, has_aux=True)
    e = masked_residual(target, x1_hat, weight, precond)
    (g,) = pullback(e)
    lam = schedule(1.0 - sigma, beta)
    vt_guided = jax.tree.map(lambda vi, gi: vi - (lam * gi).astype(vi.dtype), vt, g)
    return vt_guided, GuidanceAux(x1_hat=x1_hat, v=vt, e=e, g=g, lam=lam)
