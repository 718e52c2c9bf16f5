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
# # Quickstart: one wave under NONE, RTC and FBFM
#
# Load the shipped joint WAM for `push`, run the same episode (same initial
# state, same noise) under the three modes, and look at the chunk generated
# in wave 1: the first 8 actions were committed by wave 0's chunk and execute
# while wave 1 is generated; the states observed during those 8 steps are the
# feedback FBFM installs. Then a small paired evaluation.

# %%
import os
import tempfile

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import methods, reporting, wiring

SMALL = os.environ.get("FBFM_NOTEBOOK_SIZE", "full") == "small"  # CI sets "small"
TASK, ARCH, DELAY = "push", "joint", 8

# %%
cell = wiring.load_cell(TASK, ARCH, min_execution=DELAY)
cell = wiring.with_spec(cell, episode_length=3 * DELAY)  # three waves are enough to look at one
print(cell.spec)
horizon = cell.ckpt.config.horizon
names = ["none", "rtc", "fbfm"]
rows = [methods.method_params(m, horizon, delay=DELAY, execution=DELAY, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
        for m in names]
params = jax.tree.map(lambda *x: jnp.stack(x), *rows)
keys = jnp.tile(ev.episode_keys(0, TASK, 1), (3, 1))  # one episode, paired across the modes
metrics, res = jax.jit(wiring.program(cell, keep=True))(cell.ckpt.params, params, keys)

# %% [markdown]
# Wave 1 launched at t = 8: its committed prefix is wave 0's chunk shifted by 8.

# %%
w = 1
t1 = int(res.waves.t[0, w])
norm, env = cell.ckpt.normalizer, cell.env
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.4))
steps = t1 + np.arange(horizon)
committed = np.asarray(norm.a_inv(res.waves.committed[0, w]))
ax1.plot(steps[:DELAY], committed[:DELAY, 0], "k--", lw=4, alpha=0.35, label="committed (executing)")
for i, name in enumerate(names):
    ax1.plot(steps, np.asarray(norm.a_inv(res.waves.a_hat[i, w]))[:, 0], marker=".", label=name)
ax1.axvline(t1 + DELAY - 0.5, color="grey", lw=0.8)
ax1.set_xlabel("control step")
ax1.set_ylabel("pusher velocity command x")
ax1.legend(fontsize=8)
stride = cell.spec.state_stride
slot_t = t1 + stride * (1 + np.arange(cell.spec.n_slots))
real = np.asarray(env.decode(norm.z_inv(res.log.z[0, : slot_t[-1] + 1])))
ax2.plot(np.arange(len(real)), real[:, 2], "k", lw=2, alpha=0.35, label="realized puck x")
for i, name in enumerate(names):
    pred = np.asarray(env.decode(norm.z_inv(res.waves.z_hat[i, w])))
    ax2.plot(slot_t, pred[:, 2], marker="s", label=f"{name}: predicted slots")
ax2.axvspan(t1, t1 + DELAY, color="orange", alpha=0.1, label="observed during the solve")
ax2.set_xlabel("control step")
ax2.legend(fontsize=7)
plt.tight_layout()

# %%
gap = {n: float(metrics.prefix_error[i]) for i, n in enumerate(names)}
print("RMS gap between generated and committed actions over the delay prefix:", gap)
assert gap["rtc"] < gap["none"] and gap["fbfm"] < gap["none"]

# %% [markdown]
# ## A small paired evaluation
# Every method runs the same episodes (same keys), so the comparison is paired.

# %%
cfg = ev.EvalConfig(tasks=(TASK,), archs=(ARCH,), methods=("sync", "none", "rtc", "fbfm"),
                    episodes=4 if SMALL else 64, name="notebook_quickstart",
                    out=tempfile.mkdtemp(prefix="fbfm_notebook_"),  # fresh: never resume an old run
                    progress=False)
record = ev.run(cfg)
print(reporting.table(record["rows"], ["method", "successes", "episodes", "success", "ci_low", "ci_high",
                                       "prefix_error", "state_error", "max_action_norm"]))
