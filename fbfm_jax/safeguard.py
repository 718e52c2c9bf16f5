"""Safeguards of the guided field against large gains (App. C, "Diagnostics and Numerical Safeguards").

The guided field v + lam J^T e (eq. fbfm-guided-field) has no bound: its
correction grows linearly with the gains in P and with the residual, and the
Jacobian behind it is only a local linearization. The paper rejects non-finite
solver outputs and leaves "trust-region, norm-clipping, or native-update
fallback safeguards" to be evaluated. Two of them live here, selected by a
traced integer code (bit flags), so one compiled sampler runs every selection
and `vmap` over safeguards, `rho` and `clip` just works:

- trust region (bit 0): per modality block b (each leaf of the sample's
  pytree: Z and A of a joint chunk separately; the one flow of a stage), the
  correction c_b = lam (J^T e)_b is scaled by min(1, rho |v_b| / |c_b|), so
  that |c_b| <= rho |v_b|: guidance may bend the native velocity by at most
  the fraction rho of its own size, whatever the gain;
- endpoint clip (bit 1): each token (a row along the last axis: one state
  slot [d_z], one action [d_a]) of the guided endpoint
  x + (1 - tau) v_guided is scaled onto the ball of radius
  max(clip, |native endpoint token|), and the velocity is set to reach it.

Why the endpoint and not the velocity. The endpoint lives in data coordinates,
whose range the training set defines (a velocity x1 - x0 carries the noise's
scale and dimension as well), so `clip` is a number read off the training data
(e.g. the largest token norm of the normalised chunks). And with Euler the last
step lands exactly on the last evaluation's guided endpoint (its step is
h = 1 - tau), so the bound holds for the generated chunk itself: the actions
that are executed and the states that are predicted, which is where a large
gain does its damage. The radius is never below the native endpoint's own
token norm, so the clip constrains only what guidance adds: with zero weight
(mode NONE) the field stays bitwise the native one.

The third safeguard, the native fallback on non-finite values, stays in the
samplers' scan (`fbfm_jax.samplers`), after these two, and is counted there.
A non-finite correction stays non-finite through both (NaN and inf norms never
produce a finite scale), so it is rejected and counted exactly as without them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import validation

__all__ = [
    "SAFEGUARDS",
    "TRUST_REGION",
    "CLIP",
    "SafeguardParams",
    "safeguard_code",
    "safeguard_params",
    "check_safeguard",
    "trust_region",
    "clip_endpoint",
    "apply_safeguard",
]

PyTree = Any

TRUST_REGION = 1  # bit 0 of the code
CLIP = 2  # bit 1 of the code
# Name -> traced code, for a command line's `--safeguard` (the bits combine).
SAFEGUARDS = {"none": 0, "trust_region": TRUST_REGION, "clip": CLIP, "trust_region+clip": TRUST_REGION | CLIP}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SafeguardParams:
    """Traced safeguard selection and bounds of one sample."""

    code: jax.Array  # [] int32: a SAFEGUARDS value
    rho: jax.Array  # []: trust-region ratio |c_b| / |v_b| allowed, > 0
    clip: jax.Array  # []: bound of a guided-endpoint token's L2 norm, > 0 (inf: no bound)


def safeguard_code(name: str) -> int:
    """Integer code of a safeguard name (one of SAFEGUARDS)."""
    validation.check_choice("safeguard", name, tuple(SAFEGUARDS))
    return SAFEGUARDS[name]


def check_safeguard(code: Any, rho: Any, clip: Any) -> None:
    """Raises ValueError naming the parameter for a concrete out-of-range code, rho or clip."""
    validation.check_in_range("safeguard code", code, 0, max(SAFEGUARDS.values()))
    validation.check_positive("rho", rho)
    c = validation.concrete_value(clip)
    if c is not None and c.size and (np.any(np.isnan(c)) or np.any(c <= 0)):
        raise ValueError(f"clip must be > 0 (allowed range (0, inf], inf: no bound); got {c.tolist()}")


def safeguard_params(safeguard: str | int = "none", rho: Any = 1.0, clip: Any = None) -> SafeguardParams:
    """SafeguardParams from a name (or code) and bounds, validated where concrete.

    Args:
      safeguard: "none", "trust_region", "clip" or "trust_region+clip" (or its code).
      rho: trust-region ratio, > 0 (1: the correction at most as large as the native velocity).
      clip: token-norm bound of the guided endpoint, > 0; required when the clip is selected
        (its scale is the data's, so there is no default); None otherwise (no bound).
    """
    code = safeguard_code(safeguard) if isinstance(safeguard, str) else safeguard
    validation.check_in_range("safeguard code", code, 0, max(SAFEGUARDS.values()))
    concrete = validation.concrete_value(code)
    if clip is None:
        if concrete is not None and np.any(np.asarray(concrete, np.int64) & CLIP):
            raise ValueError("clip (a token-norm bound > 0 of the guided endpoint) is required with safeguard 'clip'")
        clip = jnp.inf
    check_safeguard(code, rho, clip)
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return SafeguardParams(code=jnp.asarray(code, jnp.int32), rho=f32(rho), clip=f32(clip))


def _per_leaf(fn, tree: PyTree, *rest: PyTree) -> tuple[PyTree, PyTree]:
    """Maps `fn(leaf, *leaves) -> (array, flag)` over the blocks; returns (tree, tree of flags)."""
    treedef = jax.tree.structure(tree)
    out = [fn(*leaves) for leaves in zip(jax.tree.leaves(tree), *(treedef.flatten_up_to(r) for r in rest), strict=True)]
    return jax.tree.unflatten(treedef, [o[0] for o in out]), jax.tree.unflatten(treedef, [o[1] for o in out])


def _any(flags: PyTree) -> jax.Array:
    return jnp.any(jnp.stack([jnp.any(f) for f in jax.tree.leaves(flags)]))


def _sq_norm(x: jax.Array) -> jax.Array:
    return jnp.sum(jnp.square(x.astype(jnp.float32)))


def _trust_block(c: jax.Array, vb: jax.Array, rho) -> tuple[jax.Array, jax.Array]:
    nc, bound = jnp.sqrt(_sq_norm(c)), rho * jnp.sqrt(_sq_norm(vb))
    over = nc > bound  # False for a NaN norm: the block stays non-finite and is rejected downstream
    scale = bound / jnp.where(over, nc, 1.0)
    return jnp.where(over, c * scale.astype(c.dtype), c), over


def trust_region(correction: PyTree, v: PyTree, rho) -> tuple[PyTree, jax.Array]:
    """Scales each block c_b of the correction so that |c_b| <= rho |v_b| (one sample).

    Args:
      correction: lam J^T e, a pytree like the sample (each leaf a modality block).
      v: the native velocity, like `correction`.
      rho: [] ratio > 0.
    Returns:
      (scaled correction, [] bool: some block was scaled).
    """
    scaled, flags = _per_leaf(lambda c, vb: _trust_block(c, vb, rho), correction, v)
    return scaled, _any(flags)


def _token_norm(x: jax.Array) -> jax.Array:
    """L2 norm of each token (row along the last axis), keepdims; a scalar is one token."""
    sq = jnp.square(x.astype(jnp.float32))
    return jnp.sqrt(jnp.sum(sq, axis=-1, keepdims=True) if x.ndim else sq)


def clip_endpoint(v_guided: PyTree, v: PyTree, x: PyTree, tau, clip) -> tuple[PyTree, jax.Array]:
    """Sets each token of the guided endpoint x + (1 - tau) v_guided onto the ball max(clip, |native token|).

    Tokens within the ball keep their guided velocity bitwise; a token outside gets the
    velocity (x1_clipped - x) / (1 - tau) toward its radially scaled endpoint. At tau = 1 the
    endpoint is x whatever the velocity, and nothing is changed.

    Args:
      v_guided, v, x: pytrees of one sample (guided and native velocity, current sample).
      tau: [] flow time; clip: [] bound > 0 (inf: none).
    Returns:
      (velocity, [] bool: some token was clipped).
    """
    s = 1.0 - tau

    def one(vg, vn, xi):
        n_g = _token_norm(xi + s * vg)
        radius = jnp.maximum(clip, _token_norm(xi + s * vn))
        over = (n_g > radius) & (s > 0)
        x1 = (xi + s * vg) * (radius / jnp.where(over, n_g, 1.0)).astype(vg.dtype)
        v_clip = (x1 - xi) / jnp.where(s > 0, s, 1.0).astype(vg.dtype)
        return jnp.where(over, v_clip, vg), over

    velocity, flags = _per_leaf(one, v_guided, v, x)
    return velocity, _any(flags)


def apply_safeguard(params: SafeguardParams, v: PyTree, v_guided: PyTree, lam, g: PyTree, x: PyTree, tau):
    """The guided velocity under the selected safeguards: trust region on lam g, then the endpoint clip.

    Args:
      params: selection and bounds.
      v: native velocity; v_guided: the unguarded v + lam g; lam: [] weight; g: J^T u;
      x: current sample; tau: [] flow time (pytrees of one sample, like x).
    Returns:
      (velocity, [] bool: a selected safeguard changed it). Each safeguard selects its
      result where it acts and `v_guided` elsewhere, so where none acts (code 0, a block
      within the trust region, a token within the ball) the velocity is `v_guided` bitwise.
    """
    tr_on = (params.code & TRUST_REGION) != 0
    clip_on = (params.code & CLIP) != 0
    correction = jax.tree.map(lambda vi, gi: (lam * gi).astype(vi.dtype), v, g)
    c_tr, over = _per_leaf(lambda c, vb: _trust_block(c, vb, params.rho), correction, v)
    # per block: the scaled correction where it is outside the region, v_guided itself elsewhere
    v_tr = jax.tree.map(lambda a, vi, ci, o: jnp.where(tr_on & o, vi + ci, a), v_guided, v, c_tr, over)
    scaled = _any(over)
    v_clip, clipped = clip_endpoint(v_tr, v, x, tau, params.clip)
    v_out = jax.tree.map(lambda a, b: jnp.where(clip_on, a, b), v_clip, v_tr)
    return v_out, (tr_on & scaled) | (clip_on & clipped)
