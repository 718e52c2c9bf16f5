"""Joint and stage-wise FBFM samplers: one `lax.scan` over solver evaluations.

Modes NONE, RTC and FBFM are one code path: a traced mode only gates the
action and state masks (App. C), so one compiled sampler runs all three and
`vmap` over modes, gains, delays or release schedules just works.

The environment can run inside the scan (the pseudo-asynchronous clock,
Section 4.2): before evaluation k the committed overlap actions are executed
until `released[k]` transitions have happened (`fbfm_jax.world`); each
transition's encoded latent enters the rolling feedback stream and installs
the slots it realizes. A precomputed latent sequence (prediction-only use)
enters the same way through `fbfm_jax.world.replay_world`.

Samplers work on one sample; `vmap` them over a batch. Static arguments
(number of steps, solver, window) are Python values; everything else is traced.

Beyond the paper's proportional field, `GuidanceParams` may carry a PID law
(`fbfm_jax.pid`, its state in the scan carry, fresh for every flow) and
safeguards (`fbfm_jax.safeguard`, applied before the non-finite fallback).
Each is either None, compiled out (the paper's program), or traced arrays:
then one program runs every value and selection.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from fbfm_jax import feedback as fb
from fbfm_jax import guidance, masks, validation
from fbfm_jax import pid as pid_law
from fbfm_jax import safeguard as guards
from fbfm_jax.masks import JointChunk
from fbfm_jax.solvers import Euler
from fbfm_jax.world import ExecState, Run, World

__all__ = [
    "GuidanceParams",
    "guidance_params",
    "Schedule",
    "make_schedule",
    "Constraints",
    "StepDiagnostics",
    "SampleResult",
    "sample_joint",
    "sample_stagewise",
    "sample_unguided",
    "split_clock",
    "sample_states",
    "refreshed_context",
]

PyTree = Any


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GuidanceParams:
    """Traced guidance knobs of one sample (App. E)."""

    mode: jax.Array  # [] int32: a masks.Mode value
    kp: jax.Array  # []: proportional state gain
    p_z: jax.Array  # []: state modality balance
    p_a: jax.Array  # []: action modality balance
    beta: jax.Array  # []: clip of the guidance weight
    confidence: jax.Array  # [n_slots] or []: state-slot confidence weights in [0, 1]
    # []: weight of the stage-wise action context's refresh (eq. state-context-refresh) in [0, 1]: 1 the paper's,
    # 0 the action flow on the state flow's own endpoint (the ablation `fbfm_own_context`)
    refresh: jax.Array
    # None: compiled out (the paper's field); else traced (rows of one vmap must all have it or all not)
    safeguard: guards.SafeguardParams | None = None  # code, rho, clip: each []
    pid: pid_law.PIDGains | None = None  # ki, kd: each []


def guidance_params(mode=masks.Mode.FBFM, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0, confidence=1.0, *,
                    safeguard=None, rho=None, clip=None, ki=None, kd=None, refresh=1.0) -> GuidanceParams:
    """GuidanceParams from Python or array values, validated where concrete.

    Args (beyond the gains of App. E):
      safeguard, rho, clip: a `fbfm_jax.safeguard.SAFEGUARDS` name (or code), the trust-region
        ratio (> 0, default 1) and the guided endpoint's token-norm bound (> 0, required with
        "clip"); all None leaves the safeguards out of the program.
      ki, kd: integral and derivative gains (>= 0, the other defaults to 0) of `fbfm_jax.pid`;
        both None leaves the law proportional, compiled out.
      refresh: weight in [0, 1] of the stage-wise action context's refresh from the feedback (1: eq.
        state-context-refresh; 0: the state flow's own endpoint).
    """
    for name, value in (("kp", kp), ("p_z", p_z), ("p_a", p_a), ("beta", beta)):
        validation.check_positive(name, value)
    validation.check_unit_interval("confidence", confidence)
    validation.check_unit_interval("refresh", refresh)
    masks.mode_gates(mode)  # validates the mode
    guard = None
    if not (safeguard is None and rho is None and clip is None):
        guard = guards.safeguard_params("none" if safeguard is None else safeguard, 1.0 if rho is None else rho, clip)
    gains = None
    if not (ki is None and kd is None):
        gains = pid_law.pid_gains(0.0 if ki is None else ki, 0.0 if kd is None else kd)
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return GuidanceParams(
        mode=jnp.asarray(mode, jnp.int32), kp=f32(kp), p_z=f32(p_z), p_a=f32(p_a), beta=f32(beta),
        confidence=f32(confidence), refresh=f32(refresh), safeguard=guard, pid=gains,
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Schedule:
    """Solver and clock schedule of one solve (all traced)."""

    taus: jax.Array  # [K + 1] float32: flow times, 0 -> 1
    native: jax.Array  # [K] bool: solver steps that evaluate the model
    released: jax.Array  # [K + 1] int32: transitions executed before each evaluation


def make_schedule(taus: jax.Array, released: jax.Array | None = None, native: jax.Array | None = None) -> Schedule:
    """Schedule with defaults: every step native, no transitions during the solve."""
    k = taus.shape[0] - 1
    if k < 1:
        raise ValueError(f"taus must hold at least 2 flow times; got shape {taus.shape}")
    released = jnp.zeros((k + 1,), jnp.int32) if released is None else jnp.asarray(released, jnp.int32)
    native = jnp.ones((k,), bool) if native is None else jnp.asarray(native, bool)
    validation.check_same_shape("released", released.shape, (k + 1,), "num_evals + 1")
    validation.check_same_shape("native", native.shape, (k,), "num_evals")
    return Schedule(taus=jnp.asarray(taus, jnp.float32), native=native.at[0].set(True), released=released)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Constraints:
    """What a wave's chunk is constrained by (eq. joint-feedback-target)."""

    action_target: jax.Array  # [H, d_a]: committed previous actions Y^A, aligned
    action_weight: jax.Array  # [H]: W^A before the mode gate (prefix weights)
    feedback: fb.FeedbackState  # state feedback at launch (the world adds to it)
    offsets: jax.Array  # [n_slots] int32: transitions realizing each slot


class StepDiagnostics(NamedTuple):
    """Per-evaluation records, stacked by the scan (App. C, "Diagnostics")."""

    tau: jax.Array  # []: flow time of the evaluation
    lam: jax.Array  # []: guidance weight
    endpoint_error_z: jax.Array  # []: RMS of Y - x1_hat over active state coordinates
    endpoint_error_a: jax.Array  # []: RMS of Y - x1_hat over active action coordinates
    correction_z: jax.Array  # []: norm of lam * g over state coordinates (proposed: before any safeguard)
    correction_a: jax.Array  # []: norm of lam * g over action coordinates (proposed: before any safeguard)
    active_z: jax.Array  # []: active state coordinates
    active_a: jax.Array  # []: active action coordinates
    version: jax.Array  # [] int32: feedback version read by the evaluation
    released: jax.Array  # [] int32: transitions executed before the evaluation
    refreshed: jax.Array  # [] bool: native velocity and Jacobian freshly evaluated
    rejected: jax.Array  # [] bool: non-finite guided update replaced by the native one
    guarded: jax.Array  # [] bool: a selected safeguard changed the guided update (fbfm_jax.safeguard)


class SampleResult(NamedTuple):
    """Output of a sampler."""

    x: PyTree  # generated chunk (JointChunk, or (z, a) for stage-wise)
    exec: ExecState  # world state and feedback after the wave's transitions
    diagnostics: StepDiagnostics  # each field [K] (stage-wise: [K_Z + K_A])
    context: PyTree  # stage-wise: the final refreshed state context Z_check; joint: None


class _Stage(NamedTuple):
    """One flow of a sampler: its field, constraint, and modality split."""

    field: Callable  # (x, tau, feedback) -> v
    constraint: Callable  # feedback -> (target, weight, precond)
    split: Callable  # tree like x -> (state part or None, action part or None)


class _Carry(NamedTuple):
    x: PyTree  # current sample
    solver: PyTree  # solver history (native velocities)
    v: PyTree  # latest native velocity
    jac: tuple  # flattened residuals of the latest endpoint pullback (reuse only)
    exec: ExecState
    pid: pid_law.PIDState | None  # integral, x1_prev like x; tau_prev, started []; None: proportional law


def _norm(tree) -> jax.Array:
    if tree is None:
        return jnp.zeros((), jnp.float32)
    return jnp.sqrt(sum(jnp.sum(jnp.square(l.astype(jnp.float32))) for l in jax.tree.leaves(tree)))


def _masked_rms(diff, weight) -> jax.Array:
    if diff is None:
        return jnp.zeros((), jnp.float32)
    w = jnp.broadcast_to(weight, diff.shape) != 0
    n = jnp.maximum(jnp.sum(w), 1)
    return jnp.sqrt(jnp.sum(jnp.where(w, jnp.square(diff.astype(jnp.float32)), 0.0)) / n)


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(l)) for l in jax.tree.leaves(tree)]))


def _guided_scan(stage: _Stage, solver, x0, schedule: Schedule, params: GuidanceParams, reuse: bool, run: Run,
                 ex0: ExecState):
    """Runs one flow: release transitions, snapshot, (re)linearize, guide, safeguard, reject, update."""
    if params.safeguard is not None:  # GuidanceParams built by hand: the factories' checks, where concrete
        guards.check_safeguard(params.safeguard.code, params.safeguard.rho, params.safeguard.clip)
    if params.pid is not None:
        pid_law.check_gain("ki", params.pid.ki)
        pid_law.check_gain("kd", params.pid.kd)
    treedef_box: list = []

    def linearize(x, tau, snap):
        v, _, pullback = guidance.linearize_endpoint(lambda x_, t_: stage.field(x_, t_, snap), x, tau)
        leaves, treedef = jax.tree.flatten(pullback)
        treedef_box[:] = [treedef]
        return v, tuple(leaves)

    if reuse:
        # Shapes of the residuals for the initial carry; step 0 always evaluates.
        v_shape, jac_shape = jax.eval_shape(linearize, x0, schedule.taus[0], ex0.feedback)
        v_init, jac_init = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), (v_shape, jac_shape))
    else:
        v_init, jac_init = jax.tree.map(jnp.zeros_like, x0), ()

    def step(carry: _Carry, k):
        ex = run.release(carry.exec, schedule.released[k])
        snap = ex.feedback
        tau, h = schedule.taus[k], schedule.taus[k + 1] - schedule.taus[k]
        fresh = schedule.native[k] | (k == 0)
        if reuse:
            # The pullback cannot be a cond output itself (its treedef holds a jaxpr);
            # carry its residual leaves and rebuild it (DESIGN.md, "Notes").
            v, jac = jax.lax.cond(fresh, lambda: linearize(carry.x, tau, snap), lambda: (carry.v, carry.jac))
            pullback = jax.tree.unflatten(treedef_box[0], jac)
        else:
            v, _, pullback = guidance.linearize_endpoint(lambda x_, t_: stage.field(x_, t_, snap), carry.x, tau)
            jac, fresh = (), jnp.ones((), bool)
        target, weight, precond = stage.constraint(snap)
        law = None if params.pid is None else (params.pid, carry.pid, h)
        v_guided, aux = guidance.guide_from_linearization(
            v, pullback, carry.x, tau, target, weight, precond=precond, beta=params.beta, pid=law,
            safeguard=params.safeguard,
        )
        # Safeguard (App. C): a non-finite guided update falls back to the native one.
        finite = _all_finite(v_guided)
        v_used = jax.tree.map(lambda a, b: jnp.where(finite, a, b), v_guided, v)
        # A rejected evaluation leaves no trace in the law's memory either.
        pid_next = None if law is None else jax.tree.map(lambda a, b: jnp.where(finite, a, b), aux.pid, carry.pid)
        x_next, solver_state = solver.update(carry.solver, carry.x, v_used, v, h)
        diag = _diagnostics(stage, aux, tau, target, weight, snap, ex.done, fresh, ~finite)
        return _Carry(x_next, solver_state, v, jac, ex, pid_next), diag

    carry0 = _Carry(x0, solver.init(x0), v_init, jac_init, ex0, None if params.pid is None else pid_law.pid_init(x0))
    carry, diags = jax.lax.scan(step, carry0, jnp.arange(schedule.taus.shape[0] - 1))
    return carry.x, carry.exec, diags


def _diagnostics(stage, aux, tau, target, weight, snap, done, refreshed, rejected) -> StepDiagnostics:
    full_w = jax.tree.map(lambda w, x: jnp.broadcast_to(w, jnp.shape(x)), weight, aux.x1_hat)
    (g_z, g_a), (y_z, y_a) = stage.split(aux.g), stage.split(target)
    (x_z, x_a), (w_z, w_a) = stage.split(aux.x1_hat), stage.split(full_w)

    def err(y, x, w):
        return jnp.zeros((), jnp.float32) if y is None else _masked_rms(y - x, w)

    def count(w):
        return jnp.zeros((), jnp.float32) if w is None else masks.active_count(w)

    return StepDiagnostics(
        tau=jnp.asarray(tau, jnp.float32),
        lam=jnp.asarray(aux.lam, jnp.float32),
        endpoint_error_z=err(y_z, x_z, w_z),
        endpoint_error_a=err(y_a, x_a, w_a),
        correction_z=_norm(g_z) * aux.lam,
        correction_a=_norm(g_a) * aux.lam,
        active_z=count(w_z),
        active_a=count(w_a),
        version=snap.version,
        released=jnp.asarray(done, jnp.int32),
        refreshed=jnp.asarray(refreshed, bool),
        rejected=jnp.asarray(rejected, bool),
        guarded=jnp.asarray(aux.guarded, bool) & ~jnp.asarray(rejected, bool),
    )


def _start(constraints: Constraints, world, world_state, overlap_actions, window) -> tuple[Run, ExecState]:
    if world is not None and overlap_actions is None:
        raise ValueError("overlap_actions ([H, d_a] committed actions to execute) is required with a world")
    run = Run(world, overlap_actions, constraints.offsets, window)
    return run, ExecState(world_state, constraints.feedback, jnp.zeros((), jnp.int32))


def _check_chunk(x0: JointChunk, constraints: Constraints) -> None:
    validation.check_same_shape("action_target", constraints.action_target.shape, x0.a.shape, "[H, d_a] of the chunk")
    validation.check_same_shape("action_weight", constraints.action_weight.shape, x0.a.shape[:1], "[H]")
    validation.check_same_shape(
        "feedback.target", constraints.feedback.target.shape, x0.z.shape, "[n_slots, d_z] of the chunk"
    )
    validation.check_same_shape("offsets", constraints.offsets.shape, x0.z.shape[:1], "[n_slots]")
    validation.check_unit_interval("action_weight", constraints.action_weight)


def sample_joint(
    field: Callable,
    x0: JointChunk,
    constraints: Constraints,
    params: GuidanceParams,
    schedule: Schedule,
    *,
    solver=Euler(),
    world: World | None = None,
    world_state: PyTree = None,
    overlap_actions: jax.Array | None = None,
    window: int = 1,
    reuse: bool = False,
    release_all: bool = True,
    measured: bool = False,
) -> SampleResult:
    """Joint FBFM (Q = X): one flow over [Z; A] with the block mask (Section 3.4).

    A state residual corrects the action coordinates through the cross-modal
    Jacobian block (eq. direct-state-to-action-correction).

    Args:
      field: native joint field `field(x: JointChunk, tau) -> JointChunk` (conditioning bound); with
        `measured`, `field(x, tau, (y, w)) -> JointChunk`, (y, w) the latest feedback's measured slots
        (`measured_slots`: w = 0 in modes without state feedback, so NONE and RTC see the unconditioned prior).
      x0: JointChunk(z=[n_slots, d_z], a=[H, d_a]) of noise X^0.
      constraints: committed actions, prefix weights, launch feedback, slot offsets.
      params: traced mode, gains, beta and confidences.
      schedule: flow times, native-evaluation flags, release clock.
      solver: a solver of `fbfm_jax.solvers` (static).
      world, world_state, overlap_actions: environment executed inside the scan.
      window: observations per slot target (static).
      reuse: honour `schedule.native` and reuse the native velocity and Jacobian at
        skipped evaluations (static).
      release_all: execute, before returning, the transitions the clock releases after
        the last evaluation (up to `schedule.released[-1]`, the delay) (static). False
        leaves them to the caller, whose own loop goes on from `exec.done`; the closed
        loop does, so that its program holds one copy of the environment step fewer.
      measured: the field reads the measured slots (static).
    Returns:
      SampleResult with x the generated JointChunk.
    """
    _check_chunk(x0, constraints)
    gates = masks.mode_gates(params.mode)
    d_z, d_a = x0.z.shape[-1], x0.a.shape[-1]

    def constraint(snap: fb.FeedbackState):
        w_z = fb.slot_weights(snap, params.confidence) * gates.state
        weight = masks.joint_weights(w_z, constraints.action_weight * gates.action, d_z, d_a)
        target = JointChunk(z=snap.target, a=constraints.action_target)
        precond = JointChunk(z=params.kp * params.p_z, a=params.p_a)
        return target, weight, precond

    stage = _Stage(field=_stage_field(field, params, gates.state, measured), constraint=constraint,
                   split=lambda t: (t.z, t.a))
    run, ex0 = _start(constraints, world, world_state, overlap_actions, window)
    x, ex, diags = _guided_scan(stage, solver, x0, schedule, params, reuse, run, ex0)
    if release_all:
        ex = run.release(ex, schedule.released[-1])
    return SampleResult(x=x, exec=ex, diagnostics=diags, context=None)


def refreshed_context(z_hat: jax.Array, snap: fb.FeedbackState, confidence, gate) -> jax.Array:
    """Z_check = (I - W) Z_hat + W Y from the latest feedback (eq. state-context-refresh)."""
    w = (fb.slot_weights(snap, confidence) * gate)[:, None]
    return (1.0 - w) * z_hat + w * snap.target


def sample_stagewise(
    state_field: Callable,
    action_field: Callable,
    z0: jax.Array,
    a0: jax.Array,
    constraints: Constraints,
    params: GuidanceParams,
    state_schedule: Schedule,
    action_schedule: Schedule,
    *,
    solver=Euler(),
    world: World | None = None,
    world_state: PyTree = None,
    overlap_actions: jax.Array | None = None,
    window: int = 1,
    reuse: bool = False,
    release_all: bool = True,
    measured: bool = False,
) -> SampleResult:
    """Stage-wise FBFM (Q = Z, then Q = A), Section 3.3.

    The state flow is guided by the dynamic state mask. The action flow is then
    conditioned on the state context refreshed from the latest feedback snapshot
    at every action evaluation (eq. state-context-refresh) and guided by the
    fixed action-overlap target. Feedback that arrives after the state flow has
    ended refreshes the action context; it does not restart the state flow.

    Args:
      state_field: `state_field(z [n_slots, d_z], tau) -> v`; with `measured`, `state_field(z, tau,
        (y, w)) -> v`, (y, w) the latest feedback's measured slots (`measured_slots`).
      action_field: `action_field(a [H, d_a], tau, context [n_slots, d_z]) -> v`.
      z0, a0: noise for the two flows.
      state_schedule, action_schedule: the two flows' schedules; their `released`
        clocks run on one environment (see `split_clock`).
      Other arguments as in `sample_joint`.
    Returns:
      SampleResult with x = JointChunk(z=Z_hat, a=A_hat) and context = the final Z_check
      (refreshed from the feedback of `exec`: with `release_all=False`, that of the last
      action evaluation).
    """
    _check_chunk(JointChunk(z0, a0), constraints)
    gates = masks.mode_gates(params.mode)
    state_stage = _state_stage(state_field, params, gates.state, measured)
    run, ex0 = _start(constraints, world, world_state, overlap_actions, window)
    z_hat, ex, diag_z = _guided_scan(state_stage, solver, z0, state_schedule, params, reuse, run, ex0)

    context = lambda snap: refreshed_context(z_hat, snap, params.confidence, gates.state * params.refresh)  # noqa: E731
    action_stage = _Stage(
        field=lambda a, tau, snap: action_field(a, tau, context(snap)),
        constraint=lambda snap: (
            constraints.action_target, (constraints.action_weight * gates.action)[:, None], params.p_a
        ),
        split=lambda t: (None, t),
    )
    a_hat, ex, diag_a = _guided_scan(action_stage, solver, a0, action_schedule, params, reuse, run, ex)
    if release_all:
        ex = run.release(ex, action_schedule.released[-1])
    diags = jax.tree.map(lambda p, q: jnp.concatenate([p, q]), diag_z, diag_a)
    return SampleResult(x=JointChunk(z=z_hat, a=a_hat), exec=ex, diagnostics=diags, context=context(ex.feedback))


def measured_slots(snap: fb.FeedbackState, confidence, gate) -> tuple[jax.Array, jax.Array]:
    """The measured slots of a feedback snapshot as a state flow trained on them reads them
    (models.config.WAMConfig.state_measured): the target Y [n_slots, d_z] and the slot weights of the dynamic
    state mask [n_slots] (eq. dynamic-state-mask), 0 where nothing is observed and in modes without state
    feedback (`gate` 0), so NONE and RTC see the model's unconditioned prior."""
    return snap.target, fb.slot_weights(snap, confidence) * gate


def _stage_field(field: Callable, params: GuidanceParams, gate, measured: bool) -> Callable:
    """A stage's `(x, tau, snap) -> v` from the native `field(x, tau)`, or with `measured` from
    `field(x, tau, (y, w))`, handed the snapshot's measured slots (`measured_slots`)."""
    if measured:
        return lambda x, tau, snap: field(x, tau, measured_slots(snap, params.confidence, gate))
    return lambda x, tau, snap: field(x, tau)


def _state_stage(state_field: Callable, params: GuidanceParams, gate, measured: bool = False) -> _Stage:
    """The state flow: guided by the dynamic state mask and the state preconditioner kp * p_z; with `measured`
    the field also reads the snapshot's measured slots."""
    field = _stage_field(state_field, params, gate, measured)

    def constraint(snap):
        target, weight = measured_slots(snap, params.confidence, gate)  # the guidance's Y and W, per slot
        return target, weight[:, None], params.kp * params.p_z

    return _Stage(
        field=field,
        constraint=constraint,
        split=lambda t: (t, None),
    )


def sample_states(
    state_field: Callable,
    z0: jax.Array,
    feedback: fb.FeedbackState,
    offsets: jax.Array,
    params: GuidanceParams,
    schedule: Schedule,
    *,
    solver=Euler(),
    world: World | None = None,
    world_state: PyTree = None,
    window: int = 1,
    reuse: bool = False,
) -> SampleResult:
    """State-only FBFM (a world model, no actions): the state flow with dynamic feedback.

    With `fbfm_jax.world.replay_world()` and a precomputed latent sequence this is the
    prediction-only use: measurements are released by `schedule.released` and
    constrain the slots they realize (Section 5.4, App. F). FBFM mode enables the
    state mask; NONE and RTC leave the prediction open loop.

    Args:
      state_field: `state_field(z [n_slots, d_z], tau) -> v`.
      z0: [n_slots, d_z] noise.
      feedback: launch feedback; offsets: [n_slots] slot realization counts.
    Returns:
      SampleResult with x the generated [n_slots, d_z] states.
    """
    validation.check_same_shape("feedback.target", feedback.target.shape, z0.shape, "[n_slots, d_z] of z0")
    validation.check_same_shape("offsets", offsets.shape, z0.shape[:1], "[n_slots]")
    stage = _state_stage(state_field, params, masks.mode_gates(params.mode).state)
    # No actions: the world ignores the (empty) action it is handed.
    run = Run(world, jnp.zeros((1, 0), z0.dtype), offsets, window)
    ex0 = ExecState(world_state, feedback, jnp.zeros((), jnp.int32))
    z, ex, diags = _guided_scan(stage, solver, z0, schedule, params, reuse, run, ex0)
    ex = run.release(ex, schedule.released[-1])
    return SampleResult(x=z, exec=ex, diagnostics=diags, context=None)


def split_clock(released: jax.Array, num_state_evals: int) -> tuple[jax.Array, jax.Array]:
    """Splits one clock over K_Z + K_A evaluations into the two flows' clocks.

    Returns:
      ([K_Z + 1], [K_A + 1]) int32; entry K_Z is shared (before the first action evaluation).
    """
    return released[: num_state_evals + 1], released[num_state_evals:]


def sample_unguided(field: Callable, x0: PyTree, taus: jax.Array, *, solver=Euler()) -> PyTree:
    """The plain native sampler (no guidance, no feedback), the reference for NONE mode."""

    def step(carry, k):
        x, state = carry
        v = field(x, taus[k])
        x_next, state = solver.update(state, x, v, v, taus[k + 1] - taus[k])
        return (x_next, state), None

    (x, _), _ = jax.lax.scan(step, (x0, solver.init(x0)), jnp.arange(taus.shape[0] - 1))
    return x
