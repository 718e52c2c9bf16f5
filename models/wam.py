"""World-action models in flax.nnx: joint, stage-wise and state-only.

Token layout of one chunk (bidirectional attention over all of them):

    [history z_{t - (n_hist - 1) hs}, ..., z_t] [task c_T] [state slots Z] [actions A]

Each token type has its own input projection; learned positions tell slots and
steps apart; flow time conditions every block by adaLN-Zero.

* `JointWAM`: one velocity field over [Z; A] (eq. joint-generation-model).
* `StageWiseWAM`: a state flow v^Z(Z, tau; H) and an action flow
  v^A(A, tau; H, C^Z) whose context C^Z = Phi_Z(Z_check) embeds (refreshed)
  clean future states as extra tokens (eqs. stage-wise-factorization,
  state-context-refresh).
* `StateWorldModel`: the state flow alone, over a longer horizon.

With `token_layout="slot"` the chunk part is one token per state slot i,
holding z_i (or its context Phi_Z) and the `state_stride` actions that lead
to it, a_{i s} .. a_{(i + 1) s - 1}: fewer, wider tokens for the same chunk.

With `token_layout="flat"` there are no tokens: history, task and chunk are
flattened into one vector per sample and read by residual MLP blocks
(`models.layers.MLPBackbone`), so every output reads every input densely.

All models work in normalised coordinates and accept any leading batch shape.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from models.config import WAMConfig
from models.layers import Backbone, MLPBackbone


def _dtype(cfg: WAMConfig):
    return jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32


def _head(width: int, out: int, rngs: nnx.Rngs) -> nnx.Linear:
    # Zero-initialised output: the untrained field is v = 0, a stable start for flow matching.
    return nnx.Linear(width, out, rngs=rngs, kernel_init=nnx.initializers.zeros_init())


class _Prefix(nnx.Module):
    """History and task tokens shared by every model."""

    def __init__(self, cfg: WAMConfig, *, rngs: nnx.Rngs):
        self.hist_in = nnx.Linear(cfg.d_z, cfg.width, rngs=rngs)
        self.task_in = nnx.Linear(cfg.d_task, cfg.width, rngs=rngs) if cfg.d_task else None
        self.n_tokens = cfg.n_hist + (1 if cfg.d_task else 0)

    def __call__(self, history: jax.Array, task: jax.Array) -> list[jax.Array]:
        tokens = [self.hist_in(history)]
        if self.task_in is not None:
            tokens.append(self.task_in(task)[..., None, :])
        return tokens


def _broadcast(tokens: list[jax.Array]) -> jax.Array:
    lead = jnp.broadcast_shapes(*(t.shape[:-2] for t in tokens))
    return jnp.concatenate([jnp.broadcast_to(t, lead + t.shape[-2:]) for t in tokens], axis=-2)


def _flat(*parts: tuple[jax.Array, int]) -> jax.Array:
    """Concatenates (array, number of trailing feature axes) pairs into one vector per sample [..., sum]."""
    parts = [(x, k) for x, k in parts if x is not None]
    lead = jnp.broadcast_shapes(*(x.shape[: x.ndim - k] for x, k in parts))
    flat = [jnp.broadcast_to(x, lead + x.shape[x.ndim - k :]).reshape(*lead, -1) for x, k in parts]
    return jnp.concatenate(flat, axis=-1)


class _FlatNet(nnx.Module):
    """in-projection, MLP backbone and zero-initialised head of the flat layout: [..., n_in] -> [..., n_out]."""

    def __init__(self, cfg: WAMConfig, n_in: int, n_out: int, depth: int, *, rngs: nnx.Rngs):
        self.flat_in = nnx.Linear(n_in, cfg.width, rngs=rngs)
        self.backbone = MLPBackbone(cfg.width, depth, cfg.mlp_ratio, cfg.cond_width, rngs=rngs, dtype=_dtype(cfg))
        self.flat_out = _head(cfg.width, n_out, rngs)

    def __call__(self, x: jax.Array, tau: jax.Array) -> jax.Array:
        return self.flat_out(self.backbone(self.flat_in(x), tau))


def _n_prefix(cfg: WAMConfig) -> int:
    """Size of the flattened history and task."""
    return cfg.n_hist * cfg.d_z + cfg.d_task


def _task_part(cfg: WAMConfig, task):
    return (task, 1) if cfg.d_task else (None, 1)


def _patch(z, a, stride: int):
    """z [..., n, d_z], a [..., n * stride, d_a] -> slot tokens' inputs [..., n, d_z + stride * d_a]."""
    lead = jnp.broadcast_shapes(z.shape[:-2], a.shape[:-2])
    a = a.reshape(*a.shape[:-2], z.shape[-2], stride * a.shape[-1])
    return jnp.concatenate([jnp.broadcast_to(z, lead + z.shape[-2:]), jnp.broadcast_to(a, lead + a.shape[-2:])], -1)


def _unpatch(y, d_z: int, d_a: int):
    """The inverse of `_patch` on outputs: [..., n, d_z + stride d_a] -> ([..., n, d_z], [..., n stride, d_a])."""
    return y[..., :d_z], y[..., d_z:].reshape(*y.shape[:-2], -1, d_a)


def _measured_parts(cfg: WAMConfig, z, measured) -> list:
    """The measured slots as a flat input reads them, [(W Y, 2), (W, 1)] (w = 0 where `measured` is None), for a
    model with `state_measured`; [] for one without, which refuses measured slots it was not trained on."""
    if not cfg.state_measured:
        if measured is not None:
            raise ValueError("this flow does not read measured slots (WAMConfig.state_measured is False)")
        return []
    y, w = (jnp.zeros_like(z), jnp.zeros(z.shape[:-1], z.dtype)) if measured is None else measured
    return [(w[..., None] * y, 2), (w, 1)]


class JointWAM(nnx.Module):
    """One velocity field over the joint chunk [Z; A] (DreamZero-like)."""

    def __init__(self, cfg: WAMConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        if cfg.token_layout == "flat":
            n_chunk = cfg.n_slots * cfg.d_z + cfg.horizon * cfg.d_a
            n_measured = cfg.n_slots * (cfg.d_z + 1) if cfg.state_measured else 0  # W Y and W per slot
            self.net = _FlatNet(cfg, _n_prefix(cfg) + n_chunk + n_measured, n_chunk, cfg.depth, rngs=rngs)
            return
        self.prefix = _Prefix(cfg, rngs=rngs)
        if cfg.token_layout == "slot":
            wide = cfg.d_z + cfg.state_stride * cfg.d_a
            self.slot_in, self.slot_out = nnx.Linear(wide, cfg.width, rngs=rngs), _head(cfg.width, wide, rngs)
            n = self.prefix.n_tokens + cfg.n_slots
        else:
            self.z_in = nnx.Linear(cfg.d_z, cfg.width, rngs=rngs)
            self.a_in = nnx.Linear(cfg.d_a, cfg.width, rngs=rngs)
            self.z_out = _head(cfg.width, cfg.d_z, rngs)
            self.a_out = _head(cfg.width, cfg.d_a, rngs)
            n = self.prefix.n_tokens + cfg.n_slots + cfg.horizon
        self.backbone = Backbone(cfg.width, cfg.depth, cfg.heads, cfg.mlp_ratio, n, rngs=rngs, dtype=_dtype(cfg))

    def __call__(self, z, a, tau, history, task, measured=None):
        """z [..., n_slots, d_z], a [..., H, d_a], tau [...] -> (v_z, v_a). `measured` (models with
        `state_measured`): (y [..., n_slots, d_z], w [..., n_slots]) as StateFlow reads them; None: w = 0."""
        cfg = self.cfg
        parts = _measured_parts(cfg, z, measured)
        if cfg.token_layout == "flat":
            y = self.net(_flat((history, 2), _task_part(cfg, task), (z, 2), (a, 2), *parts), tau)
            n = cfg.n_slots * cfg.d_z
            return (y[..., :n].reshape(*y.shape[:-1], cfg.n_slots, cfg.d_z),
                    y[..., n:].reshape(*y.shape[:-1], cfg.horizon, cfg.d_a))
        p = self.prefix.n_tokens
        if cfg.token_layout == "slot":
            h = self.backbone(_broadcast(self.prefix(history, task) + [self.slot_in(_patch(z, a, cfg.state_stride))]),
                              tau)
            return _unpatch(self.slot_out(h[..., p:, :]), cfg.d_z, cfg.d_a)
        h = self.backbone(_broadcast(self.prefix(history, task) + [self.z_in(z), self.a_in(a)]), tau)
        s = cfg.n_slots
        return self.z_out(h[..., p : p + s, :]), self.a_out(h[..., p + s :, :])


class StateFlow(nnx.Module):
    """v^Z(Z, tau; H): the state flow of a stage-wise WAM, and the state-only world model."""

    def __init__(self, cfg: WAMConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        if cfg.token_layout == "flat":
            n_z = cfg.n_slots * cfg.d_z
            n_measured = cfg.n_slots * (cfg.d_z + 1) if cfg.state_measured else 0  # W Y and W per slot
            self.net = _FlatNet(cfg, _n_prefix(cfg) + n_z + n_measured, n_z, cfg.depth, rngs=rngs)
            return
        self.prefix = _Prefix(cfg, rngs=rngs)
        self.z_in = nnx.Linear(cfg.d_z, cfg.width, rngs=rngs)
        n = self.prefix.n_tokens + cfg.n_slots
        self.backbone = Backbone(cfg.width, cfg.depth, cfg.heads, cfg.mlp_ratio, n, rngs=rngs, dtype=_dtype(cfg))
        self.z_out = _head(cfg.width, cfg.d_z, rngs)

    def __call__(self, z, tau, history, task, measured=None):
        """z [..., n_slots, d_z] -> v_z. `measured` (models with `state_measured`): (y [..., n_slots, d_z],
        w [..., n_slots]), the measured slots and their weights; None: nothing measured (w = 0)."""
        parts = _measured_parts(self.cfg, z, measured)
        if self.cfg.token_layout == "flat":
            y = self.net(_flat((history, 2), _task_part(self.cfg, task), (z, 2), *parts), tau)
            return y.reshape(*y.shape[:-1], self.cfg.n_slots, self.cfg.d_z)
        h = self.backbone(_broadcast(self.prefix(history, task) + [self.z_in(z)]), tau)
        return self.z_out(h[..., self.prefix.n_tokens :, :])


class ActionFlow(nnx.Module):
    """v^A(A, tau; H, C^Z): actions given history and the clean state context Phi_Z(Z_check)."""

    def __init__(self, cfg: WAMConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        if cfg.token_layout == "flat":  # the clean states enter the one vector directly (Phi_Z is its in-projection)
            n_a = cfg.horizon * cfg.d_a
            self.net = _FlatNet(cfg, _n_prefix(cfg) + cfg.n_slots * cfg.d_z + n_a, n_a, cfg.action_depth, rngs=rngs)
            return
        self.prefix = _Prefix(cfg, rngs=rngs)
        if cfg.token_layout == "slot":  # Phi_Z and the actions leading to each slot in one token
            self.slot_in = nnx.Linear(cfg.d_z + cfg.state_stride * cfg.d_a, cfg.width, rngs=rngs)
            self.a_out = _head(cfg.width, cfg.state_stride * cfg.d_a, rngs)
            n = self.prefix.n_tokens + cfg.n_slots
        else:
            self.ctx_in = nnx.Linear(cfg.d_z, cfg.width, rngs=rngs)  # Phi_Z: clean states -> context tokens
            self.a_in = nnx.Linear(cfg.d_a, cfg.width, rngs=rngs)
            self.a_out = _head(cfg.width, cfg.d_a, rngs)
            n = self.prefix.n_tokens + cfg.n_slots + cfg.horizon
        self.backbone = Backbone(cfg.width, cfg.action_depth, cfg.heads, cfg.mlp_ratio, n, rngs=rngs,
                                 dtype=_dtype(cfg))

    def __call__(self, a, tau, history, task, context):
        """a [..., H, d_a], context [..., n_slots, d_z] -> v_a."""
        cfg = self.cfg
        if cfg.token_layout == "flat":
            y = self.net(_flat((history, 2), _task_part(cfg, task), (context, 2), (a, 2)), tau)
            return y.reshape(*y.shape[:-1], cfg.horizon, cfg.d_a)
        if cfg.token_layout == "slot":
            h = self.backbone(_broadcast(self.prefix(history, task) +
                                         [self.slot_in(_patch(context, a, cfg.state_stride))]), tau)
            v = self.a_out(h[..., self.prefix.n_tokens :, :])
            return v.reshape(*v.shape[:-2], cfg.horizon, cfg.d_a)
        tokens = self.prefix(history, task) + [self.ctx_in(context), self.a_in(a)]
        h = self.backbone(_broadcast(tokens), tau)
        return self.a_out(h[..., self.prefix.n_tokens + cfg.n_slots :, :])


class StageWiseWAM(nnx.Module):
    """A state flow, then an action flow on the generated (refreshed) states (LingBot-VA-like)."""

    def __init__(self, cfg: WAMConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.state = StateFlow(cfg, rngs=rngs)
        self.action = ActionFlow(cfg, rngs=rngs)


class StateWorldModel(StateFlow):
    """State-only world model (no actions), for the prediction diagnostic."""


def build(cfg: WAMConfig, seed: int = 0) -> nnx.Module:
    """A freshly initialised model of `cfg.arch`."""
    rngs = nnx.Rngs(params=seed)
    return {"joint": JointWAM, "stagewise": StageWiseWAM, "world": StateWorldModel}[cfg.arch](cfg, rngs=rngs)


def backbones(model: nnx.Module) -> list:
    """The transformer backbones of a model (one for joint and world models, two for stage-wise; none for
    the flat layout, whose MLP blocks have no attention to lay out)."""
    if model.cfg.token_layout == "flat":
        return []
    if isinstance(model, StageWiseWAM):
        return [model.state.backbone, model.action.backbone]
    return [model.backbone]


def widen_for_observed(params: dict, old: WAMConfig, new: WAMConfig) -> dict:
    """The parameters of a model `old` that does not read o (observe_max 0) as a model `new` that does.

    The task input gains one feature, o / observe_max (models.condition_map.with_observed): its input weights
    start at zero, so the widened model is the old one for every o, and fine-tuning on observed windows
    begins from the old model's behaviour. Returns `params` unchanged if `old` already reads o as `new` does.
    """
    if old.observe_max == new.observe_max:
        return params
    if old.observe_max or dataclasses.replace(old, observe_max=new.observe_max) != new:
        raise ValueError(f"widen_for_observed widens a model with observe_max 0 into the same model with "
                         f"observe_max > 0; got {old} -> {new}")
    if old.token_layout != "flat" and not old.d_c:
        raise ValueError("a token-layout model without a task token cannot be widened to read o; train it anew")
    # Where the new input row goes: after the condition, at the end of the task token or of the flat vector's task.
    row = {"flat_in": old.n_hist * old.d_z + old.d_c, "task_in": old.d_c}

    def walk(tree, name=None):
        if isinstance(tree, dict):
            if name in row and "kernel" in tree:
                kernel = jnp.asarray(tree["kernel"])
                zero = jnp.zeros((1, kernel.shape[1]), kernel.dtype)
                i = row[name]
                return {**tree, "kernel": jnp.concatenate([kernel[:i], zero, kernel[i:]], axis=0)}
            return {k: walk(v, k) for k, v in tree.items()}
        return tree

    return walk(params)


def param_count(model: nnx.Module) -> int:
    """Number of trainable scalars."""
    return sum(int(x.size) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
