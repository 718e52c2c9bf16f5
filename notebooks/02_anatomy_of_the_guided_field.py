# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Anatomy of the guided field
#
# The pieces of v + lam J^T P W (Y - x1_hat) (eq. fbfm-guided-field) one at a
# time: the guidance weight lam, the prefix schedules of the action mask, the
# dynamic state mask under the clock, the correction norms per solver step,
# and the joint model's cross-modal correction (a state residual in, an
# action correction out).

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import fbfm_jax as fj
from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import methods, wiring

SMALL = os.environ.get("FBFM_NOTEBOOK_SIZE", "full") == "small"

# %% [markdown]
# ## lam against tau
# lam = min(beta, (1 - tau) / (tau r2)), r2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2): large at both
# ends of the flow, clipped by beta, never below 2.

# %%
plt.figure()
tau = jnp.linspace(0, 1, 201)
for beta in (2.5, 5.0, 10.0, 100.0):
    plt.plot(tau, fj.guidance_weight(tau, beta), label=f"beta = {beta:g}")
plt.yscale("log")
plt.xlabel("tau")
plt.ylabel("lam")
plt.legend()

# %% [markdown]
# ## Prefix schedules of the action mask
# Weight 1 on the committed `delay` steps, a ramp to 0 until the end of the overlap.

# %%
plt.figure()
H = 24
for name in fj.masks.PREFIX_SCHEDULES:
    plt.step(range(H), fj.prefix_weights(8, 16, H, name), where="mid", label=name)
plt.xlabel("chunk position")
plt.ylabel("W^A")
plt.legend()

# %% [markdown]
# ## The dynamic state mask under the clock
# With 10 solver evaluations over 8 committed actions (one release per action,
# DreamZero's lockstep clock), slot i (realized after 4 (i + 1) transitions)
# switches on at its release step.

# %%
K, delay, n_slots = 10, 8, 6
release = fj.clock.slot_release_steps(fj.clock.lockstep_clock(K, delay), fj.clock.slot_offsets(n_slots, 4))
plt.figure()
mask = np.stack([np.asarray(fj.state_weights(release, k)) for k in range(K)])
plt.imshow(mask.T, aspect="auto", cmap="Greens", origin="lower")
plt.xlabel("solver evaluation k")
plt.ylabel("state slot i")
plt.title(f"W^Z; release steps {np.asarray(release).tolist()} (K + 1 = never)")

# %% [markdown]
# ## Correction norms per solver step in a closed-loop FBFM episode

# %%
cell = wiring.with_spec(wiring.load_cell("push", "joint", min_execution=8), episode_length=40 if SMALL else 150)
row = methods.method_params("fbfm", 24, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
params = jax.tree.map(lambda x: x[None], row)
_, res = jax.jit(wiring.program(cell, keep=True))(cell.ckpt.params, params, ev.episode_keys(0, "push", 1))
d = res.waves.diagnostics
fig, axes = plt.subplots(1, 3, figsize=(12, 3))
for w in range(1, d.tau.shape[1]):
    axes[0].plot(np.asarray(d.correction_z[0, w]), color="C0", alpha=0.4)
    axes[1].plot(np.asarray(d.correction_a[0, w]), color="C1", alpha=0.4)
    axes[2].plot(np.asarray(d.active_z[0, w]), color="C2", alpha=0.4)
titles = ["|lam g_Z| (state coordinates)", "|lam g_A| (action coordinates)", "active state coords"]
for ax, title in zip(axes, titles, strict=True):
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("solver evaluation")
plt.tight_layout()

# %% [markdown]
# ## The cross-modal correction of the joint model
# A residual on the observed state slots only (action weight 0): the action
# block of J^T e is J_ZA^T e_Z, nonzero because the learned field couples them.

# %%
from fbfm_jax.apps.wiring import checkpoint_path  # noqa: E402
from models import checkpoint  # noqa: E402
from models.policy import policy  # noqa: E402

ck = checkpoint.load(checkpoint_path(wiring.DEFAULT_CHECKPOINTS, "push", "joint"))
pol = policy(ck.graphdef, ck.params, ck.normalizer)
cfg = ck.config
cond = fj.rollout.Condition(history=jnp.zeros((cfg.n_hist, cfg.d_z)), task=jnp.zeros(cfg.d_c))
x = fj.JointChunk(jax.random.normal(jax.random.PRNGKey(0), (cfg.n_slots, cfg.d_z)),
                  jax.random.normal(jax.random.PRNGKey(1), (cfg.horizon, cfg.d_a)))
target = fj.JointChunk(jnp.ones((cfg.n_slots, cfg.d_z)) * 0.3, jnp.zeros((cfg.horizon, cfg.d_a)))
w_state_only = fj.joint_weights(jnp.array([1.0, 1.0] + [0.0] * (cfg.n_slots - 2)), jnp.zeros(cfg.horizon),
                                cfg.d_z, cfg.d_a)
plt.figure()
taus = np.linspace(0.05, 0.95, 10)
g_a = [float(jnp.linalg.norm(fj.guided_velocity(lambda x_, t_: pol.field(x_, t_, cond), x, t, target,
                                                w_state_only)[1].g.a)) for t in taus]
plt.plot(taus, g_a, marker="o")
plt.xlabel("tau")
plt.ylabel("|J_ZA^T e_Z|")
plt.title("action correction from a state residual alone")
assert min(g_a) > 0.0
