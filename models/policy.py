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
from models.layers import ATTENTION
from models.normalize import Normalizer


def _task(norm: Normalizer, cond: Condition, cfg) -> jax.Array:
    """The task input: the normalised condition as the model reads it at the current latent, then o if read."""
    if cfg.condition_map == "identity":  # static: no work on z_t inside every solver evaluation
        task = norm.c(cond.task)
    else:
        z_t = norm.z_inv(cond.history[..., -1, :])
        task = norm.c(cmap.apply(cfg.condition_map, cond.task, z_t))
    return cmap.with_observed(task, cond.observed, cfg.observe_max)


# How the blocks' attention is written for XLA (`models.layers.ATTENTION`; the same arithmetic, other float
# rounding). "auto", the default, is the layout measured fastest on the backend, picked at trace time
# (`models.layers.attention_layout`: heads-first on a GPU, "tokens" elsewhere); benchmarks fix one to compare.
LAYOUTS = ("auto", *ATTENTION)


def set_attention(model, layout: str = "auto") -> None:
    """Sets every block of a merged model to the attention `layout` (one of LAYOUTS)."""
    if layout not in LAYOUTS:
        raise ValueError(f"attention layout must be one of {LAYOUTS}; got {layout!r}")
    from models import wam

    for backbone in wam.backbones(model):
        for block in backbone.blocks:
            block.attention = layout


def policy(graphdef, params: nnx.State, norm: Normalizer, attention: str = "auto"):
    """A JointPolicy or StagewisePolicy for a joint or stage-wise checkpoint.

    `attention`: the blocks' layout, one of LAYOUTS ("auto": the backend's fastest; benchmarks fix one).
    """
    model = nnx.merge(graphdef, params)
    set_attention(model, attention)
    cfg = model.cfg
    decode = norm.a_inv
    if cfg.arch == "joint":
        def field(x: JointChunk, tau, cond: Condition, measured=None) -> JointChunk:
            # measured (y, w) as for the stage-wise state flow below, read only by a joint flow trained on them
            v_z, v_a = model(x.z, x.a, tau, cond.history, _task(norm, cond, cfg),
                             measured if cfg.state_measured else None)
            return JointChunk(v_z, v_a)

        return JointPolicy(field=field, decode_action=decode, action_size=cfg.d_a, reads_measured=cfg.state_measured)
    if cfg.arch == "stagewise":
        def state_field(z, tau, cond: Condition, measured=None):
            # measured (y, w): the feedback's target and slot weights (fbfm_jax.samplers.measured_slots), read
            # only by a state flow trained on them (WAMConfig.state_measured).
            return model.state(z, tau, cond.history, _task(norm, cond, cfg), measured if cfg.state_measured else None)

        def action_field(a, tau, cond: Condition, context):
            return model.action(a, tau, cond.history, _task(norm, cond, cfg), context)

        return StagewisePolicy(state_field=state_field, action_field=action_field, decode_action=decode,
                               action_size=cfg.d_a, reads_measured=cfg.state_measured)
    raise ValueError(f"a policy needs a joint or stage-wise checkpoint; got arch {cfg.arch!r}")


def world_field(graphdef, params: nnx.State, norm: Normalizer) -> Callable:
    """The state-only world model as `field(z, tau, cond) -> v` (normalised coordinates)."""
    model = nnx.merge(graphdef, params)
    if model.cfg.arch != "world":
        raise ValueError(f"world_field needs a world-model checkpoint; got arch {model.cfg.arch!r}")

    def field(z, tau, cond: Condition):
        return model(z, tau, cond.history, _task(norm, cond, model.cfg))

    return field


def latent_fn(encode: Callable, norm: Normalizer) -> Callable:
    """obs -> the model's latent: the task's encoder followed by the checkpoint's normalisation."""
    return lambda obs: norm.z(jnp.asarray(encode(obs), jnp.float32))
