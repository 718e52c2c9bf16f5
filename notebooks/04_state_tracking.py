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
# # State tracking: the ball_collision coverage ablation
#
# The state-only world model predicts 30 slots (120 control steps, 6 s) of two
# rolling, colliding balls from a short history: open loop, or with FBFM
# feedback from the simulated episode covering the first 10, 20 or all 30
# slots (Section 5.4, App. F). The error is the ball-centre distance to the
# simulated reference.

# %%
import os
import tempfile

import matplotlib.pyplot as plt
import numpy as np

from fbfm_jax.apps import predict, reporting

SMALL = os.environ.get("FBFM_NOTEBOOK_SIZE", "full") == "small"
# A fresh directory per run: results of an earlier run (another configuration)
# would otherwise be resumed or refused.
OUT = tempfile.mkdtemp(prefix="fbfm_notebook_")

# %%
cfg = predict.PredictConfig(episodes=4 if SMALL else 64, num_steps=10 if SMALL else 20, name="notebook_predict",
                            out=OUT, progress=False)
record = predict.run(cfg)
print(reporting.table(record["rows"], ["coverage_slots", "mode", "mean_error_cm", "error_within_coverage_cm",
                                       "error_after_coverage_cm"]))
err = {r["coverage_slots"]: r["mean_error_cm"] for r in record["rows"]}
assert err[30] < err[0]

# %%
per_slot = np.asarray(record["per_slot_error_cm"])
times = np.asarray(record["slot_time_s"])
plt.figure(figsize=(6, 3.4))
for i, c in enumerate(cfg.coverage):
    plt.plot(times, per_slot[i], marker=".", label="open loop" if c == 0 else f"FBFM, {c} slots")
    if 0 < c < per_slot.shape[1]:
        plt.axvline(times[c - 1], ls="--", lw=0.8, color=f"C{i}")
plt.yscale("log")
plt.xlabel("time of the predicted slot (s)")
plt.ylabel("ball-centre error (cm)")
plt.legend(fontsize=8)

# %% [markdown]
# A strip of one episode: the simulated paths (solid) and each condition's predicted slots (dashed).

# %%
img = plt.imread(f"{OUT}/notebook_predict_strip.png")
plt.figure(figsize=(12, 3))
plt.imshow(img)
plt.axis("off")
