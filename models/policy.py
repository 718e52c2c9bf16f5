"""From a checkpoint to the plain callables that `fbfm_jax` consumes.

Cross the NNX boundary once: inside a jitted function call
`policy(ckpt.graphdef, params, ckpt.normalizer)` with `params` a traced
argument; it merges the model and returns a `fbfm_jax.rollout` policy whose
fields work in the model's normalised coordinates, plus the maps between
environment units and model units (the task condition is normalised here,
actions are decoded back to environment units).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import nnx

from fbfm_jax.masks import JointChunk
from fbfm_jax.rollout import Condition, JointPolicy, StagewisePolicy
from models import condition_map as cmap
from models.normalize import Normalizer


def _task(norm: Normalizer, cond: Condition, condition_map: str) -> jax.Array:
    """The normalised task token input: the condition as the model reads it at the current latent."""
    if condition_map == "identity":  # static: no work on z_t inside every solver evaluation
        return norm.c(cond.task)
    z_t = norm.z_inv(cond.history[..., -1, :])
    return norm.c(cmap.apply(condition_map, cond.task, z_t))


# "xla": the model as written, its attention in the layout measured fastest on the backend
# (`models.layers.attention_layout("auto")`: heads-first on a GPU, "tokens" elsewhere). "xla_tokens",
# "xla_heads", "xla_reduce": the same blocks with their attention in one layout for XLA
# (`models.layers.ATTENTION`: einsums over [..., n, heads, d], q, k, v transposed once to heads-first, or
# both contractions as fused broadcast-reduce; same arithmetic, other float rounding). "pallas": each transformer
# block one fused kernel (one program per sample) and its token pullback another (`models.fused`; inference
# only, float32). "pallas_rowsR": the same with each sample split into row tiles of R query rows, one program
# each (more programs for a small batch).
_ATTENTION = {"xla": "auto", "xla_tokens": "tokens", "xla_heads": "heads", "xla_reduce": "reduce"}  # -> attention
_FUSED_ROWS = {"pallas": 0, "pallas_rows16": 16, "pallas_rows32": 32}  # kernels -> models.fused.pack's rows
KERNELS = (*_ATTENTION, *_FUSED_ROWS)


def attention_of(kernels: str) -> str | None:
    """The attention layout the "xla..." `kernels` trace on this backend (None for the fused "pallas..." ones,
    which have their own attention): what a record should name, since "xla" means one per backend."""
    from models.layers import attention_layout

    return attention_layout(_ATTENTION[kernels]) if kernels in _ATTENTION else None


def use_kernels(model, kernels: str) -> None:
    """Switch a merged model to `kernels` (one of KERNELS): the "xla..." ones set every block's attention
    layout ("xla" the default one); the "pallas..." ones pack the blocks for `models.fused`."""
    if kernels not in KERNELS:
        raise ValueError(f"kernels must be one of {KERNELS}; got {kernels!r}")
    if kernels in _ATTENTION:
        from models import wam

        for backbone in wam.backbones(model):
            for block in backbone.blocks:
                block.attention = _ATTENTION[kernels]
        return
    from models import fused  # Pallas loads only where asked for

    fused.enable(model, rows=_FUSED_ROWS[kernels])


def policy(graphdef, params: nnx.State, norm: Normalizer, kernels: str = "xla"):
    """A JointPolicy or StagewisePolicy for a joint or stage-wise checkpoint.

    `kernels`: one of KERNELS; the fused ones launch fewer kernels at small batch.
    """
    model = nnx.merge(graphdef, params)
    use_kernels(model, kernels)
    cfg = model.cfg
    decode = norm.a_inv
    if cfg.arch == "joint":
        def field(x: JointChunk, tau, cond: Condition) -> JointChunk:
            v_z, v_a = model(x.z, x.a, tau, cond.history, _task(norm, cond, cfg.condition_map))
            return JointChunk(v_z, v_a)

        return JointPolicy(field=field, decode_action=decode, action_size=cfg.d_a)
    if cfg.arch == "stagewise":
        def state_field(z, tau, cond: Condition):
            return model.state(z, tau, cond.history, _task(norm, cond, cfg.condition_map))

        def action_field(a, tau, cond: Condition, context):
            return model.action(a, tau, cond.history, _task(norm, cond, cfg.condition_map), context)

        return StagewisePolicy(state_field=state_field, action_field=action_field, decode_action=decode,
                               action_size=cfg.d_a)
    raise ValueError(f"a policy needs a joint or stage-wise checkpoint; got arch {cfg.arch!r}")


def world_field(graphdef, params: nnx.State, norm: Normalizer) -> Callable:
    """The state-only world model as `field(z, tau, cond) -> v` (normalised coordinates)."""
    model = nnx.merge(graphdef, params)
    if model.cfg.arch != "world":
        raise ValueError(f"world_field needs a world-model checkpoint; got arch {model.cfg.arch!r}")

    def field(z, tau, cond: Condition):
        return model(z, tau, cond.history, _task(norm, cond, model.cfg.condition_map))

    return field


def latent_fn(encode: Callable, norm: Normalizer) -> Callable:
    """obs -> the model's latent: the task's encoder followed by the checkpoint's normalisation."""
    return lambda obs: norm.z(jnp.asarray(encode(obs), jnp.float32))
