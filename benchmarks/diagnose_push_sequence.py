"""Where push_sequence fails: goal A reached or not, and what the puck does afterwards.

    python -m benchmarks.diagnose_push_sequence --arch joint --episodes 64 --out results/diagnose_push_sequence/run.json

Runs undisturbed synchronous episodes (s = 8, the competence setting) of a
push_sequence checkpoint and reads the realized states back from the episode
log: the fraction that reaches goal A (the stage flag), the step at which it
does, the success rate, and for those that reach A the puck's distance to goal
B at the moment of reaching A and 100 steps later. A second leg that moves the
puck away from B says the model, not the first leg, is the bottleneck. For the
episodes that reach A and still fail it reports how they end: the fraction
with the puck at rest (speed < 1 cm/s), the median pusher-puck distance (the
expert parks 0.115 m from the puck centre once it judges the puck on target),
and the puck's median offset from B across the A->B line and along it
(positive: short of B, on A's side).
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import write
from fbfm_jax import rollout


def ending_stats(final: np.ndarray, cond: np.ndarray) -> dict:
    """How failed episodes end: final observations [n, 9] and conditions [n, 4] (goal A xy, goal B xy)."""
    if not len(final):
        return {k: None for k in ("failed_fraction_puck_at_rest", "failed_median_pusher_to_puck_m",
                                  "failed_median_puck_to_b_m", "failed_median_offset_across_ab_m",
                                  "failed_median_offset_along_ab_m")}
    ab = cond[:, 0:2] - cond[:, 2:4]
    ab = ab / np.linalg.norm(ab, axis=-1, keepdims=True)
    off = final[:, 2:4] - cond[:, 2:4]  # puck minus goal B
    return {"failed_fraction_puck_at_rest": float(np.mean(np.linalg.norm(final[:, 6:8], axis=-1) < 0.01)),
            "failed_median_pusher_to_puck_m": float(np.median(np.linalg.norm(final[:, 0:2] - final[:, 2:4], axis=-1))),
            "failed_median_puck_to_b_m": float(np.median(np.linalg.norm(off, axis=-1))),
            "failed_median_offset_across_ab_m": float(np.median(np.abs(off[:, 0] * ab[:, 1] - off[:, 1] * ab[:, 0]))),
            "failed_median_offset_along_ab_m": float(np.median(np.sum(off * ab, -1)))}


def diagnose(arch: str, episodes: int, checkpoints: str, seed: int = 0) -> dict:
    from fbfm_jax.apps import eval as E
    from fbfm_jax.apps import methods as M
    from fbfm_jax.apps import wiring

    task = "push_sequence"
    cell = wiring.load_cell(task, arch, checkpoints=checkpoints, env_overrides=E.env_overrides("off"),
                            min_execution=8)
    ck = cell.ckpt.config
    row = M.method_params("sync", ck.horizon, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
    keys = E.episode_keys(seed, task, episodes)
    rows = jax.tree.map(lambda x: jnp.repeat(x[None], episodes, 0), row)
    metrics, res = jax.jit(wiring.program(cell, keep=True))(cell.ckpt.params, rows, keys)
    # The log holds latents in model coordinates: back to observations.
    obs = np.asarray(cell.env.encoder.decode(cell.ckpt.normalizer.z_inv(res.log.z)))
    t_done = np.asarray(res.log.t)  # steps executed; later log entries are padding
    cond = np.asarray(jax.vmap(lambda k: cell.env.condition(cell.env.reset(rollout.split_episode_key(k)[0])))(keys))
    length = cell.env.episode_length
    steps = np.arange(obs.shape[1])
    valid = steps[None, :] <= np.minimum(t_done, length)[:, None]
    stage = (obs[..., 8] > 0.5) & valid
    reached = stage.any(1)
    t_a = np.where(reached, stage.argmax(1), -1)
    puck = obs[..., 2:4]
    to_b = np.linalg.norm(puck - cond[:, None, 2:4], axis=-1)
    idx = np.where(reached)[0]
    later = np.minimum(t_a[idx] + 100, np.minimum(t_done[idx], length))
    at_a, after = to_b[idx, t_a[idx]], to_b[idx, later]
    success = np.asarray(metrics.success) > 0.5
    fail = np.where(reached & ~success)[0]
    end = np.minimum(t_done, length)[fail]
    ending = ending_stats(obs[fail, end], cond[fail])
    return {"task": task, "arch": arch, "checkpoints": checkpoints, "episodes": episodes,
            "success": float(np.mean(np.asarray(metrics.success))),
            "reached_goal_a": float(reached.mean()),
            "median_step_goal_a": float(np.median(t_a[idx])) if len(idx) else None,
            "median_puck_to_b_at_goal_a_m": float(np.median(at_a)) if len(idx) else None,
            "median_puck_to_b_100_steps_later_m": float(np.median(after)) if len(idx) else None,
            "fraction_moved_closer_to_b": float(np.mean(after < at_a)) if len(idx) else None,
            "failed_after_goal_a": int(len(fail)),
            **ending}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", default="joint")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--checkpoints", default=str(pathlib.Path(__file__).resolve().parents[1] / "checkpoints"))
    p.add_argument("--out", default="results/diagnose_push_sequence/run.json")
    a = p.parse_args(argv)
    record = diagnose(a.arch, a.episodes, a.checkpoints)
    print(record, flush=True)
    write(pathlib.Path(a.out), record, "benchmarks.diagnose_push_sequence")


if __name__ == "__main__":
    main()
