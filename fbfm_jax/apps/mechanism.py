"""`fbfm mechanism`: the paper's mechanism analysis (Section 5.2) on held-out demonstrations.

Each analysed wave is a demonstration window: the launch history, the
executed actions of the next `delay` steps as the committed prefix, and the
realized latents of those steps as state feedback.

* Stage-wise (context switch): the full stage-wise sampler runs under RTC and
  under FBFM from the same noise; then only the installed state context is
  switched (RTC's unrefreshed Z_hat vs FBFM's refreshed Z_check) while the
  history, action noise, action constraint and schedule stay fixed, and the
  fresh actions (positions delay..H-1) are compared. The repeat floor is the
  same-context repeat: bitwise zero here (XLA is deterministic), so we also
  give the bf16-compute repeat of the RTC context, the numerical floor of the
  paper's BF16 setting. Also the next-state latent MSE of the two modes.
* Joint (direct correction): the action-coordinate correction lam J_ZA^T e_Z
  that a state residual alone produces (action mask off), its size against
  the state correction, and its effect on the fresh actions.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import clock, feedback, guidance, masks, rollout, samplers, solvers
from fbfm_jax.apps import flags, provenance, reporting, wiring
from fbfm_jax.apps.config import Task
from fbfm_jax.masks import JointChunk
from fbfm_jax.world import replay_world


@dataclasses.dataclass(frozen=True)
class MechanismConfig:
    """Flags of `fbfm mechanism`: the context-switch and cross-modal correction analysis (Section 5.2)."""

    task: Task = "push"
    """task whose joint and stage-wise checkpoints are analysed"""
    windows: int = 256
    """analysed waves (held-out demonstration windows): an integer in [1, 10^6]"""
    delay: int = 8
    """committed actions of each wave (its prefix and feedback): an integer in [1, H/2]"""
    num_steps: int = 10
    """solver steps (stage-wise: of the state flow): an integer in [1, 1000]"""
    action_steps: int = 10
    """solver steps of the stage-wise action flow: an integer in [1, 1000]"""
    kp: float = 1.0
    """proportional state gain: a finite number > 0"""
    beta: float = 10.0
    """cap of the guidance weight lambda(tau): a finite number > 0"""
    data: str = ""
    """demonstration directory ('' : data/TASK, generated if missing)"""
    data_episodes: int = 64
    """demonstration episodes to generate when there are none: an integer in [1, 10^6]"""
    seed: int = 0
    """seed of the window draw and the noise: an integer in [0, 2^31 - 8]"""
    name: str = "mechanism"
    """run name: results go to OUT/NAME.json, .csv, .png; a plain name (letters, digits, '-', '_', '.')"""
    out: str = "results"
    """directory of the results"""
    checkpoints: str = str(wiring.DEFAULT_CHECKPOINTS)
    """directory holding TASK_joint.ckpt and TASK_stagewise.ckpt"""
    progress: bool = True
    """show progress while demonstrations are generated"""

    def __post_init__(self):
        flags.finite_floats(self)
        flags.numbers(self, {"windows": (1, 10**6, {"integer": True}), "delay": (1, None, {"integer": True}),
                             "num_steps": (1, 1000, {"integer": True}), "action_steps": (1, 1000, {"integer": True}),
                             "kp": (0, None, {"lo_open": True}), "beta": (0, None, {"lo_open": True}),
                             "data_episodes": (1, 10**6, {"integer": True}),
                             "seed": (0, 2**31 - 8, {"integer": True})})
        flags.choice("task", self.task, Task.__args__)
        flags.plain_name("name", self.name)


def _windows(cfg: MechanismConfig, ckpt, env):
    """Held-out demonstration windows in model coordinates: history, task, actions, future latents."""
    from sim import data as sim_data

    root = pathlib.Path(cfg.data or f"data/{cfg.task}")
    if not (root / "meta.json").is_file():
        sim_data.generate(sim_data.DataConfig(task=cfg.task, episodes=cfg.data_episodes, out=str(root),
                                              seed=cfg.seed + 7), progress=cfg.progress)
    demo = sim_data.load(str(root))
    mc, norm = ckpt.config, ckpt.normalizer
    z = norm.z(env.encode(jnp.asarray(demo["obs"])))
    a = norm.a(jnp.asarray(demo["action"]))  # executed actions: what the committed prefix really was
    c = jnp.asarray(demo["condition"])
    rng = np.random.default_rng(cfg.seed)
    e = rng.integers(0, z.shape[0], cfg.windows)
    t = rng.integers(0, z.shape[1] - 1 - mc.horizon + 1, cfg.windows)
    hist_t = np.maximum(t[:, None] - mc.hist_stride * (mc.n_hist - 1 - np.arange(mc.n_hist)), 0)
    fut = t[:, None] + 1 + np.arange(mc.horizon)
    return dict(history=z[e[:, None], hist_t], task=c[e], launch=z[e, t],
                actions=a[e[:, None], t[:, None] + np.arange(mc.horizon)], future=z[e[:, None], fut])


def _constraints(mc, w, delay):
    offsets = clock.slot_offsets(mc.n_slots, mc.state_stride)
    weight = masks.action_weights(delay, delay, mc.horizon, "zeros")
    return samplers.Constraints(w["actions"], weight, feedback.feedback_init(w["launch"], mc.n_slots, mc.d_z,
                                                                             mc.horizon), offsets)


def stagewise_analysis(cfg: MechanismConfig, ckpt, w) -> dict:
    from models.policy import policy as make_policy

    mc = ckpt.config
    bf16 = ckpt._replace(graphdef=_graphdef(dataclasses.replace(mc, dtype="bfloat16")))
    rz, ra = samplers.split_clock(clock.lockstep_clock(cfg.num_steps + cfg.action_steps, cfg.delay), cfg.num_steps)
    sz = samplers.make_schedule(solvers.flow_times(cfg.num_steps), rz)
    sa = samplers.make_schedule(solvers.flow_times(cfg.action_steps), ra)
    rtc = samplers.guidance_params(mode=masks.Mode.RTC, kp=cfg.kp, beta=cfg.beta)
    fbfm = samplers.guidance_params(mode=masks.Mode.FBFM, kp=cfg.kp, beta=cfg.beta)

    def one(params, wi, key):
        pol = make_policy(ckpt.graphdef, params, ckpt.normalizer)
        pol16 = make_policy(bf16.graphdef, params, ckpt.normalizer)
        cond = rollout.Condition(wi["history"], wi["task"])
        cons = _constraints(mc, wi, cfg.delay)
        kz, ka = jax.random.split(key)
        z0, a0 = jax.random.normal(kz, (mc.n_slots, mc.d_z)), jax.random.normal(ka, (mc.horizon, mc.d_a))

        def full(gp):
            return samplers.sample_stagewise(
                rollout.stagewise_state_field(pol, cond), lambda a, t, ctx: pol.action_field(a, t, cond, ctx),
                z0, a0, cons, gp, sz, sa, measured=pol.reads_measured, world=replay_world(),
                world_state=(wi["future"], jnp.zeros((), jnp.int32)), overlap_actions=wi["actions"])

        r_rtc, r_fbfm = full(rtc), full(fbfm)

        def actions_with(context, p):
            # The action flow alone, RTC's action guidance, one fixed context: only the context differs.
            taus = solvers.flow_times(cfg.action_steps)

            def step(a, k):
                v, aux = guidance.guided_velocity(lambda a_, t_: p.action_field(a_, t_, cond, context), a, taus[k],
                                                  wi["actions"], cons.action_weight[:, None], beta=cfg.beta)
                return a + (taus[k + 1] - taus[k]) * v, aux.v

            return jax.lax.scan(step, a0, jnp.arange(cfg.action_steps))

        a_r, v_r = actions_with(r_rtc.context, pol)
        a_f, v_f = actions_with(r_fbfm.context, pol)
        a_r2, _ = actions_with(r_rtc.context, pol)
        a_16, v_16 = actions_with(r_rtc.context, pol16)
        fresh = lambda x: x[cfg.delay :]  # noqa: E731
        rms = lambda x, y: jnp.sqrt(jnp.mean(jnp.square(fresh(x) - fresh(y))))  # noqa: E731
        vrms = lambda x, y: jnp.sqrt(jnp.mean(jnp.square(x - y), axis=(1, 2)))  # noqa: E731
        real = wi["future"][mc.state_stride - 1]
        return dict(switch=rms(a_f, a_r), repeat=rms(a_r2, a_r), floor_bf16=rms(a_16, a_r),
                    v_switch=vrms(v_f, v_r), v_floor=vrms(v_16, v_r),
                    mse_rtc=jnp.mean(jnp.square(r_rtc.x.z[0] - real)),
                    mse_fbfm=jnp.mean(jnp.square(r_fbfm.x.z[0] - real)),
                    context_change=jnp.sqrt(jnp.mean(jnp.square(r_fbfm.context - r_rtc.context))))

    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 3), cfg.windows)
    out = jax.device_get(jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))(ckpt.params, w, keys))
    sw, fl, rp = map(float, (np.mean(out["switch"]), np.mean(out["floor_bf16"]), np.mean(out["repeat"])))
    vs, vf = np.mean(out["v_switch"], 0), np.mean(out["v_floor"], 0)
    return {"fresh_action_rms_switch": sw, "fresh_action_rms_repeat": rp, "fresh_action_rms_bf16_repeat": fl,
            "switch_over_bf16_floor": sw / fl if fl > 0 else float("inf"),
            "velocity_rms_switch_per_step": vs.tolist(), "velocity_rms_floor_per_step": vf.tolist(),
            "steps_switch_above_floor": int(np.sum(vs > vf)), "auc_ratio": float(vs.sum() / max(vf.sum(), 1e-30)),
            "next_state_mse_rtc": float(np.mean(out["mse_rtc"])),
            "next_state_mse_fbfm": float(np.mean(out["mse_fbfm"])),
            "context_rms_change": float(np.mean(out["context_change"]))}


def joint_analysis(cfg: MechanismConfig, ckpt, w) -> dict:
    from models.policy import policy as make_policy

    mc = ckpt.config
    sched = samplers.make_schedule(solvers.flow_times(cfg.num_steps), clock.lockstep_clock(cfg.num_steps, cfg.delay))
    state_only = samplers.guidance_params(mode=masks.Mode.FBFM, kp=cfg.kp, beta=cfg.beta)
    none = samplers.guidance_params(mode=masks.Mode.NONE)

    def one(params, wi, key):
        pol = make_policy(ckpt.graphdef, params, ckpt.normalizer)
        cond = rollout.Condition(wi["history"], wi["task"])
        cons = dataclasses.replace(_constraints(mc, wi, cfg.delay), action_weight=jnp.zeros((mc.horizon,)))
        kz, ka = jax.random.split(key)
        x0 = JointChunk(jax.random.normal(kz, (mc.n_slots, mc.d_z)), jax.random.normal(ka, (mc.horizon, mc.d_a)))
        def run(gp):
            return samplers.sample_joint(rollout.joint_field(pol, cond), x0, cons, gp, sched, world=replay_world(),
                                         world_state=(wi["future"], jnp.zeros((), jnp.int32)),
                                         overlap_actions=wi["actions"], measured=pol.reads_measured)

        guided, plain = run(state_only), run(none)
        d = guided.diagnostics
        fresh = lambda x: x.a[cfg.delay :]  # noqa: E731
        return dict(corr_a=d.correction_a, corr_z=d.correction_z, active_z=d.active_z,
                    fresh_change=jnp.sqrt(jnp.mean(jnp.square(fresh(guided.x) - fresh(plain.x)))))

    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 5), cfg.windows)
    out = jax.device_get(jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))(ckpt.params, w, keys))
    active = out["active_z"] > 0
    ca, cz = np.where(active, out["corr_a"], np.nan), np.where(active, out["corr_z"], np.nan)
    return {"action_correction_from_state_residual": float(np.nanmean(ca)),
            "state_correction": float(np.nanmean(cz)),
            "action_over_state_correction": float(np.nanmean(ca) / np.nanmean(cz)),
            "evaluations_with_state_feedback": int(active.sum()),
            "evaluations_with_zero_action_correction": int(np.sum(active & (out["corr_a"] == 0))),
            "fresh_action_rms_change": float(np.mean(out["fresh_change"]))}


def _graphdef(config):
    from flax import nnx

    from models import wam

    return nnx.split(wam.build(config), nnx.Param)[0]


def run(cfg: MechanismConfig) -> dict:
    from models import checkpoint
    from sim import registry

    t0 = time.time()
    env = registry.load(cfg.task)
    record = {"config": dataclasses.asdict(cfg), "provenance": provenance.record()}
    for arch, analysis in (("stagewise", stagewise_analysis), ("joint", joint_analysis)):
        path = wiring.checkpoint_path(cfg.checkpoints, cfg.task, arch)
        if not path.is_file():
            raise ValueError(f"no {arch} checkpoint at {path}")
        ckpt = checkpoint.load(path, task=cfg.task, arch=arch)
        record[arch] = analysis(cfg, ckpt, _windows(cfg, ckpt, env))
    record["wall_s"] = time.time() - t0
    out = pathlib.Path(cfg.out)
    reporting.write_json(out / f"{cfg.name}.json", record)
    plot(out / f"{cfg.name}.png", record)
    return record


def plot(path, record) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = record["stagewise"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(s["velocity_rms_switch_per_step"], marker=".", label="RTC vs FBFM context switch")
    ax.plot(s["velocity_rms_floor_per_step"], marker=".", label="same context, bf16 repeat (floor)")
    ax.set_yscale("log")
    ax.set_xlabel("action-solver step")
    ax.set_ylabel("native velocity RMS difference")
    ax.set_title(f"{record['config']['task']}: context switch {s['switch_over_bf16_floor']:.1f}x the floor",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    reporting.save_figure(fig, path)
    plt.close(fig)


def main(cfg: MechanismConfig) -> int:
    record = run(cfg)
    for arch in ("stagewise", "joint"):
        print(f"{arch}:")
        for k, v in record[arch].items():
            if not isinstance(v, list):
                print(f"  {k:45s} {v:.4g}" if isinstance(v, float) else f"  {k:45s} {v}")
    print(f"\nwrote {cfg.out}/{cfg.name}.json, .png ({record['wall_s']:.0f} s)")
    return 0
