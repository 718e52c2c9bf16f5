"""The closed loop under the pseudo-asynchronous protocol (Section 4.2, App. C).

One episode is one `lax.scan` over waves. Wave w launches the next chunk from
the solver-start history at time t; while its sampler runs, the environment
executes the `delay` committed actions of the previous chunk inside the
solver scan (the clock), and their encoded observations install state
feedback. At hand-off the new chunk's suffix becomes the committed overlap of
the next wave, the observed transitions are promoted into the history, and the
new chunk's actions `delay .. s - 1` execute before the next launch at t + s.
The first wave has no previous chunk: the environment waits for it.

The model and the environment enter as callables (the model's fields in its
own coordinates, the environment's reset/step/latent/success), so this module
imports neither flax nor mujoco. Everything a user sweeps lives in the traced
`RolloutParams`; `evaluate` vmaps episodes over it, so NONE, RTC and FBFM run
in one batch from the same initial states and noise: paired by construction.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from fbfm_jax import clock as clocks
from fbfm_jax import feedback as fb
from fbfm_jax import history as hs
from fbfm_jax import masks, samplers, solvers, validation
from fbfm_jax import world as wd
from fbfm_jax.masks import JointChunk

__all__ = [
    "Condition",
    "JointPolicy",
    "StagewisePolicy",
    "EnvFns",
    "RolloutSpec",
    "RolloutParams",
    "rollout_params",
    "EpisodeLog",
    "WaveRecord",
    "EpisodeResult",
    "episode",
    "evaluate",
]

PyTree = Any


class Condition(NamedTuple):
    """The native conditioning of a WAM at launch: history H_t, task c_T and the observed-window length o."""

    history: jax.Array  # [n_hist, d_z]: real latents, oldest first, newest = z_t
    task: jax.Array  # [d_c]: task condition (goals)
    # [] int32: leading chunk steps whose states the sampler observes while it runs: the delay under state
    # feedback (FBFM), 0 without (NONE, RTC, a synchronous chunk); None counts as 0. Only a model trained on
    # observed windows reads it (models.condition_map.with_observed); every other field ignores it.
    observed: jax.Array | None = None


class JointPolicy(NamedTuple):
    """A joint WAM as callables in its own (normalised) coordinates."""

    field: Callable  # (x: JointChunk, tau, cond: Condition[, measured]) -> JointChunk
    decode_action: Callable  # [d_a] model action -> environment action
    action_size: int  # d_a of the model's action coordinates
    # the field also reads (y [n_slots, d_z], w [n_slots]), the latest feedback's measured slots
    # (samplers.measured_slots; w = 0 in modes without state feedback)
    reads_measured: bool = False


class StagewisePolicy(NamedTuple):
    """A stage-wise WAM: state flow, then action flow on a state context."""

    state_field: Callable  # (z [n_slots, d_z], tau, cond[, measured]) -> v
    action_field: Callable  # (a [H, d_a], tau, cond, context [n_slots, d_z]) -> v
    decode_action: Callable  # [d_a] model action -> environment action
    action_size: int  # d_a of the model's action coordinates
    # True: state_field takes a fourth argument, the measured slots (y [n_slots, d_z], w [n_slots]) of the
    # latest feedback (samplers.measured_slots; w = 0 in modes without state feedback)
    reads_measured: bool = False


class EnvFns(NamedTuple):
    """One environment episode as callables (unbatched; `evaluate` vmaps them)."""

    reset: Callable  # key -> env_state
    step: Callable  # (env_state, env action [d_a]) -> env_state
    latent: Callable  # env_state -> z [d_z] in the model's coordinates
    success: Callable  # env_state -> [] bool
    condition: Callable  # env_state -> [d_c]


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Static shape of a rollout: changing any of these recompiles."""

    arch: str  # "joint" or "stagewise"
    horizon: int  # H actions per chunk
    state_stride: int  # actions per future state slot
    n_hist: int  # history tokens
    hist_stride: int  # control steps between history tokens
    episode_length: int  # T control steps scored
    min_execution: int  # smallest execution horizon s in the batch (sets the wave count)
    num_steps: int = 10  # solver steps (joint; stage-wise: state flow)
    action_steps: int = 10  # stage-wise action-flow steps
    solver: str = "euler"
    clock: str = "lockstep"  # a name in fbfm_jax.clock.CLOCKS: "lockstep", "uniform" or "block"
    # stage-wise: "both" spreads the clock over the K_Z + K_A evaluations; "state" spans the state flow only,
    # so the action flow starts with every transition released (LingBot-VA's video stage, App. C)
    clock_stages: str = "both"
    native_every: int = 1  # evaluate the model every n-th solver step, reuse in between
    window: int = 1  # observations per slot target
    bid_samples: int = 0  # > 0: BID, best of N native samples by backward loss

    def __post_init__(self):
        validation.check_choice("arch", self.arch, ("joint", "stagewise"))
        validation.check_choice("clock", self.clock, tuple(clocks.CLOCKS))
        validation.check_choice("clock_stages", self.clock_stages, ("both", "state"))
        validation.check_choice("solver", self.solver, tuple(solvers.SOLVERS))
        for name in ("horizon", "state_stride", "n_hist", "hist_stride", "episode_length",
                     "min_execution", "num_steps", "action_steps", "native_every", "window"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.horizon % self.state_stride:
            raise ValueError(f"state_stride must divide horizon={self.horizon}; got {self.state_stride}")
        if not 1 <= self.min_execution <= self.horizon:
            raise ValueError(f"min_execution must lie in [1, horizon={self.horizon}]; got {self.min_execution}")
        if self.bid_samples < 0:
            raise ValueError(f"bid_samples must be >= 0; got {self.bid_samples}")
        if self.clock_stages != "both" and self.arch != "stagewise":
            raise ValueError(f"clock_stages={self.clock_stages!r} needs arch='stagewise' (one flow: 'both')")

    @property
    def n_slots(self) -> int:
        return self.horizon // self.state_stride

    @property
    def num_waves(self) -> int:
        return math.ceil(self.episode_length / self.min_execution)

    @property
    def log_length(self) -> int:
        return self.num_waves * self.horizon + 1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RolloutParams:
    """Traced knobs of one episode: vmapping over them never recompiles."""

    mode: jax.Array  # [] int32: masks.Mode
    delay: jax.Array  # [] int32: committed actions executed during each solve (0: synchronous)
    execution: jax.Array  # [] int32: execution horizon s, in [delay, H - delay]
    schedule: jax.Array  # [] int32: prefix schedule code (masks.PREFIX_SCHEDULES)
    encoder_stride: jax.Array  # [] int32: rolling state target's stride (fbfm_jax.feedback; 0: one install per slot)
    # [] int32: 1 tells the model o = the wave's delay (Condition.observed), 0 tells it o = 0; by default 1 exactly
    # under state feedback (FBFM), the other values are the ablations of an observation-conditioned model
    told: jax.Array
    # [] float32: scale of the initial noise x0 of every chunk (1: a sample of the model's distribution; 0: the
    # flow from the prior's mean, so a chunk is a deterministic function of its condition; between: the usual
    # low-temperature sampling of flow policies). Scales BID's candidates too (at 0 they are all one chunk).
    temperature: jax.Array
    # kp, p_z, p_a, beta, confidence (mode duplicated there); safeguard (code, rho, clip) and pid (ki, kd)
    guidance: samplers.GuidanceParams


MAX_TEMPERATURE = 10.0  # far above any use: a typo's 1e3 would only sample noise


def rollout_params(horizon: int, *, mode=masks.Mode.FBFM, delay=8, execution=8, schedule="zeros",
                   kp=1.0, p_z=1.0, p_a=1.0, beta=10.0, confidence=1.0, encoder_stride=0,
                   safeguard=None, rho=None, clip=None, ki=None, kd=None, told=None,
                   temperature=1.0, refresh=1.0) -> RolloutParams:
    """RolloutParams from Python values, validated (names and allowed ranges in errors).

    `safeguard`, `rho`, `clip`, `ki`, `kd` go to `samplers.guidance_params` (None: compiled out).
    `told`: whether the model is told that the delay's states are observed (None: under state feedback only).
    `temperature`: the initial noise's scale, in [0, MAX_TEMPERATURE] (1: the model's distribution).
    `refresh`: the stage-wise action context's refresh weight in [0, 1] (`samplers.guidance_params`).
    Rows stacked into one `evaluate` must agree on which of the two groups they carry: give
    every row of a sweep a safeguard ("none" included) or none, ki/kd (0 included) or none.
    """
    validation.check_delay_and_execution(delay, execution, horizon)
    validation.check_in_range("encoder_stride", encoder_stride, 0, horizon)
    validation.check_in_range("temperature", temperature, 0.0, MAX_TEMPERATURE)
    code = masks.schedule_code(schedule) if isinstance(schedule, str) else schedule
    g = samplers.guidance_params(mode=mode, kp=kp, p_z=p_z, p_a=p_a, beta=beta, confidence=confidence,
                                 safeguard=safeguard, rho=rho, clip=clip, ki=ki, kd=kd, refresh=refresh)
    i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    told = masks.mode_gates(mode).state > 0 if told is None else told
    return RolloutParams(mode=i32(mode), delay=i32(delay), execution=i32(execution), schedule=i32(code),
                         encoder_stride=i32(encoder_stride), told=i32(told),
                         temperature=jnp.asarray(temperature, jnp.float32), guidance=g)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EpisodeLog:
    """Everything the environment did, indexed by control time."""

    z: jax.Array  # [T_log, d_z]: realized latents, z[0] at reset
    action: jax.Array  # [T_log, d_a]: executed environment action at each step (before clipping)
    success: jax.Array  # [T_log] bool: success predicate after each step (index 0: reset)
    t: jax.Array  # [] int32: steps executed so far


class WaveRecord(NamedTuple):
    """Per-wave records, stacked over waves by the episode scan."""

    t: jax.Array  # []: launch time
    delay: jax.Array  # []: committed actions executed during this solve
    z_hat: jax.Array  # [n_slots, d_z]: generated state slots
    a_hat: jax.Array  # [H, d_a]: generated actions (model coordinates)
    committed: jax.Array  # [H, d_a]: the previous chunk aligned to this one (Y^A)
    prefix_error: jax.Array  # []: RMS of generated minus committed actions over the delay prefix
    history_t: jax.Array  # [L]: times of the history entries at launch
    feedback_rejected: jax.Array  # []: rejected feedback installs
    diagnostics: samplers.StepDiagnostics  # each [K]


class EpisodeResult(NamedTuple):
    """One episode's outcome, metrics and records."""

    success: jax.Array  # [] bool: success predicate held within T steps
    length: jax.Array  # [] int32: first success step, else T
    max_action_norm: jax.Array  # []: largest L2 norm of an executed action (environment units)
    log: EpisodeLog
    waves: WaveRecord  # fields [W, ...]
    promotion_mismatches: jax.Array  # [] int32


def _world(env: EnvFns, decode: Callable) -> wd.World:
    """Steps the environment with a model action and logs it; state = (env_state, log)."""

    def step(state, a_model):
        env_state, log = state
        a_env = decode(a_model)
        env_state = env.step(env_state, a_env)
        z = env.latent(env_state)
        i = log.t
        log = EpisodeLog(
            z=log.z.at[i + 1].set(z), action=log.action.at[i].set(a_env),
            success=log.success.at[i + 1].set(env.success(env_state)), t=i + 1,
        )
        return (env_state, log), z

    return wd.World(step=step)


class _Carry(NamedTuple):
    world: tuple  # (env_state, EpisodeLog)
    hist: hs.History
    chunk_a: jax.Array  # [H, d_a]: the current chunk's actions (model coordinates)
    task: jax.Array  # [d_c]
    key: jax.Array


def _schedules(spec: RolloutSpec, delay):
    """Solver schedules of one wave: joint -> one Schedule; stage-wise -> two."""
    clock = clocks.CLOCKS[spec.clock]
    def one(k, released):
        native = solvers.native_schedule(k, math.ceil(k / spec.native_every))
        return samplers.make_schedule(solvers.flow_times(k), released, native)
    if spec.arch == "joint":
        return one(spec.num_steps, clock(spec.num_steps, delay))
    rz, ra = stagewise_clocks(clock, spec.num_steps, spec.action_steps, delay, spec.clock_stages)
    return one(spec.num_steps, rz), one(spec.action_steps, ra)


def stagewise_clocks(clock, num_steps: int, action_steps: int, delay, clock_stages: str = "both"):
    """The released counts of the two stage-wise flows ([K_Z + 1], [K_A + 1]) for a `fbfm_jax.clock` function:
    "both" spreads it over the K_Z + K_A evaluations, "state" over the state flow's alone, with every
    transition released before the action flow's first evaluation."""
    if clock_stages == "state":
        return clock(num_steps, delay), jnp.full((action_steps + 1,), delay, jnp.int32)
    return samplers.split_clock(clock(num_steps + action_steps, delay), num_steps)


def initial_noise(key, slot_shape, action_shape, temperature=1.0) -> JointChunk:
    """A chunk's initial noise x0 ~ N(0, temperature^2 I): states `slot_shape` [n_slots, d_z], actions
    `action_shape` [H, d_a]. The closed loop and `fbfm coupling` both draw their chunks from it."""
    kz, ka = jax.random.split(key)
    return JointChunk(temperature * jax.random.normal(kz, slot_shape),
                      temperature * jax.random.normal(ka, action_shape))


def _sample(policy, spec: RolloutSpec, gparams, cond, constraints, delay, x0: JointChunk, world, world_state, overlap):
    """One chunk from noise `x0` under the mode's masks, with the world inside the scan."""
    # The transitions released after the last evaluation run in `_hand_off`'s loop (release_all=False).
    common = dict(solver=solvers.make_solver(spec.solver), world=world, world_state=world_state,
                  overlap_actions=overlap, window=spec.window, reuse=spec.native_every > 1, release_all=False)
    if spec.arch == "joint":
        return samplers.sample_joint(joint_field(policy, cond), x0, constraints, gparams, _schedules(spec, delay),
                                     measured=policy.reads_measured, **common)
    sched_z, sched_a = _schedules(spec, delay)
    return samplers.sample_stagewise(
        stagewise_state_field(policy, cond), lambda a, tau, ctx: policy.action_field(a, tau, cond, ctx),
        x0.z, x0.a, constraints, gparams, sched_z, sched_a, measured=policy.reads_measured, **common,
    )


def _bound(field: Callable, cond, reads_measured: bool) -> Callable:
    """`field(x, tau, cond[, measured])` with `cond` bound: (x, tau) -> v, or (x, tau, measured) -> v."""
    if reads_measured:
        return lambda x, tau, measured: field(x, tau, cond, measured)
    return lambda x, tau: field(x, tau, cond)


def joint_field(policy: JointPolicy, cond) -> Callable:
    """The field `sample_joint` calls for `policy` under `cond`: (x, tau) -> v, or (x, tau, measured) -> v for a
    policy that reads measured slots (pass `measured=policy.reads_measured` beside it)."""
    return _bound(policy.field, cond, policy.reads_measured)


def stagewise_state_field(policy: StagewisePolicy, cond) -> Callable:
    """The state field `sample_stagewise` calls for `policy` under `cond`, as `joint_field` for the joint one."""
    return _bound(policy.state_field, cond, policy.reads_measured)


def _sample_bid(policy, spec: RolloutSpec, gparams, cond, constraints, delay, key, world, world_state, overlap,
                temperature):
    """BID's backward coherence: the best of N native samples against the committed prefix.

    Candidates are sampled without feedback (mode NONE), so the environment runs
    once, after the selection, on the same committed actions: all `delay` of them
    in `_hand_off` (the result's `exec` has executed none).
    """
    none = dataclasses.replace(gparams, mode=jnp.asarray(masks.Mode.NONE, jnp.int32))
    keys = jax.random.split(key, spec.bid_samples)
    x0s = jax.vmap(lambda k: initial_noise(k, constraints.feedback.target.shape, overlap.shape, temperature))(keys)
    cands = jax.vmap(lambda x0: _sample(policy, spec, none, cond, constraints, delay, x0, None, None, overlap))(x0s)
    w = constraints.action_weight[:, None]
    loss = jax.vmap(lambda a: jnp.sum(w * jnp.square(a - constraints.action_target)))(cands.x.a)
    best = jax.tree.map(lambda c: c[jnp.argmin(loss)], (cands.x, cands.diagnostics))
    ex = wd.ExecState(world_state, constraints.feedback, jnp.zeros((), jnp.int32))
    return samplers.SampleResult(x=best[0], exec=ex, diagnostics=best[1], context=None)


def _committed(chunk_a: jax.Array, execution) -> jax.Array:
    """Previous chunk aligned to the new one: Y^A[i] = A_prev[s + i] for i < H - s, else 0."""
    horizon = chunk_a.shape[0]
    idx = jnp.arange(horizon) + execution
    return jnp.where((idx < horizon)[:, None], chunk_a[jnp.minimum(idx, horizon - 1)], 0.0)


def _hand_off(world: wd.World, ex: wd.ExecState, hist: hs.History, y_a, chunk_a, offsets, window: int,
              delay, s, t0):
    """The rest of a wave after its solve, in one loop over transitions `ex.done .. max(delay, s) - 1`.

    Transitions below `delay` are the committed overlap `y_a` that the clock released
    after the last evaluation: observed as feedback, as inside the solve. At hand-off
    the wave's observed transitions are promoted into the history; the new chunk's
    actions `delay .. s - 1` then go straight into it. One loop for both kinds keeps
    one copy of the environment step (most of the program's XLA compile) instead of
    two; their latents wait in a [H] buffer until the promotion has run, so the
    history's order is that of execution.

    Returns:
      (ExecState after the wave's transitions, history for the next launch).
    """
    chex.assert_equal_shape([y_a, chunk_a])  # [H, d_a]: the committed overlap and the new chunk, aligned
    horizon = chunk_a.shape[0]
    last = horizon - 1

    def body(carry):
        e, zs, ts = carry
        j = e.done
        i, overlap = jnp.minimum(j, last), j < delay
        nxt, z = wd.transition(world, e, jnp.where(overlap, y_a[i], chunk_a[i]), offsets, window)
        # only the committed overlap is feedback; the new chunk's own actions go straight to the history
        feedback = jax.tree.map(lambda new, old: jnp.where(overlap, new, old), nxt.feedback, e.feedback)
        return nxt._replace(feedback=feedback), zs.at[i].set(z), ts.at[i].set(nxt.world[1].t)

    carry = (ex, jnp.zeros((horizon,) + hist.z.shape[1:], hist.z.dtype), jnp.zeros((horizon,), jnp.int32))
    ex, zs, ts = jax.lax.while_loop(lambda c: c[0].done < jnp.maximum(delay, s), body, carry)
    hist = hs.promote(hist, ex.feedback, y_a, delay, t0)
    hist = jax.lax.fori_loop(delay, s, lambda j, h: hs.append(h, zs[j], chunk_a[j], ts[j]), hist)
    return ex, hist


def _wave(policy, env: EnvFns, spec: RolloutSpec, params: RolloutParams, carry: _Carry, w):
    """Launch, solve with the overlap executing inside, hand off, execute to t + s."""
    env_state, log = carry.world
    t0, s = log.t, params.execution
    delay = jnp.where(w == 0, 0, params.delay)  # the first chunk is awaited
    # The model is told how many of its states will be observed: by default the delay under state feedback, else 0.
    observed = delay * params.told
    cond = Condition(history=hs.history_tokens(carry.hist, spec.hist_stride), task=carry.task, observed=observed)
    y_a = _committed(carry.chunk_a, s)
    w_a = masks.action_weights(delay, s, spec.horizon, params.schedule) * (w > 0)
    d_z = carry.hist.z.shape[-1]
    constraints = samplers.Constraints(
        action_target=y_a, action_weight=w_a,
        feedback=fb.feedback_init(log.z[t0], spec.n_slots, d_z * spec.window, spec.horizon, params.encoder_stride),
        offsets=clocks.slot_offsets(spec.n_slots, spec.state_stride),
    )
    world = _world(env, policy.decode_action)
    key = jax.random.fold_in(carry.key, w)
    gparams = dataclasses.replace(params.guidance, mode=params.mode)
    if spec.bid_samples > 0:
        res = _sample_bid(policy, spec, gparams, cond, constraints, delay, key, world, carry.world, y_a,
                          params.temperature)
    else:
        x0 = initial_noise(key, constraints.feedback.target.shape, y_a.shape, params.temperature)
        res = _sample(policy, spec, gparams, cond, constraints, delay, x0, world, carry.world, y_a)
    # The sampler's chunk becomes the next wave's carry: the same [n_slots, d_z] and [H, d_a] as it was launched with.
    chex.assert_shape([res.x.z, res.x.a], [constraints.feedback.target.shape, y_a.shape])
    # Hand-off: observed transitions become history only now, before the next launch.
    ex, hist = _hand_off(world, res.exec, carry.hist, y_a, res.x.a, constraints.offsets, spec.window, delay, s, t0)
    state = ex.world
    diff = jnp.where((jnp.arange(spec.horizon) < delay)[:, None], res.x.a - y_a, 0.0)
    record = WaveRecord(
        t=t0, delay=delay, z_hat=res.x.z, a_hat=res.x.a, committed=y_a,
        prefix_error=jnp.sqrt(jnp.sum(diff**2) / jnp.maximum(delay * y_a.shape[-1], 1)),
        history_t=carry.hist.t, feedback_rejected=ex.feedback.rejected, diagnostics=res.diagnostics,
    )
    return _Carry(state, hist, res.x.a, carry.task, carry.key), record


def split_episode_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(environment reset key, chunk noise key) of the episode with key `key`."""
    k_env, k_noise = jax.random.split(key)
    return k_env, k_noise


def episode(policy, env: EnvFns, spec: RolloutSpec, params: RolloutParams, key: jax.Array) -> EpisodeResult:
    """One closed-loop episode: `lax.scan` over waves (unbatched; see `evaluate`).

    Args:
      policy: JointPolicy or StagewisePolicy (matching `spec.arch`).
      env: environment callables.
      spec: static rollout shape.
      params: traced knobs (mode, delay, execution, schedule, gains).
      key: episode key; the environment reset and the chunk noise derive from it,
        so episodes with the same key are paired across modes.
    """
    k_env, k_noise = split_episode_key(key)
    env_state = env.reset(k_env)
    z0 = env.latent(env_state)
    d_a = policy.action_size
    log = EpisodeLog(
        z=jnp.zeros((spec.log_length,) + z0.shape, z0.dtype).at[0].set(z0),
        action=jnp.zeros((spec.log_length, d_a), z0.dtype),
        success=jnp.zeros((spec.log_length,), bool).at[0].set(env.success(env_state)),
        t=jnp.zeros((), jnp.int32),
    )
    hist = hs.history_init(z0, d_a, hs.history_length(spec.n_hist, spec.hist_stride))
    carry = _Carry((env_state, log), hist, jnp.zeros((spec.horizon, d_a), z0.dtype), env.condition(env_state), k_noise)
    carry, waves = jax.lax.scan(lambda c, w: _wave(policy, env, spec, params, c, w), carry, jnp.arange(spec.num_waves))
    log = carry.world[1]
    scored = jnp.arange(spec.log_length) <= spec.episode_length
    hit = log.success & scored
    norms = jnp.linalg.norm(log.action, axis=-1) * (jnp.arange(spec.log_length) < spec.episode_length)
    return EpisodeResult(
        success=jnp.any(hit),
        length=jnp.where(jnp.any(hit), jnp.argmax(hit), spec.episode_length).astype(jnp.int32),
        max_action_norm=jnp.max(norms),
        log=log, waves=waves, promotion_mismatches=carry.hist.mismatches,
    )


def evaluate(policy, env: EnvFns, spec: RolloutSpec, params: RolloutParams, keys: jax.Array) -> EpisodeResult:
    """Episodes in parallel: `vmap` of `episode` over params [B] and keys [B, 2]."""
    return jax.vmap(lambda p, k: episode(policy, env, spec, p, k))(params, keys)
