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
# # Gain sweeps in one compiled call
#
# `kp` and `p_z` are traced rollout parameters, so a sweep stacks (values x
# episodes) into one batch: one compile, every value on the same episode keys
# (paired). This reproduces the shape of the paper's App. E search: success and
# the maximum executed action norm against the state gain.

# %%
import os
import tempfile

import matplotlib.pyplot as plt

from fbfm_jax.apps import reporting, sweep

SMALL = os.environ.get("FBFM_NOTEBOOK_SIZE", "full") == "small"
EPISODES = 3 if SMALL else 64
# A fresh directory per run: results of an earlier run (another configuration)
# would otherwise be resumed or refused.
OUT = tempfile.mkdtemp(prefix="fbfm_notebook_")

# %%
kp = sweep.run(sweep.SweepConfig(task="push", arch="joint", param="kp",
                                 values=("0.001", "0.01", "0.1", "1", "10", "100"), episodes=EPISODES,
                                 name="notebook_kp", out=OUT, progress=False))
print(f"compiles: {kp['compiles']}")
assert kp["compiles"] == 1
print(reporting.table(kp["rows"], ["value", "successes", "episodes", "success", "max_action_norm", "correction_z"]))

# %%
# Twice the episodes per value: three values then make the kp sweep's batch, so its compiled
# program is reused (the preconditioner, like the gains, is a traced array).
pz = sweep.run(sweep.SweepConfig(task="push", arch="joint", param="p_z", values=("1", "rms", "l1"),
                                 episodes=2 * EPISODES, name="notebook_pz", out=OUT, progress=False))
print(reporting.table(pz["rows"], ["label", "value", "successes", "episodes", "success", "max_action_norm"]))

# %%
fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.2))
rows = sorted(kp["rows"], key=lambda r: r["value"])
a1.errorbar([r["value"] for r in rows], [r["success"] for r in rows],
            yerr=[[r["success"] - r["ci_low"] for r in rows], [r["ci_high"] - r["success"] for r in rows]],
            marker="o", capsize=3)
a1.set_xscale("log")
a1.set_xlabel("kp")
a1.set_ylabel("success (Wilson 95%)")
a2.plot([r["value"] for r in rows], [r["max_action_norm"] for r in rows], marker="o")
a2.set_xscale("log")
a2.set_yscale("log")
a2.set_xlabel("kp")
a2.set_ylabel("max executed action norm")
plt.tight_layout()
