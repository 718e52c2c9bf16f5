"""Wiring of `models` and `sim` into the core: the one place that knows all three.

A `Cell` is one (task, architecture) pair: its environment as `EnvFns`, its
checkpoint, and the static `RolloutSpec` derived from both. Its `program`
returns a jittable function of (model params, rollout params, keys) that runs
a batch of episodes and reduces each to the per-episode metrics the
evaluation reports, on the device.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from fbfm_jax import rollout

DEFAULT_CHECKPOINTS = pathlib.Path(__file__).resolve().parents[2] / "checkpoints"


class Cell(NamedTuple):
    """A task and a model, ready to be rolled out."""

    task: str
    arch: str
    env: Any  # the sim task object
    env_fns: rollout.EnvFns
    ckpt: Any  # models.checkpoint.Checkpoint
    spec: rollout.RolloutSpec


def checkpoint_path(directory: str | pathlib.Path, task: str, arch: str) -> pathlib.Path:
    return pathlib.Path(directory) / f"{task}_{arch}.ckpt"


def env_fns(env, latent: Callable) -> rollout.EnvFns:
    """The sim task as core callables (`latent` maps an observation to model coordinates)."""
    return rollout.EnvFns(
        reset=env.reset,
        step=env.step,
        latent=lambda s: latent(s.obs),
        success=lambda s: s.metrics["success"] > 0.5,
        condition=env.condition,
    )


def load_cell(task: str, arch: str, *, checkpoints: str | pathlib.Path = DEFAULT_CHECKPOINTS,
              env_overrides: dict | None = None, dtype: str = "float32", **spec_overrides) -> Cell:
    """Loads the task and its checkpoint and derives the rollout spec.

    Args:
      task: a `sim.registry` name.
      arch: "joint" or "stagewise".
      checkpoints: directory holding `<task>_<arch>.ckpt`.
      env_overrides: task config overrides (e.g. disturbance settings).
      dtype: model compute dtype ("float32" or "bfloat16"; parameters stay float32).
      spec_overrides: RolloutSpec fields (num_steps, solver, clock, min_execution, ...).
    """
    from models import checkpoint, policy
    from sim import registry

    path = checkpoint_path(checkpoints, task, arch)
    if not path.is_file():
        raise ValueError(f"no checkpoint for task {task!r} and arch {arch!r} at {path}; "
                         f"train one with: fbfm train --task {task} --arch {arch} --out runs/{task}_{arch}")
    ckpt = checkpoint.load(path, task=task, arch=arch)
    if dtype != ckpt.config.dtype:
        from flax import nnx

        from models import wam

        config = dataclasses.replace(ckpt.config, dtype=dtype)
        ckpt = ckpt._replace(config=config, graphdef=nnx.split(wam.build(config), nnx.Param)[0])
    env = registry.load(task, env_overrides or None)
    cfg = ckpt.config
    fields = dict(arch=arch, horizon=cfg.horizon, state_stride=cfg.state_stride, n_hist=cfg.n_hist,
                  hist_stride=cfg.hist_stride, episode_length=env.episode_length, min_execution=cfg.horizon // 3)
    fields.update(spec_overrides)
    spec = rollout.RolloutSpec(**fields)
    return Cell(task, arch, env, env_fns(env, policy.latent_fn(env.encode, ckpt.normalizer)), ckpt, spec)


class EpisodeMetrics(NamedTuple):
    """Per-episode numbers the evaluation reports (each [B])."""

    success: jax.Array
    length: jax.Array
    max_action_norm: jax.Array
    clipped_fraction: jax.Array  # fraction of executed action coordinates outside [-1, 1] (the env clips them)
    state_error: jax.Array  # MSE of the first predicted state slot vs the realized latent (waves >= 1)
    state_error_slots: jax.Array  # [B, n_slots] the same per slot
    prefix_error: jax.Array  # RMS generated - committed over the delay prefix (waves >= 1)
    correction_z: jax.Array  # mean norm of lam * g on state coordinates
    correction_a: jax.Array  # mean norm of lam * g on action coordinates
    rejected_updates: jax.Array  # non-finite guided updates replaced by native ones
    feedback_rejected: jax.Array  # rejected feedback installs
    promotion_mismatches: jax.Array


def clipped_fraction(actions: jax.Array, episode_length: int) -> jax.Array:
    """Fraction of the executed action coordinates outside [-1, 1] ([T_log, d_a] log; the first T steps count).

    The log holds the decoded actions before the environment clips them to its range (sim.env.step), so
    this is the share of what the policy asked for that the environment did not do.
    """
    executed = (jnp.arange(actions.shape[0]) < episode_length)[:, None]
    outside = (jnp.abs(actions) > 1.0) & executed
    return jnp.sum(outside) / jnp.maximum(jnp.sum(executed) * actions.shape[1], 1)


def episode_metrics(res: rollout.EpisodeResult, spec: rollout.RolloutSpec) -> EpisodeMetrics:
    """Reduces an (unbatched) EpisodeResult to its metrics."""
    w = res.waves
    offsets = spec.state_stride * (1 + jnp.arange(spec.n_slots))
    when = w.t[:, None] + offsets[None, :]  # [W, n_slots] realization time of each slot
    real = res.log.z[jnp.minimum(when, res.log.z.shape[0] - 1)]
    valid = (when <= spec.episode_length) & (jnp.arange(spec.num_waves) >= 1)[:, None]
    mse = jnp.mean(jnp.square(w.z_hat - real), axis=-1)
    per_slot = jnp.sum(jnp.where(valid, mse, 0.0), 0) / jnp.maximum(jnp.sum(valid, 0), 1)
    later = jnp.arange(spec.num_waves) >= 1
    mean_later = lambda x: jnp.sum(jnp.where(later, x, 0.0)) / jnp.maximum(jnp.sum(later), 1)  # noqa: E731
    d = w.diagnostics
    return EpisodeMetrics(
        success=res.success, length=res.length, max_action_norm=res.max_action_norm,
        clipped_fraction=clipped_fraction(res.log.action, spec.episode_length),
        state_error=per_slot[0], state_error_slots=per_slot, prefix_error=mean_later(w.prefix_error),
        correction_z=mean_later(jnp.mean(d.correction_z, -1)), correction_a=mean_later(jnp.mean(d.correction_a, -1)),
        rejected_updates=jnp.sum(d.rejected), feedback_rejected=jnp.sum(w.feedback_rejected),
        promotion_mismatches=res.promotion_mismatches,
    )


def program(cell: Cell, spec: rollout.RolloutSpec | None = None, keep: bool = False):
    """A jittable `(params, rollout_params [B], keys [B]) -> EpisodeMetrics` (and results if keep)."""
    from models.policy import policy

    spec = spec or cell.spec

    def run(params, rparams, keys):
        pol = policy(cell.ckpt.graphdef, params, cell.ckpt.normalizer)
        res = rollout.evaluate(pol, cell.env_fns, spec, rparams, keys)
        metrics = jax.vmap(lambda r: episode_metrics(r, spec))(res)
        return (metrics, res) if keep else metrics

    return run


def with_spec(cell: Cell, **changes) -> Cell:
    return cell._replace(spec=dataclasses.replace(cell.spec, **changes))
