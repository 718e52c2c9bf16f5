"""The modality preconditioner P = blkdiag(kp p_z I, p_a I) (eq. joint-preconditioner).

`p_z` balances the scale of the state residual against the action residual;
`kp` is the separate proportional state-feedback gain (App. E). The paper's
screening compares three values of `p_z` built from the active coordinate
counts n_A and n_Z: 1 (unattenuated), sqrt(n_A / n_Z) (RMS balance) and
n_A / n_Z (L1 coefficient-mass balance, the selected one).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fbfm_jax import validation
from fbfm_jax.masks import JointChunk

__all__ = ["P_Z_RULES", "p_z_balance", "preconditioner"]

P_Z_RULES = ("one", "rms", "l1")


def p_z_balance(rule: str, n_a, n_z) -> jax.Array:
    """The state preconditioner value of a screening rule (App. E, Table P_Z).

    Args:
      rule: "one" -> 1, "rms" -> sqrt(n_A / n_Z), "l1" -> n_A / n_Z.
      n_a: active action coordinates (e.g. delay * d_a), > 0 for "rms"/"l1".
      n_z: active state coordinates (e.g. observable slots * d_z), > 0 for "rms"/"l1".
    Returns:
      [] float32 p_z; 1 when a count is zero (nothing to balance).
    """
    validation.check_choice("rule", rule, P_Z_RULES)
    if rule == "one":
        return jnp.float32(1.0)
    validation.check_in_range("n_a", n_a, 0, float("inf"))
    validation.check_in_range("n_z", n_z, 0, float("inf"))
    n_a = jnp.asarray(n_a, jnp.float32)
    n_z = jnp.asarray(n_z, jnp.float32)
    ok = (n_a > 0) & (n_z > 0)
    ratio = jnp.where(ok, n_a / jnp.where(ok, n_z, 1.0), 1.0)
    return jnp.sqrt(ratio) if rule == "rms" else ratio


def preconditioner(kp, p_z, p_a=1.0) -> JointChunk:
    """P for a joint chunk as a pytree of per-block scalars.

    Args:
      kp: proportional state gain (> 0, traced ok).
      p_z: state modality balance (> 0, traced ok).
      p_a: action modality balance (> 0, traced ok; the paper uses 1).
    Returns:
      JointChunk(z=kp * p_z, a=p_a), each a [] float32, broadcast over its block.
    """
    for name, value in (("kp", kp), ("p_z", p_z), ("p_a", p_a)):
        validation.check_positive(name, value)
    return JointChunk(
        z=jnp.asarray(kp, jnp.float32) * jnp.asarray(p_z, jnp.float32),
        a=jnp.asarray(p_a, jnp.float32),
    )
