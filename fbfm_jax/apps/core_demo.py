"""Interim `fbfm eval`: the core closed loop on a pure-JAX point mass with an untrained field.

This exercises the real rollout (waves, clock, feedback, hand-off) and shows the
masks at work (how closely each mode's chunk follows the committed actions); it
says nothing about task success. The shipped-checkpoint evaluation replaces it.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import masks, rollout
from fbfm_jax.masks import JointChunk


def main(argv) -> int:
    del argv
    horizon, stride, d_z, d_a = 16, 4, 4, 2
    n = horizon // stride

    def reset(key):
        return dict(p=jax.random.uniform(key, (2,), minval=-1, maxval=1), v=jnp.zeros(2))

    def step(s, a):
        v = 0.9 * s["v"] + 0.1 * jnp.clip(a, -1, 1)
        return dict(p=s["p"] + 0.1 * v, v=v)

    env = rollout.EnvFns(reset=reset, step=step, latent=lambda s: jnp.concatenate([s["p"], s["v"]]),
                         success=lambda s: jnp.linalg.norm(s["p"]) < 0.1, condition=lambda s: jnp.zeros(2))
    dim = n * d_z + horizon * d_a
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    w1 = jax.random.normal(k1, (dim + 3 * d_z, 64)) / np.sqrt(dim)
    w2 = jax.random.normal(k2, (64, dim)) / 8

    def field(x, tau, cond):
        f = jnp.concatenate([x.z.ravel(), x.a.ravel(), cond.history.ravel()])
        v = jnp.tanh(f @ w1 * (1 + tau)) @ w2
        return JointChunk(v[: n * d_z].reshape(n, d_z), v[n * d_z :].reshape(horizon, d_a))

    policy = rollout.JointPolicy(field=field, decode_action=lambda a: a, action_size=d_a)
    spec = rollout.RolloutSpec(arch="joint", horizon=horizon, state_stride=stride, n_hist=3, hist_stride=4,
                               episode_length=64, min_execution=8)
    episodes = 16
    ps = [rollout.rollout_params(horizon, mode=m, delay=8, execution=8) for m in masks.Mode for _ in range(episodes)]
    params = jax.tree.map(lambda *x: jnp.stack(x), *ps)
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(1), episodes), (3, 1))
    t0 = time.time()
    res = jax.jit(lambda p, k: rollout.evaluate(policy, env, spec, p, k))(params, keys)
    err = np.asarray(res.waves.prefix_error[:, 1:]).reshape(3, episodes, -1).mean(axis=(1, 2))
    print(f"core closed-loop demo ({3 * episodes} episodes, {time.time() - t0:.1f} s incl. compile)")
    for m, e in zip(masks.MODES, err, strict=True):
        print(f"  {m:5s} RMS gap between generated and committed overlap actions: {e:.4f}")
    return 0
