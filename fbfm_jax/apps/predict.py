"""`fbfm predict`: the state-prediction coverage ablation (Section 5.4, App. F).

On `ball_collision`, the state-only world model predicts 30 future slots
(stride 4: 120 control steps) from a launch history, open loop (mode NONE)
and with FBFM feedback covering the first third, two thirds or all of the
slots. The measurements come from the simulated reference episode (a
precomputed feedback sequence, replayed through the clock: released across
the active solve). The per-slot ball-centre error against the reference is
the paper's "ball-centre error" analogue, in centimetres.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import clock, feedback, masks, rollout, samplers, solvers
from fbfm_jax.apps import flags, provenance, reporting, wiring
from fbfm_jax.apps.config import ClockName
from fbfm_jax.world import replay_world


@dataclasses.dataclass(frozen=True)
class PredictConfig:
    """Flags of `fbfm predict`: the world model's state prediction against feedback coverage."""

    task: str = "ball_collision"
    """scene with a world-model checkpoint (TASK_world.ckpt in --checkpoints)"""
    episodes: int = 64
    """simulated reference episodes: an integer in [1, 10^6]"""
    coverage: tuple[int, ...] = (0, 10, 20, 30)
    """slots with feedback, one or more integers in [0, n_slots] (0: open loop; the shipped model has 30)"""
    launch: int = 40
    """control step of the launch, where the history ends: an integer >= 0 (launch + horizon within the
    episode)"""
    num_steps: int = 20
    """solver steps: an integer in [1, 1000]"""
    clock: ClockName = "uniform"
    """release schedule of the measurements over the solve (fbfm_jax.clock.CLOCKS)"""
    kp: float = 1.0
    """proportional state gain: a finite number > 0"""
    beta: float = 10.0
    """cap of the guidance weight lambda(tau): a finite number > 0"""
    seed: int = 0
    """seed of the reference episodes and the noise: an integer in [0, 2^31 - 2]"""
    name: str = "predict"
    """run name: results go to OUT/NAME.json, .csv, .png; a plain name (letters, digits, '-', '_', '.')"""
    out: str = "results"
    """directory of the results"""
    checkpoints: str = str(wiring.DEFAULT_CHECKPOINTS)
    """directory holding TASK_world.ckpt"""
    progress: bool = True
    """print progress (accepted for symmetry with the other commands; the run is one compiled call)"""

    def __post_init__(self):
        flags.finite_floats(self)
        flags.numbers(self, {"episodes": (1, 10**6, {"integer": True}), "coverage": (0, None, {"integer": True}),
                             "launch": (0, None, {"integer": True}), "num_steps": (1, 1000, {"integer": True}),
                             "kp": (0, None, {"lo_open": True}), "beta": (0, None, {"lo_open": True}),
                             "seed": (0, 2**31 - 2, {"integer": True})})
        if not self.coverage:
            raise flags.FlagError("coverage", "one or more slot counts >= 0", "nothing")
        flags.choice("clock", self.clock, tuple(clock.CLOCKS))
        flags.plain_name("name", self.name)


def _reference(env, keys, length: int):
    """Simulated episodes (no agent): observations [E, length + 1, d_obs]."""
    def one(key):
        s0 = env.reset(key)

        def step(s, _):
            s = env.step(s, jnp.zeros((env.action_size,)))
            return s, s.obs

        _, obs = jax.lax.scan(step, s0, None, length=length)
        return jnp.concatenate([s0.obs[None], obs], 0)

    return jax.jit(jax.vmap(one))(keys)


def predict_fn(ckpt, cfg: PredictConfig):
    """(latents [T+1, d_z], coverage [], key) -> predicted slots [n_slots, d_z] (normalised)."""
    from models.policy import world_field

    mc = ckpt.config
    offsets = clock.slot_offsets(mc.n_slots, mc.state_stride)
    taus = solvers.flow_times(cfg.num_steps)
    make_clock = clock.CLOCKS[cfg.clock]

    def run(params, latents, coverage, key):
        field = world_field(ckpt.graphdef, params, ckpt.normalizer)
        t0 = cfg.launch
        hist_t = jnp.maximum(t0 - mc.hist_stride * (mc.n_hist - 1 - jnp.arange(mc.n_hist)), 0)
        cond = rollout.Condition(history=latents[hist_t], task=jnp.zeros((mc.d_c,)))
        n_meas = coverage * mc.state_stride  # transitions whose latents are measured
        future = jax.lax.dynamic_slice_in_dim(latents, t0 + 1, mc.horizon, axis=0)
        sched = samplers.make_schedule(taus, make_clock(cfg.num_steps, n_meas))
        mode = jnp.where(coverage > 0, masks.Mode.FBFM, masks.Mode.NONE)
        res = samplers.sample_states(
            lambda z, tau: field(z, tau, cond), jax.random.normal(key, (mc.n_slots, mc.d_z)),
            feedback.feedback_init(latents[t0], mc.n_slots, mc.d_z, mc.horizon), offsets,
            samplers.guidance_params(mode=mode, kp=cfg.kp, beta=cfg.beta), sched,
            world=replay_world(), world_state=(future, jnp.zeros((), jnp.int32)))
        return res.x

    return run


def run(cfg: PredictConfig) -> dict:
    from models import checkpoint
    from sim import registry

    path = wiring.checkpoint_path(cfg.checkpoints, cfg.task, "world")
    if not path.is_file():
        raise ValueError(f"no world model at {path}; train one with: fbfm train --task {cfg.task} --arch world")
    ckpt = checkpoint.load(path, task=cfg.task, arch="world")
    mc = ckpt.config
    if max(cfg.coverage) > mc.n_slots:
        raise flags.FlagError("coverage", f"slot counts in [0, {mc.n_slots}] (the model's slots)", cfg.coverage)
    env = registry.load(cfg.task)
    length = cfg.launch + mc.horizon
    if length > env.episode_length:
        raise flags.FlagError("launch", f"an integer in [0, {env.episode_length - mc.horizon}] (launch + the "
                              f"{mc.horizon}-step horizon within the {env.episode_length}-step episode)", cfg.launch)
    t_start = time.time()
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.episodes)
    obs = _reference(env, keys, length)
    latents = ckpt.normalizer.z(env.encode(obs))
    fn = jax.jit(jax.vmap(jax.vmap(predict_fn(ckpt, cfg), in_axes=(None, None, 0, None)), in_axes=(None, 0, None, 0)))
    cov = jnp.asarray(cfg.coverage, jnp.int32)
    noise_keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 1), cfg.episodes)
    z_hat = np.asarray(fn(ckpt.params, latents, cov, noise_keys))  # [E, C, n_slots, d_z]
    pred_obs = np.asarray(env.decode(ckpt.normalizer.z_inv(z_hat)))
    slot_t = cfg.launch + mc.state_stride * (1 + np.arange(mc.n_slots))
    ref = np.asarray(obs)[:, slot_t]  # [E, n_slots, d_obs]
    n_pos = 4  # two balls, xy each (sim.ball_collision's observation layout)
    err = np.linalg.norm((pred_obs[..., :n_pos] - ref[:, None, :, :n_pos]).reshape(*pred_obs.shape[:3], 2, 2), axis=-1)
    per_slot_cm = 100.0 * err.mean(axis=(0, 3))  # [C, n_slots]
    rows = [{"coverage_slots": int(c), "mode": "open loop" if c == 0 else "FBFM",
             "mean_error_cm": float(per_slot_cm[i].mean()),
             "error_after_coverage_cm": float(per_slot_cm[i, c:].mean()) if c < mc.n_slots else float("nan"),
             "error_within_coverage_cm": float(per_slot_cm[i, :c].mean()) if c else float("nan")}
            for i, c in enumerate(cfg.coverage)]
    record = {"config": dataclasses.asdict(cfg), "provenance": provenance.record(), "rows": rows,
              "per_slot_error_cm": per_slot_cm.tolist(), "slot_time_s": (slot_t * env.dt).tolist(),
              "wall_s": time.time() - t_start}
    out = pathlib.Path(cfg.out)
    reporting.write_json(out / f"{cfg.name}.json", record)
    reporting.write_csv(out / f"{cfg.name}.csv", rows)
    plot(out / f"{cfg.name}.png", cfg, per_slot_cm, slot_t * env.dt, mc.state_stride * env.dt)
    plot_strip(out / f"{cfg.name}_strip.png", np.asarray(obs)[0], pred_obs[0], cfg, slot_t)
    return record


def plot(path, cfg: PredictConfig, per_slot_cm, times, slot_dt) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for i, c in enumerate(cfg.coverage):
        line, = ax.plot(times, per_slot_cm[i], marker=".", label="open loop" if c == 0 else f"FBFM, {c} slots")
        if 0 < c < per_slot_cm.shape[1]:
            ax.axvline(times[0] + (c - 0.5) * slot_dt, color=line.get_color(), ls="--", lw=0.8)
    ax.set_xlabel("time of the predicted slot (s)")
    ax.set_ylabel("ball-centre error (cm)")
    ax.set_yscale("log")
    ax.set_title(f"{cfg.task}: prediction error vs feedback coverage ({cfg.episodes} episodes)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    reporting.save_figure(fig, path)
    plt.close(fig)


def plot_strip(path, obs, pred_obs, cfg: PredictConfig, slot_t) -> None:
    """Top-down ball paths of one episode: reference and each condition's prediction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(cfg.coverage), figsize=(2.6 * len(cfg.coverage), 2.8), squeeze=False)
    for ax, i in zip(axes[0], range(len(cfg.coverage)), strict=True):
        for b, colour in ((0, "tab:orange"), (1, "tab:blue")):
            ax.plot(obs[slot_t, 2 * b], obs[slot_t, 2 * b + 1], color=colour, lw=2, alpha=0.35, label="reference")
            ax.plot(pred_obs[i, :, 2 * b], pred_obs[i, :, 2 * b + 1], color=colour, ls="--", marker=".", ms=3)
        c = cfg.coverage[i]
        ax.set_title("open loop" if c == 0 else f"FBFM {c} slots", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("solid: simulated reference, dashed: predicted slots", fontsize=8)
    fig.tight_layout()
    reporting.save_figure(fig, path)
    plt.close(fig)


def main(cfg: PredictConfig) -> int:
    record = run(cfg)
    print(reporting.table(record["rows"], ["coverage_slots", "mode", "mean_error_cm", "error_within_coverage_cm",
                                           "error_after_coverage_cm"]))
    print(f"\nwrote {cfg.out}/{cfg.name}.json, .csv, .png, _strip.png ({record['wall_s']:.0f} s)")
    return 0
