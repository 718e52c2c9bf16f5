"""`fbfm coupling`: does a checkpoint's fresh actions read the states and the prefix inside their own chunk?

FBFM corrects a chunk through the model's endpoint Jacobian (eq.
fbfm-guided-field): a state residual on the observed slots moves the fresh
actions only as far as d A_hat^1[fresh] / d Z[observed] lets it. A model whose
fresh actions ignore their chunk's states cannot be helped by state feedback,
whatever the gain. Cheap screens, run before any closed-loop success (they
judge the fresh actions alone, not their junction with the committed ones,
which the closed loop rewards too):

* (a) Endpoint-Jacobian block norms. On the straight path from a launch's
  noise to its native (NONE) chunk (eq. linear-flow-path), at flow times tau,
  the spectral norm of the blocks of d X_hat^1 / d X^tau:
  fresh actions (indices d .. d + s - 1) <- observed state slots (those
  realized within the delay, (i + 1) stride <= d), fresh <- committed prefix
  (indices 0 .. d - 1), and prefix <- prefix for scale. For a stage-wise model
  the action flow's endpoint is differentiated with respect to its state
  context C^Z and its own prefix. A joint flow that reads the measured slots
  as an input (`fbfm train --state-measured`) gets one block more, fresh <-
  measured input (d A_hat^1[fresh] / d Y, W = 1 on the observed slots): the
  channel its actions read the observations through, beside the Jacobian.
* (b) The delay-free-oracle distance. Over launch states of delayed, disturbed
  rollouts (the expert with the demonstrations' action noise drives the
  episode, as in `sim.data`), a launch at t0 commits the model's own previous
  plan (sampled at t0 - s, aligned as RTC commits it, App. C) for d steps,
  which the simulator executes; NONE, RTC and FBFM then generate the chunk
  from t0 with the same noise, FBFM guided by the latents that those d steps
  realise. Each method's fresh actions, which execute from t0 + d, are
  compared (RMS, environment units) with the synchronous replan from the true
  state at t0 + d, the oracle a delay-free policy would execute. The same
  replan from a second noise draw gives the seed spread, the floor.
  With `--kick-in-delay` every launch instead carries a kick of its own at a
  step drawn uniformly within its delay (the task's magnitude, a uniform
  direction; `sim.disturbance.rescheduled`): the case FBFM exists for, where
  the observed states reveal what the history cannot, and which the task's
  own rate puts in only a few percent of launches.
* (c) The clock's share. FBFM's observations arrive during the solve on the
  pseudo-asynchronous clock (lockstep: the state at t0 + d reaches only the
  last evaluations). `fbfm_instant` is FBFM with every realised transition
  released before the first evaluation (a custom clock of all d): not a
  schedule a robot can run, but the ceiling of what this model's state
  feedback can do with the same information. FBFM near `fbfm_instant` says the
  model is the limit; `fbfm_instant` well below FBFM says the clock is.
* (d) The action flow's share (stage-wise models, d a multiple of the state
  stride). `exact_context` runs the native action flow from the launch's
  history with a state context that is right in every slot: the realised
  latents at the observed slots, and the delay-free replan's own predicted
  states at the later ones (slot offset o from t0 is the replan's o - d). Its
  distance is what is left when the state flow is perfect: near the seed
  spread, the state flow (how it carries what the observed slots reveal to
  the later slots) is the limit; far above it, the action flow does not turn
  a chunk's states into the actions the replan takes from the same states
  given as history. It shares the replan's sampled states, so it can fall
  below the seed spread (two replans that differ in their states too).
  `inpaint` (same models) replaces the guided state flow by inpainting: before
  every state evaluation the observed slots are set to their point on the
  straight path from the noise to the realised latent (tau y + (1 - tau) z0),
  so the later slots' velocity is computed from the observations themselves
  rather than reached by the correction J^T e; then the native action flow.
  Near exact context, the state flow can carry the observations when it is
  conditioned on them; near FBFM instant, it cannot.

All in model coordinates except (b)'s distances, which are in action units.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import clock, feedback, masks, rollout, samplers, solvers
from fbfm_jax.apps import flags, provenance, reporting, wiring
from fbfm_jax.apps.config import Arch, Safeguard, Task, check_safeguard, safeguard_args
from fbfm_jax.masks import JointChunk
from fbfm_jax.world import replay_world

METHODS = ("none", "rtc", "fbfm")
# The screen's arms: the methods, and FBFM with all observations released at once (the clock's ceiling, (c)).
ARMS = (*METHODS, "fbfm_instant")
TASKS = ("push", "ball_stop", "push_sequence")  # sim.registry.AGENT_TASKS
# The ceiling arms and their record names (oracle_distance_<name>).
_CEILINGS = {"fbfm_instant": "instant", "exact_context": "exact_context", "inpaint": "inpaint"}
_MODES = {"none": masks.Mode.NONE, "rtc": masks.Mode.RTC, "fbfm": masks.Mode.FBFM, "fbfm_instant": masks.Mode.FBFM}


@dataclasses.dataclass(frozen=True)
class CouplingConfig:
    """Flags of `fbfm coupling`: endpoint-Jacobian coupling and delay-free-oracle distance of checkpoints."""

    tasks: tuple[Task, ...] = ("push", "ball_stop")
    """tasks whose checkpoints are analysed (tasks with an agent)"""
    archs: tuple[Arch, ...] = ("joint", "stagewise")
    """model architectures analysed per task"""
    episodes: int = 32
    """disturbed rollouts per cell, each giving one launch per chunk length H: an integer in [1, 10^5]"""
    delay: int = 8
    """committed actions executed while a chunk is generated (d): an integer in [1, H/2]"""
    execution: int = 0
    """execution horizon s (0: s = delay): an integer in [0, H - delay]"""
    kp: float = 1.0
    """FBFM's proportional state gain: a finite number > 0"""
    beta: float = 10.0
    """cap of the guidance weight lambda(tau): a finite number > 0"""
    safeguard: Safeguard = "none"
    """guard of every method's guided field at large gains, as `fbfm eval --safeguard` (fbfm_jax.safeguard)"""
    rho: float = 1.0
    """trust-region ratio of the trust_region safeguard: a finite number > 0"""
    clip: float = 0.0
    """endpoint token-norm bound of the clip safeguard, in model units: a finite number > 0 with --safeguard
    clip (0: none)"""
    num_steps: int = 10
    """solver steps (stage-wise: of the state flow): an integer in [1, 1000]"""
    action_steps: int = 10
    """solver steps of the stage-wise action flow: an integer in [1, 1000]"""
    action_noise: float = 0.1
    """std of the driving expert's AR(1) action noise (sim.data's default): a finite number in [0, 1]"""
    kick_in_delay: bool = False
    """give every launch a kick of the task's magnitude at a uniform step within its delay (d)"""
    clock_stages: Literal["both", "state"] = "both"
    """stage-wise cells, as `fbfm eval --clock-stages`: 'both' spreads the lockstep clock over the state and action
    flows, 'state' over the state flow only (the action flow then has every observation)"""
    temperature: float = 1.0
    """scale of every chunk's initial noise, as `fbfm eval --temperature`: a number in [0, 10] (at 0 the two
    delay-free replans are one chunk and the seed spread is 0)"""
    seed: int = 0
    """seed of the rollouts and the chunk noise: an integer in [0, 2^31 - 8]"""
    name: str = "coupling"
    """run name: results go to OUT/NAME.json and .png; a plain name (letters, digits, '-', '_', '.')"""
    out: str = "results"
    """directory of the results"""
    checkpoints: str = str(wiring.DEFAULT_CHECKPOINTS)
    """directory holding TASK_ARCH.ckpt"""

    def __post_init__(self):
        flags.finite_floats(self)
        flags.choice("tasks", self.tasks, TASKS)
        flags.choice("archs", self.archs, ("joint", "stagewise"))
        flags.choice("clock_stages", self.clock_stages, ("both", "state"))
        check_safeguard(self)
        if self.clock_stages != "both" and "stagewise" not in self.archs:
            raise flags.FlagError("clock_stages", "'both' unless --archs includes stagewise (the stage-wise "
                                  f"cells' option); --archs is {' '.join(self.archs)}", self.clock_stages)
        flags.numbers(self, {"episodes": (1, 10**5, {"integer": True}), "delay": (1, None, {"integer": True}),
                             "execution": (0, None, {"integer": True}), "kp": (0, None, {"lo_open": True}),
                             "beta": (0, None, {"lo_open": True}), "rho": (0, None, {"lo_open": True}),
                             "clip": (0, None, {}), "num_steps": (1, 1000, {"integer": True}),
                             "action_steps": (1, 1000, {"integer": True}), "action_noise": (0, 1, {}),
                             "temperature": (0, rollout.MAX_TEMPERATURE, {}),
                             "seed": (0, 2**31 - 8, {"integer": True})})
        flags.plain_name("name", self.name)

    @property
    def s(self) -> int:
        return self.execution or self.delay


def _history(zbuf, t, mc):
    """The n_hist latents ending at z_t, hist_stride apart, left-padded with z_0 (as the rollout pads)."""
    idx = jnp.maximum(t - mc.hist_stride * (mc.n_hist - 1 - jnp.arange(mc.n_hist)), 0)
    return zbuf[idx]


class _Model:
    """One checkpoint's samplers in a fixed protocol (d, s, solver steps)."""

    def __init__(self, cfg: CouplingConfig, ckpt):
        from models.policy import policy as make_policy

        self.cfg, self.mc, self.norm = cfg, ckpt.config, ckpt.normalizer
        self.pol = make_policy(ckpt.graphdef, ckpt.params, ckpt.normalizer)
        d, h = cfg.delay, self.mc.horizon
        self.offsets = clock.slot_offsets(self.mc.n_slots, self.mc.state_stride)
        self.weight = masks.action_weights(d, cfg.s, h, "zeros")
        n_evals = cfg.num_steps + (0 if self.mc.arch == "joint" else cfg.action_steps)
        if self.mc.arch == "joint":
            lockstep = self._schedule(clock.lockstep_clock(n_evals, d))
        else:  # as the closed loop runs it (fbfm_jax.rollout)
            lockstep = self._flows(*rollout.stagewise_clocks(clock.lockstep_clock, cfg.num_steps, cfg.action_steps,
                                                             d, cfg.clock_stages))
        self.schedules = {"lockstep": lockstep,
                          "instant": self._schedule(clock.custom_clock(jnp.full((n_evals + 1,), d), d))}

    def _schedule(self, released):
        """The sampler schedule(s) of one clock over all evaluations (stage-wise: split over the two flows)."""
        if self.mc.arch == "joint":
            return samplers.make_schedule(solvers.flow_times(self.cfg.num_steps), released)
        return self._flows(*samplers.split_clock(released, self.cfg.num_steps))

    def _flows(self, rz, ra):
        """The stage-wise flows' schedules from their released counts."""
        return (samplers.make_schedule(solvers.flow_times(self.cfg.num_steps), rz),
                samplers.make_schedule(solvers.flow_times(self.cfg.action_steps), ra))

    def noise(self, key) -> JointChunk:
        """A chunk's initial noise (states, actions), drawn as the closed loop draws it."""
        return rollout.initial_noise(key, (self.mc.n_slots, self.mc.d_z), (self.mc.horizon, self.mc.d_a),
                                     self.cfg.temperature)

    def sample(self, method: str, cond, noise, target, launch, future):
        """The chunk of `method` (an arm of ARMS) from `noise`: committed `target` [H, d_a], realised `future`
        [d, d_z]."""
        # Every method's guided field carries the safeguard, as in `fbfm eval`.
        gp = samplers.guidance_params(mode=_MODES[method], kp=self.cfg.kp, beta=self.cfg.beta,
                                      **safeguard_args(self.cfg))
        # As in the closed loop (fbfm_jax.rollout): the model is told the delay's states are observed under state
        # feedback only.
        cond = cond._replace(observed=jnp.asarray(self.cfg.delay if _MODES[method] == masks.Mode.FBFM else 0))
        schedule = self.schedules["instant" if method == "fbfm_instant" else "lockstep"]
        mc = self.mc
        cons = samplers.Constraints(target, self.weight, feedback.feedback_init(launch, mc.n_slots, mc.d_z,
                                                                                mc.horizon), self.offsets)
        world = dict(world=replay_world(), world_state=(future, jnp.zeros((), jnp.int32)),
                     overlap_actions=target)
        if mc.arch == "joint":
            return samplers.sample_joint(rollout.joint_field(self.pol, cond), JointChunk(*noise), cons, gp, schedule,
                                         measured=self.pol.reads_measured, **world)
        return samplers.sample_stagewise(
            rollout.stagewise_state_field(self.pol, cond), lambda a, t, ctx: self.pol.action_field(a, t, cond, ctx),
            noise[0], noise[1], cons, gp, *schedule, measured=self.pol.reads_measured, **world)

    def native(self, cond, key):
        """A synchronous (unconstrained) chunk."""
        mc = self.mc
        zeros = jnp.zeros((mc.horizon, mc.d_a))
        return self.sample("none", cond, self.noise(key), zeros, jnp.zeros(mc.d_z),
                           jnp.zeros((self.cfg.delay, mc.d_z))).x

    def jacobian_norms(self, cond, x1: JointChunk, context, noise, taus) -> dict:
        """Spectral norms of the endpoint-Jacobian blocks along the straight path noise -> x1, per tau."""
        mc, d, s = self.mc, self.cfg.delay, self.cfg.s
        observed = np.flatnonzero(np.asarray(self.offsets) <= d)
        fresh = slice(d, d + s)

        def blocks(tau):
            tau = jnp.asarray(tau, jnp.float32)
            if mc.arch == "joint":
                x = JointChunk((1 - tau) * noise[0] + tau * x1.z, (1 - tau) * noise[1] + tau * x1.a)

                def endpoint(z, a):
                    v = self.pol.field(JointChunk(z, a), tau, cond)
                    return a + (1 - tau) * v.a  # the action part of X_hat^1 (eq. clean-endpoint-estimate)

                j_z, j_a = jax.jacrev(endpoint, argnums=(0, 1))(x.z, x.a)
                if self.pol.reads_measured:
                    # A flow that reads the measured slots as an input (WAMConfig.state_measured) meets them there
                    # as well as in X^tau: d A_hat[fresh] / d Y with W = 1 at the slots the delay realises.
                    w = jnp.zeros(mc.n_slots).at[observed].set(1.0)

                    def from_measured(y):
                        return x.a + (1 - tau) * self.pol.field(x, tau, cond, (y, w)).a

                    j_y = jax.jacrev(from_measured)(x1.z)
            else:
                a = (1 - tau) * noise[1] + tau * x1.a

                def endpoint(ctx, a):
                    return a + (1 - tau) * self.pol.action_field(a, tau, cond, ctx)

                j_z, j_a = jax.jacrev(endpoint, argnums=(0, 1))(context, a)
            # j_z [H, d_a, n_slots, d_z], j_a [H, d_a, H, d_a] -> matrices of rows (fresh) x columns.
            rows = lambda j: j[fresh].reshape(s * mc.d_a, -1)  # noqa: E731
            top = lambda m: jnp.linalg.svd(m, compute_uv=False)[0]  # noqa: E731
            slots = rows(j_z[:, :, observed]) if observed.size else jnp.zeros((s * mc.d_a, 1))
            prefix_rows = j_a[:d, :, :d].reshape(d * mc.d_a, d * mc.d_a)
            out = {"fresh_from_observed_slots": top(slots), "fresh_from_prefix": top(rows(j_a[:, :, :d])),
                   "prefix_from_prefix": top(prefix_rows)}
            if mc.arch == "joint" and self.pol.reads_measured:
                out["fresh_from_measured_slots"] = (top(rows(j_y[:, :, observed])) if observed.size
                                                    else jnp.zeros(()))
            return out

        return jax.vmap(blocks)(jnp.asarray(taus))


def exact_context(offsets: np.ndarray, delay: int, stride: int, realised: jax.Array, replan_z: jax.Array):
    """The state context of arm (d): slot i (realised by transition offsets[i] after t0) is the realised latent
    realised[offsets[i] - 1] [d, d_z] when offsets[i] <= delay, else the delay-free replan's slot
    (offsets[i] - delay) / stride - 1 of replan_z [n_slots, d_z] (that replan starts at t0 + delay)."""
    if delay % stride:
        raise ValueError(f"delay must be a multiple of the state stride {stride} to align the replan's slots; "
                         f"got {delay}")
    observed = offsets <= delay
    later = np.clip((offsets - delay) // stride - 1, 0, replan_z.shape[0] - 1)
    return jnp.where(jnp.asarray(observed)[:, None], realised[np.clip(offsets - 1, 0, delay - 1)], replan_z[later])


def inpaint_state_flow(state_field, z0: jax.Array, y: jax.Array, observed: jax.Array, taus: jax.Array) -> jax.Array:
    """The native state flow (samplers.sample_unguided) from z0 [n_slots, d_z] with the `observed` slots [n_slots]
    bool set to tau y + (1 - tau) z0 before every evaluation and to y [n_slots, d_z] at the end (arm `inpaint`).

    Replacing the slots inside the field is the same as replacing them in the sample: they are overwritten before
    every evaluation, so only the unobserved slots carry the integration."""
    mask = observed[:, None]
    painted = lambda z, tau: state_field(jnp.where(mask, tau * y + (1 - tau) * z0, z), tau)  # noqa: E731
    return jnp.where(mask, y, samplers.sample_unguided(painted, z0, taus))


def analyse_cell(cfg: CouplingConfig, task: str, arch: str) -> dict:
    """Both screens for one (task, arch) checkpoint; per-launch means and their spread."""
    from models import checkpoint
    from sim import disturbance, registry

    ckpt = checkpoint.load(wiring.checkpoint_path(cfg.checkpoints, task, arch), task=task, arch=arch)
    env = registry.load(task)
    if cfg.kick_in_delay and not hasattr(env.config, "disturb_magnitude"):
        raise ValueError(f"--kick-in-delay needs a task with disturbances; {task} has none")
    expert = registry.get_expert(env)
    model = _Model(cfg, ckpt)
    mc, d, s = ckpt.config, cfg.delay, cfg.s
    where = f"for the {mc.horizon}-action chunks of {task}/{arch}"
    flags.number("delay", d, 1, mc.horizon // 2, integer=True, what=where)
    flags.number("execution", s, d, mc.horizon - d, integer=True, what=f"0 for s = delay, else {where}")
    first, gap = max(s, mc.hist_stride * (mc.n_hist - 1)), mc.horizon
    launches = (env.episode_length - d - s - first) // gap + 1
    if launches < 1:
        raise ValueError(f"episodes of {env.episode_length} steps are too short for one launch of d + s = {d + s}")
    taus = np.round(np.arange(0.0, 1.0, 0.1), 2)
    latent = lambda obs: ckpt.normalizer.z(env.encode(obs))  # noqa: E731
    rho = 0.8  # the demonstrations' AR(1) noise correlation (sim.data)

    def drive(carry, key):
        state, noise, zbuf, t = carry
        noise = rho * noise + np.sqrt(1 - rho**2) * cfg.action_noise * jax.random.normal(key, noise.shape)
        state = env.step(state, jnp.clip(expert(state) + noise, -1.0, 1.0))
        return (state, noise, zbuf.at[t + 1].set(latent(state.obs)), t + 1), None

    def launch(state, zbuf, t0, key):
        k_prev, k_noise, k_o1, k_o2 = jax.random.split(key, 4)
        if cfg.kick_in_delay:  # this launch's own kick; the driving rollout goes on from the unkicked state
            state = state.replace(info=disturbance.rescheduled(state.info, jax.random.fold_in(key, 7), d,
                                                               env.config.disturb_magnitude))
        task_c = env.condition(state)
        prev = model.native(rollout.Condition(_history(zbuf, t0 - s, mc), task_c), k_prev)
        # RTC's aligned target: the previous chunk's actions from s on (App. C); its first d are committed.
        target = jnp.concatenate([prev.a[s:], jnp.zeros((s, mc.d_a))])
        executed = jnp.clip(ckpt.normalizer.a_inv(target[:d]), -1.0, 1.0)

        def commit(current, action):
            following = env.step(current, action)
            return following, latent(following.obs)

        _, realised = jax.lax.scan(commit, state, executed)  # [d, d_z]: what FBFM observes during the delay
        cond = rollout.Condition(_history(zbuf, t0, mc), task_c)
        # The arms that read the realised states and the Jacobian screen see the model as FBFM does: told o = d.
        cond_o = cond._replace(observed=jnp.asarray(d))
        noise = model.noise(k_noise)
        out = {m: model.sample(m, cond, noise, target, zbuf[t0], realised) for m in ARMS}
        true_buf = jax.lax.dynamic_update_slice_in_dim(zbuf, realised, t0 + 1, axis=0)
        cond_d = rollout.Condition(_history(true_buf, t0 + d, mc), task_c)
        oracle, oracle2 = model.native(cond_d, k_o1), model.native(cond_d, k_o2)
        exact_arm = arch == "stagewise" and d % mc.state_stride == 0
        if exact_arm:  # (d): the context right in every slot; see the module docstring
            exact = exact_context(np.asarray(model.offsets), d, mc.state_stride, realised, oracle.z)
            exact_a = samplers.sample_unguided(lambda a, t: model.pol.action_field(a, t, cond_o, exact), noise[1],
                                               solvers.flow_times(cfg.action_steps))
            observed = jnp.asarray(np.asarray(model.offsets) <= d)
            painted = inpaint_state_flow(lambda z, t: model.pol.state_field(z, t, cond_o), noise[0], exact, observed,
                                         solvers.flow_times(cfg.num_steps))
            inpaint_a = samplers.sample_unguided(lambda a, t: model.pol.action_field(a, t, cond_o, painted), noise[1],
                                                 solvers.flow_times(cfg.action_steps))
        act = lambda a: ckpt.normalizer.a_inv(a)  # noqa: E731
        rms = lambda a, b: jnp.sqrt(jnp.mean(jnp.square(act(a) - act(b))))  # noqa: E731
        fresh = {m: r.x.a[d : d + s] for m, r in out.items()}
        fbfm_fresh = act(fresh["fbfm"])
        context = None if arch == "joint" else out["none"].context
        return {
            "distance": {m: rms(fresh[m], oracle.a[:s]) for m in ARMS}
            | ({"exact_context": rms(exact_a[d : d + s], oracle.a[:s]),
                "inpaint": rms(inpaint_a[d : d + s], oracle.a[:s])} if exact_arm else {}),
            "spread": rms(oracle2.a[:s], oracle.a[:s]),
            "fbfm_max_abs_action": jnp.max(jnp.abs(fbfm_fresh)),
            "fbfm_out_of_range": jnp.mean(jnp.abs(fbfm_fresh) > 1.0),
            "jacobian": model.jacobian_norms(cond_o, out["none"].x, context, noise, taus),
        }

    def episode(key):
        reset_key, drive_key, launch_key = jax.random.split(key, 3)
        state = env.reset(reset_key)
        zbuf = jnp.zeros((env.episode_length + 1, mc.d_z)).at[0].set(latent(state.obs))
        carry = (state, jnp.zeros(env.action_size), zbuf, jnp.zeros((), jnp.int32))
        carry, _ = jax.lax.scan(drive, carry, jax.random.split(jax.random.fold_in(drive_key, 0), first))

        def segment(carry, k):
            state, _, zbuf, t = carry
            record = launch(state, zbuf, t, jax.random.fold_in(launch_key, k))
            carry, _ = jax.lax.scan(drive, carry, jax.random.split(jax.random.fold_in(drive_key, k + 1), gap))
            return carry, record

        return jax.lax.scan(segment, carry, jnp.arange(launches))[1]

    t0 = time.time()
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.episodes)
    out = jax.device_get(jax.jit(jax.vmap(episode))(keys))
    flat = jax.tree.map(lambda x: np.asarray(x).reshape(-1, *np.shape(x)[2:]), out)
    n = flat["spread"].shape[0]
    mean_se = lambda x: (float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))))  # noqa: E731
    dist = {m: mean_se(v) for m, v in flat["distance"].items()}
    jac = {k: np.mean(v, axis=0) for k, v in flat["jacobian"].items()}
    at_half = int(np.argmin(np.abs(taus - 0.5)))
    return {
        "task": task, "arch": arch, "checkpoint": str(wiring.checkpoint_path(cfg.checkpoints, task, arch)),
        "launches": int(n), "delay": d, "execution": s, "kp": cfg.kp, "safeguard": cfg.safeguard,
        "kick_in_delay": cfg.kick_in_delay,
        "temperature": cfg.temperature,
        "oracle_distance": {m: dist[m][0] for m in METHODS},
        "oracle_distance_se": {m: dist[m][1] for m in METHODS},
        "oracle_seed_spread": mean_se(flat["spread"])[0],
        "fbfm_over_rtc": dist["fbfm"][0] / dist["rtc"][0] if dist["rtc"][0] > 0 else float("inf"),
        "fbfm_instant_over_rtc": dist["fbfm_instant"][0] / dist["rtc"][0] if dist["rtc"][0] > 0 else float("inf"),
        # The ceiling arms (c) and (d) (stage-wise with d a multiple of the stride only): oracle_distance_<name>(_se).
        **{f"oracle_distance_{name}{suffix}": dist[arm][i] for arm, name in _CEILINGS.items() if arm in dist
           for i, suffix in enumerate(("", "_se"))},
        "fbfm_max_abs_action": float(np.max(flat["fbfm_max_abs_action"])),
        "fbfm_out_of_range_fraction": float(np.mean(flat["fbfm_out_of_range"])),
        "jacobian": {"tau": taus.tolist(), **{k: v.tolist() for k, v in jac.items()}},
        "fresh_from_observed_slots_at_tau_0.5": float(jac["fresh_from_observed_slots"][at_half]),
        "fresh_from_prefix_at_tau_0.5": float(jac["fresh_from_prefix"][at_half]),
        **({"fresh_from_measured_slots_at_tau_0.5": float(jac["fresh_from_measured_slots"][at_half])}
           if "fresh_from_measured_slots" in jac else {}),
        "wall_s": time.time() - t0,
    }


def command(cfg: CouplingConfig) -> str:
    """The `fbfm coupling` command line that runs `cfg` (flags away from their defaults)."""
    default = CouplingConfig()
    flags = []
    for field in dataclasses.fields(cfg):
        value = getattr(cfg, field.name)
        if value != getattr(default, field.name):
            flag = f"--{field.name.replace('_', '-')}"
            if isinstance(value, bool):  # tyro's boolean flags: --flag / --no-flag
                flags.append(flag if value else f"--no-{flag[2:]}")
                continue
            shown = " ".join(map(str, value)) if isinstance(value, tuple) else value
            flags.append(f"{flag} {shown}")
    return " ".join(["fbfm coupling", *flags])


def run(cfg: CouplingConfig) -> dict:
    """Every cell of the config; writes OUT/NAME.json and the Jacobian plot OUT/NAME.png."""
    out = pathlib.Path(cfg.out)
    cells = []
    for task in cfg.tasks:
        for arch in cfg.archs:
            print(f"coupling {task}/{arch} ...", flush=True)
            cells.append(analyse_cell(cfg, task, arch))
    record = {"config": dataclasses.asdict(cfg), "provenance": provenance.record(command(cfg)), "cells": cells}
    out.mkdir(parents=True, exist_ok=True)
    reporting.write_json(out / f"{cfg.name}.json", record)
    plot(out / f"{cfg.name}.png", record)
    return record


def plot(path, record) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for cell in record["cells"]:
        j = cell["jacobian"]
        label = f"{cell['task']}/{cell['arch']}"
        line = ax.plot(j["tau"], j["fresh_from_observed_slots"], marker=".", label=f"{label}: <- observed slots")
        ax.plot(j["tau"], j["fresh_from_prefix"], ls="--", color=line[0].get_color(), label=f"{label}: <- prefix")
        if "fresh_from_measured_slots" in j:
            ax.plot(j["tau"], j["fresh_from_measured_slots"], ls=":", color=line[0].get_color(),
                    label=f"{label}: <- measured input")
    ax.set_xlabel("flow time tau")
    ax.set_ylabel("spectral norm of d A_hat[fresh] / d (.)")
    ax.set_yscale("log")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(cfg: CouplingConfig) -> int:
    record = run(cfg)
    print(f"{'cell':24s} {'none':>7s} {'rtc':>7s} {'fbfm':>7s} {'instant':>7s} {'exact':>7s} {'inpaint':>7s} "
          f"{'spread':>7s} {'J slots':>8s} {'J prefix':>8s}")
    for c in record["cells"]:
        o = c["oracle_distance"]
        ceilings = " ".join(f"{c.get(f'oracle_distance_{name}', float('nan')):7.3f}" for name in _CEILINGS.values())
        print(f"{c['task'] + '/' + c['arch']:24s} {o['none']:7.3f} {o['rtc']:7.3f} {o['fbfm']:7.3f} {ceilings} "
              f"{c['oracle_seed_spread']:7.3f} {c['fresh_from_observed_slots_at_tau_0.5']:8.3f} "
              f"{c['fresh_from_prefix_at_tau_0.5']:8.3f}")
        if "fresh_from_measured_slots_at_tau_0.5" in c:
            print(f"{'':24s} J <- measured input at tau = 0.5: {c['fresh_from_measured_slots_at_tau_0.5']:.3f}")
    kicked = "; every launch with a kick inside its delay" if cfg.kick_in_delay else ""
    print("oracle distance: RMS of each method's fresh actions from the delay-free replan (action units); "
          "instant: FBFM with every observation released before the first evaluation; exact: the native action "
          "flow with a context right in every slot (stage-wise); inpaint: the observed slots inpainted into the "
          "state flow, then the native action flow (stage-wise); "
          "spread: the replan's own seed-to-seed RMS; J: endpoint-Jacobian spectral norms at tau = 0.5" + kicked)
    print(f"wrote {pathlib.Path(cfg.out) / cfg.name}.json and .png")
    return 0
