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
# # Bring your own model
#
# FBFM needs nothing from our models or simulator: any flow-matching velocity
# field `field(x, tau) -> v` (tau = 0 noise, tau = 1 data) can be guided. Here
# the "model" is a few lines of plain JAX: the exact flow of a correlated
# Gaussian over a joint chunk of 4 state slots and 8 actions. We guide it with
# a committed action prefix (RTC) and then with observed states (FBFM), and see
# the state residual move the actions through the cross-modal Jacobian.

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import fbfm_jax as fj

SMALL = os.environ.get("FBFM_NOTEBOOK_SIZE", "full") == "small"  # CI sets "small"

# %% [markdown]
# ## A velocity field in plain JAX
# Data X = [Z; A] ~ N(mu, Sigma), with states and actions correlated (actions
# follow the states they lead to). For the linear path X^tau = (1 - tau) eps + tau X
# the exact velocity is E[X - eps | X^tau], in closed form.

# %%
n_slots, horizon = 4, 8
dim = n_slots + horizon
t = np.concatenate([np.arange(1, n_slots + 1) * 2.0, np.arange(horizon)])
sigma = np.exp(-0.5 * ((t[:, None] - t[None, :]) / 2.5) ** 2) + 1e-3 * np.eye(dim)
mu = np.zeros(dim)
S, MU = jnp.asarray(sigma, jnp.float32), jnp.asarray(mu, jnp.float32)


def flat_field(x, tau):
    cov = (1 - tau) ** 2 * jnp.eye(dim) + tau**2 * S
    return MU + (tau * S - (1 - tau) * jnp.eye(dim)) @ jnp.linalg.solve(cov, x - tau * MU)


def field(x: fj.JointChunk, tau):
    """The same field on the joint pytree (states [n_slots, 1], actions [horizon, 1])."""
    v = flat_field(jnp.concatenate([x.z[:, 0], x.a[:, 0]]), tau)
    return fj.JointChunk(v[:n_slots, None], v[n_slots:, None])


# %% [markdown]
# ## One guided evaluation
# `guided_velocity` computes v + lam J^T P W (Y - x1_hat) with one `jax.vjp`.
# A state-only residual (action weight 0) still corrects the actions: that is
# the joint model's direct state-to-action path (eq. direct-state-to-action-correction).

# %%
key = jax.random.PRNGKey(0)
x = fj.JointChunk(jax.random.normal(key, (n_slots, 1)), jax.random.normal(jax.random.fold_in(key, 1), (horizon, 1)))
target = fj.JointChunk(jnp.full((n_slots, 1), 1.5), jnp.zeros((horizon, 1)))
weight = fj.joint_weights(jnp.array([1.0, 1.0, 0.0, 0.0]), jnp.zeros(horizon), d_z=1, d_a=1)
v, aux = fj.guided_velocity(field, x, 0.5, target, weight)
print("lam =", float(aux.lam), " |g_Z| =", float(jnp.linalg.norm(aux.g.z)), " |g_A| =", float(jnp.linalg.norm(aux.g.a)))

# %% [markdown]
# ## Whole chunks: NONE, RTC and FBFM from the same noise
# The sampler is a `lax.scan` over solver steps. A replayed stream of
# observations (`replay_world`) plays the environment: slot i is realized after
# 2 (i + 1) transitions and installed when the clock releases it.

# %%
K = 10 if SMALL else 40
# A "true" chunk drawn from the data distribution: its first actions were committed by the
# previous chunk, and its states are what the world shows while the new chunk is generated.
true = np.random.default_rng(1).multivariate_normal(mu, sigma).astype(np.float32)
delay = 4
committed = jnp.asarray(true[n_slots:, None])
observed = jnp.asarray(np.repeat(true[:2], 2)[:, None])  # latents of transitions 1..4 (slots at 2 and 4)
constraints = fj.Constraints(
    action_target=committed,
    action_weight=fj.action_weights(delay, delay, horizon, "zeros"),
    feedback=fj.feedback.feedback_init(jnp.zeros(1), n_slots, 1, horizon),
    offsets=fj.clock.slot_offsets(n_slots, 2),
)
schedule = fj.make_schedule(fj.flow_times(K), fj.clock.lockstep_clock(K, delay))
x0 = fj.JointChunk(jax.random.normal(key, (n_slots, 1)), jax.random.normal(jax.random.fold_in(key, 2), (horizon, 1)))


@jax.jit
def chunk(mode):
    res = fj.sample_joint(field, x0, constraints, fj.guidance_params(mode=mode), schedule,
                          world=fj.world.replay_world(), world_state=(observed, jnp.int32(0)),
                          overlap_actions=committed)
    return res.x, res.diagnostics


out = {m.name: chunk(int(m)) for m in fj.Mode}  # one compiled sampler, three modes

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3))
for name, (xs, _) in out.items():
    ax1.plot(np.asarray(xs.a[:, 0]), marker="o", label=name)
    ax2.plot(2 * np.arange(1, n_slots + 1), np.asarray(xs.z[:, 0]), marker="s", label=name)
ax1.plot(range(delay), np.asarray(committed[:delay, 0]), "k--", lw=3, alpha=0.4, label="committed")
ax2.plot([2, 4], true[:2], "k*", ms=12, label="observed")
ax1.set_title("actions")
ax2.set_title("state slots")
ax1.legend(fontsize=8)
ax2.legend(fontsize=8)
plt.tight_layout()

# %%
gap = {n: float(jnp.abs(xs.a[:delay] - committed[:delay]).max()) for n, (xs, _) in out.items()}
print("max gap to the committed prefix:", gap)
assert gap["RTC"] < 0.2 * gap["NONE"] and gap["FBFM"] < 0.2 * gap["NONE"]
slot_err = {n: float(jnp.abs(xs.z[0, 0] - true[0])) for n, (xs, _) in out.items()}
print("slot-1 error vs its observation:", slot_err)
assert slot_err["FBFM"] < slot_err["RTC"]

# %% [markdown]
# The diagnostics the scan stacks: the dynamic state mask filling up as the
# clock releases observations, and the correction norms per solver step.

# %%
d = out["FBFM"][1]
print("released transitions per evaluation:", np.asarray(d.released))
print("active state coordinates:          ", np.asarray(d.active_z).astype(int))
print("feedback version:                  ", np.asarray(d.version))
