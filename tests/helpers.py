"""Shared test utilities: small random fields and a compilation counter."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

from fbfm_jax.masks import JointChunk

_TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


@contextlib.contextmanager
def count_traces():
    """Counts jaxpr traces (in-memory jit cache misses: a retrace means a recompile)."""
    box = {"n": 0}

    def listener(event, duration, **kwargs):
        if event == _TRACE_EVENT:
            box["n"] += 1

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield box
    finally:
        monitoring.unregister_event_duration_listener(listener)


def x64():
    """Context manager enabling float64 for a reference computation (jax 0.10 and 0.11)."""
    enable = getattr(jax, "enable_x64", None)
    if enable is None:  # pragma: no cover - older layouts
        from jax.experimental import enable_x64 as enable
    return enable(True)


def mlp_field(key, dim: int, width: int = 32, cond_dim: int = 0, scale: float = 1.0):
    """A random 2-layer tanh MLP velocity field on flat vectors, `field(x, tau[, c])`."""
    k1, k2, k3 = jax.random.split(key, 3)
    w1 = jax.random.normal(k1, (dim + cond_dim + 1, width)) / np.sqrt(dim + 1)
    w2 = scale * jax.random.normal(k2, (width, dim)) / np.sqrt(width)
    b = 0.1 * jax.random.normal(k3, (width,))

    def field(x, tau, c=None):
        parts = [x, jnp.broadcast_to(tau, x.shape[:-1] + (1,))]
        if cond_dim:
            parts.append(c)
        return jnp.tanh(jnp.concatenate(parts, -1) @ w1 + b) @ w2

    return field


def joint_field(key, n_slots: int, d_z: int, horizon: int, d_a: int, coupled: bool = True, width: int = 32):
    """A random joint field over JointChunk; block-diagonal (no Z-A coupling) if not coupled."""
    kz, ka, kj = jax.random.split(key, 3)
    nz, na = n_slots * d_z, horizon * d_a
    if coupled:
        f = mlp_field(kj, nz + na, width)

        def field(x: JointChunk, tau):
            v = f(jnp.concatenate([x.z.ravel(), x.a.ravel()]), tau)
            return JointChunk(v[:nz].reshape(x.z.shape), v[nz:].reshape(x.a.shape))
    else:
        fz, fa = mlp_field(kz, nz, width), mlp_field(ka, na, width)

        def field(x: JointChunk, tau):
            return JointChunk(fz(x.z.ravel(), tau).reshape(x.z.shape), fa(x.a.ravel(), tau).reshape(x.a.shape))

    return field


def flat(x: JointChunk) -> jax.Array:
    return jnp.concatenate([x.z.ravel(), x.a.ravel()])


def tree_equal(a, b) -> bool:
    """Bitwise equality of two pytrees of arrays."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


TINY_MODEL = dict(horizon=16, state_stride=4, n_hist=2, hist_stride=4, width=32, depth=1, heads=2, action_depth=1)


def save_random_checkpoint(directory, task, arch, seed=0, **overrides):
    """A tiny untrained checkpoint with random heads (a generic non-trivial field) for `task`."""
    from flax import nnx

    from fbfm_jax.apps import wiring
    from models import checkpoint, wam
    from models.config import WAMConfig
    from models.normalize import Normalizer
    from sim import registry

    env = registry.load(task)
    cfg = WAMConfig(arch=arch, d_z=env.latent_size, d_a=0 if arch == "world" else env.action_size,
                    d_c=env.condition_size, **(TINY_MODEL | overrides))
    params = randomize_heads(nnx.to_pure_dict(nnx.split(wam.build(cfg, seed), nnx.Param)[1]), seed)
    z, a, c = jnp.zeros(cfg.d_z), jnp.zeros(cfg.d_a), jnp.zeros(cfg.d_c)
    norm = Normalizer(z - 1, z + 1, a - 1, a + 1, c - 1, c + 1)
    checkpoint.save(wiring.checkpoint_path(directory, task, arch), cfg, params, norm, {"task": task, "arch": arch})


def randomize_heads(params: dict, seed: int = 0, scale: float = 0.2) -> dict:
    """Random output heads and adaLN modulations: an untrained model is v = 0 (zero-initialised
    heads); this makes it a generic, non-trivial field for structural tests."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(params)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    new = [scale * jax.random.normal(k, v.shape) if any(s in jax.tree_util.keystr(p) for s in ("out", "ada", "final"))
           else v for k, (p, v) in zip(keys, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, new)


def app_checkpoints(directory):
    """The tiny untrained checkpoints the command tests (test_apps*.py) run on: push joint and stage-wise, and
    a ball_collision world model."""
    save_random_checkpoint(directory, "push", "joint")
    save_random_checkpoint(directory, "push", "stagewise")
    save_random_checkpoint(directory, "ball_collision", "world", horizon=40, state_stride=4)
    return directory


def eval_config(ckpts, out, **kw):
    """A small `fbfm eval` config on `app_checkpoints` (NONE, RTC, FBFM on push / joint, 3 episodes, K = 4)."""
    from fbfm_jax.apps import eval as ev

    base = dict(tasks=("push",), archs=("joint",), methods=("none", "rtc", "fbfm"), episodes=3, num_steps=4,
                action_steps=4, checkpoints=str(ckpts), out=str(out), progress=False)
    return ev.EvalConfig(**(base | kw))
