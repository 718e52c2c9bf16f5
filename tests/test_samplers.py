"""Tests of the joint and stage-wise samplers: exactness, modes, feedback timing, recompiles."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import clock, feedback, guidance, masks, samplers, solvers, world
from fbfm_jax.masks import JointChunk
from tests.helpers import count_traces, joint_field, mlp_field, tree_equal

N, DZ, H, DA, K = 4, 3, 16, 2, 10
OFFSETS = clock.slot_offsets(N, 4)


@pytest.fixture(scope="module")
def problem():
    field = joint_field(jax.random.PRNGKey(0), N, DZ, H, DA)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(1), 4)
    x0 = JointChunk(jax.random.normal(k1, (N, DZ)), jax.random.normal(k2, (H, DA)))
    committed = jax.random.normal(k3, (H, DA))
    latents = jax.random.normal(k4, (H, DZ))  # what the world will show, one per transition
    return field, x0, committed, latents


def _constraints(committed, delay=8, execution=8, schedule="zeros"):
    return samplers.Constraints(
        action_target=committed,
        action_weight=masks.action_weights(delay, execution, H, schedule),
        feedback=feedback.feedback_init(jnp.zeros(DZ), N, DZ, H),
        offsets=OFFSETS,
    )


def _run(field, x0, committed, latents, mode, delay=8, kp=1.0, beta=10.0, reuse=False, native=None, solver=None):
    cons = _constraints(committed, delay=delay)
    sched = samplers.make_schedule(solvers.flow_times(K), clock.lockstep_clock(K, delay), native)
    params = samplers.guidance_params(mode=mode, kp=kp, beta=beta)
    return samplers.sample_joint(
        field, x0, cons, params, sched, world=world.replay_world(), world_state=(latents, 0),
        overlap_actions=committed, reuse=reuse, solver=solver or solvers.Euler(),
    )


def test_none_mode_is_bitwise_the_unguided_sampler(problem):
    field, x0, committed, latents = problem
    ref = samplers.sample_unguided(field, x0, solvers.flow_times(K))
    res = _run(field, x0, committed, latents, masks.Mode.NONE)
    chex.assert_trees_all_equal(res.x, ref)
    # Feedback arrived (versions grew), yet it never changed the chunk.
    assert int(res.diagnostics.version[-1]) == 2
    other = _run(field, x0, committed, -latents, masks.Mode.NONE)
    chex.assert_trees_all_equal(other.x, res.x)
    jit_ref = jax.jit(lambda x: samplers.sample_unguided(field, x, solvers.flow_times(K)))(x0)
    jit_res = jax.jit(lambda x: _run(field, x, committed, latents, masks.Mode.NONE).x)(x0)
    chex.assert_trees_all_equal(jit_res, jit_ref)


def test_modes_constrain_what_they_should(problem):
    field, x0, committed, latents = problem
    out = {m: _run(field, x0, committed, latents, m).x for m in masks.Mode}
    prefix = lambda x: float(jnp.abs(x.a[:8] - committed[:8]).max())  # noqa: E731
    assert prefix(out[masks.Mode.RTC]) < 0.05 * prefix(out[masks.Mode.NONE])
    assert prefix(out[masks.Mode.FBFM]) < 0.1 * prefix(out[masks.Mode.NONE])
    # Slot 0 is realized by transition 4, seen from evaluation 4 on: FBFM pulls it to the observation.
    slot0 = lambda x: float(jnp.abs(x.z[0] - latents[3]).max())  # noqa: E731
    assert slot0(out[masks.Mode.FBFM]) < 0.1 * slot0(out[masks.Mode.RTC])
    # RTC leaves the state slots to the model: only the action mask is active.
    diag = _run(field, x0, committed, latents, masks.Mode.RTC).diagnostics
    assert float(diag.active_z.max()) == 0.0 and float(diag.active_a.min()) == 8 * DA


def test_dynamic_state_mask_follows_the_clock(problem):
    field, x0, committed, latents = problem
    diag = _run(field, x0, committed, latents, masks.Mode.FBFM).diagnostics
    release = clock.slot_release_steps(clock.lockstep_clock(K, 8), OFFSETS)
    expected = [DZ * float(jnp.sum(masks.state_weights(release, k) > 0)) for k in range(K)]
    np.testing.assert_array_equal(diag.active_z, expected)
    np.testing.assert_array_equal(diag.released, clock.lockstep_clock(K, 8)[:K])
    np.testing.assert_array_equal(diag.version, [int(e) // DZ for e in expected])


def test_gaussian_closed_form_conditional():
    """Data N(mu, Sigma): exact velocity known; hard-masked coordinates reach the target and
    the unobserved ones have the Gaussian conditional mean and spread."""
    d, n_obs = 6, 3
    rng = np.random.default_rng(0)
    a = rng.normal(size=(d, d))
    sigma = a @ a.T / d + 0.3 * np.eye(d)
    mu = rng.normal(size=d)
    y = np.array([0.5, -1.0, 0.3])
    s_j, mu_j = jnp.asarray(sigma, jnp.float32), jnp.asarray(mu, jnp.float32)

    def field(x: JointChunk, tau):
        flat = jnp.concatenate([x.z[:, 0], x.a[:, 0]])
        cov = (1 - tau) ** 2 * jnp.eye(d) + tau**2 * s_j
        v = mu_j + (tau * s_j - (1 - tau) * jnp.eye(d)) @ jnp.linalg.solve(cov, flat - tau * mu_j)
        return JointChunk(v[:n_obs, None], v[n_obs:, None])

    fb = feedback.feedback_init(jnp.zeros(1), n_obs, 1, n_obs)
    for i in range(n_obs):
        fb = feedback.install(fb, i, jnp.asarray(y[i : i + 1], jnp.float32))
    cons = samplers.Constraints(jnp.zeros((3, 1)), jnp.zeros(3), fb, jnp.arange(1, 4))
    sched = samplers.make_schedule(solvers.flow_times(100))
    params = samplers.guidance_params(mode=masks.Mode.FBFM, beta=100.0)
    sample = jax.jit(jax.vmap(lambda x0: samplers.sample_joint(field, x0, cons, params, sched).x))
    noise = jax.random.normal(jax.random.PRNGKey(0), (4096, d))
    xs = sample(JointChunk(noise[:, :n_obs, None], noise[:, n_obs:, None]))
    obs, unobs = np.asarray(xs.z[..., 0]), np.asarray(xs.a[..., 0])
    o, u = slice(0, n_obs), slice(n_obs, d)
    cond_mean = mu[u] + sigma[u, o] @ np.linalg.solve(sigma[o, o], y - mu[o])
    cond_std = np.sqrt(np.diag(sigma[u, u] - sigma[u, o] @ np.linalg.solve(sigma[o, o], sigma[o, u])))
    np.testing.assert_allclose(obs, np.broadcast_to(y, obs.shape), atol=1e-3)
    # Mean within ~4 standard errors (std / sqrt(4096) <= 0.015) plus a small discretisation bias.
    np.testing.assert_allclose(unobs.mean(0), cond_mean, atol=0.06)
    np.testing.assert_allclose(unobs.std(0), cond_std, rtol=0.1)


def test_cross_modal_correction():
    x = JointChunk(jax.random.normal(jax.random.PRNGKey(2), (N, DZ)), jax.random.normal(jax.random.PRNGKey(3), (H, DA)))
    y = JointChunk(jnp.ones((N, DZ)), jnp.zeros((H, DA)))
    w = masks.joint_weights(jnp.array([1.0, 0, 0, 0]), jnp.zeros(H), DZ, DA)  # state-only residual
    coupled = joint_field(jax.random.PRNGKey(4), N, DZ, H, DA, coupled=True)
    blockdiag = joint_field(jax.random.PRNGKey(4), N, DZ, H, DA, coupled=False)
    _, aux = guidance.guided_velocity(coupled, x, 0.5, y, w)
    assert float(jnp.abs(aux.g.a).max()) > 1e-3  # J_ZA^T e_Z != 0
    _, aux = guidance.guided_velocity(blockdiag, x, 0.5, y, w)
    assert float(jnp.abs(aux.g.a).max()) == 0.0 and float(jnp.abs(aux.g.z).max()) > 1e-3


def test_jit_equals_eager(problem):
    field, x0, committed, latents = problem
    eager = _run(field, x0, committed, latents, masks.Mode.FBFM)
    jitted = jax.jit(lambda x: _run(field, x, committed, latents, masks.Mode.FBFM))(x0)
    chex.assert_trees_all_close(eager.x, jitted.x, rtol=1e-5, atol=1e-5)


def test_vmap_over_modes_and_gains_equals_loop(problem):
    field, x0, committed, latents = problem
    modes = jnp.array([0, 1, 2, 2, 2])
    kps = jnp.array([1.0, 1.0, 1.0, 0.1, 3.0])
    batched = jax.jit(jax.vmap(lambda m, kp: _run(field, x0, committed, latents, m, kp=kp).x))(modes, kps)
    for i in range(5):
        single = _run(field, x0, committed, latents, int(modes[i]), kp=float(kps[i])).x
        chex.assert_trees_all_close(single, jax.tree.map(lambda b, i=i: b[i], batched), rtol=1e-5, atol=1e-5)


def test_changing_traced_values_does_not_recompile(problem):
    field, x0, committed, latents = problem

    @jax.jit
    def run(params, cons, sched):
        return samplers.sample_joint(field, x0, cons, params, sched, world=world.replay_world(),
                                     world_state=(latents, 0), overlap_actions=committed).x

    settings = [
        dict(mode=2, kp=1.0, beta=10.0, delay=8, sched="zeros", clk=clock.lockstep_clock),
        dict(mode=1, kp=0.5, beta=5.0, delay=4, sched="exp", clk=clock.uniform_clock),
        dict(mode=0, kp=3.0, beta=1.0, delay=2, sched="linear", clk=clock.lockstep_clock),
        dict(mode=2, kp=1.0, beta=10.0, delay=6, sched="ones", clk=clock.uniform_clock),
        dict(mode=2, kp=1.0, beta=10.0, delay=6, sched="ones", clk=clock.block_clock),
    ]
    # The inputs are built first: only the sampler's compiles are counted, not eager jnp ops.
    inputs = [(samplers.guidance_params(mode=s["mode"], kp=s["kp"], beta=s["beta"]),
               _constraints(committed, delay=s["delay"], execution=8, schedule=s["sched"]),
               samplers.make_schedule(solvers.flow_times(K), s["clk"](K, s["delay"]))) for s in settings]
    with count_traces() as traces:
        outs = [run(*args) for args in inputs]
        jax.block_until_ready(outs)
    assert traces["n"] == 1
    assert not tree_equal(outs[0], outs[1]) and not tree_equal(outs[3], outs[4])  # the clock is data too


def test_reuse_with_every_step_native_matches_plain(problem):
    field, x0, committed, latents = problem
    plain = _run(field, x0, committed, latents, masks.Mode.FBFM)
    reused = _run(field, x0, committed, latents, masks.Mode.FBFM, reuse=True, native=jnp.ones(K, bool))
    chex.assert_trees_all_close(plain.x, reused.x, rtol=1e-5, atol=1e-6)


def test_reuse_recomputes_residual_from_current_sample(problem):
    """At skipped steps only v and J are reused; endpoint, residual, VJP and lam are fresh."""
    field, x0, committed, latents = problem
    native = solvers.native_schedule(K, 5)
    res = _run(field, x0, committed, latents, masks.Mode.FBFM, reuse=True, native=native,
               solver=solvers.AdamsBashforth2())
    np.testing.assert_array_equal(res.diagnostics.refreshed, native)
    # Reference: a Python loop over the same rule.
    taus = solvers.flow_times(K)
    released = clock.lockstep_clock(K, 8)
    ab2 = solvers.AdamsBashforth2()
    x, st, fb = x0, ab2.init(x0), feedback.feedback_init(jnp.zeros(DZ), N, DZ, H)
    done = 0
    w_a = masks.action_weights(8, 8, H)
    for k in range(K):
        while done < int(released[k]):
            fb = feedback.observe(fb, latents[done], OFFSETS)
            done += 1
        if bool(native[k]):
            v, _, pullback = guidance.linearize_endpoint(field, x, taus[k])
        weight = masks.joint_weights(feedback.slot_weights(fb), w_a, DZ, DA)
        vg, _ = guidance.guide_from_linearization(v, pullback, x, taus[k], JointChunk(fb.target, committed), weight)
        x, st = ab2.update(st, x, vg, v, taus[k + 1] - taus[k])
    chex.assert_trees_all_close(x, res.x, rtol=1e-5, atol=1e-5)
    # And skipping evaluations changes the result (the reuse is real).
    plain = _run(field, x0, committed, latents, masks.Mode.FBFM, solver=solvers.AdamsBashforth2())
    assert float(jnp.abs(plain.x.a - res.x.a).max()) > 1e-4


def test_non_finite_guided_update_is_rejected_and_counted(problem):
    field, x0, committed, latents = problem
    bad = committed.at[0, 0].set(jnp.nan)  # an active committed action is NaN
    res = _run(field, x0, bad, latents, masks.Mode.RTC)
    assert bool(res.diagnostics.rejected.all())
    assert bool(jnp.all(jnp.isfinite(res.x.a)))
    chex.assert_trees_all_equal(res.x, samplers.sample_unguided(field, x0, solvers.flow_times(K)))


def _stagewise_fields():
    fz = mlp_field(jax.random.PRNGKey(7), N * DZ)
    fa = mlp_field(jax.random.PRNGKey(8), H * DA, cond_dim=N * DZ)
    state_field = lambda z, tau: fz(z.ravel(), tau).reshape(z.shape)  # noqa: E731
    action_field = lambda a, tau, ctx: fa(a.ravel(), tau, ctx.ravel()).reshape(a.shape)  # noqa: E731
    return state_field, action_field


def test_stagewise_feedback_after_state_flow_refreshes_only_the_action_context(problem):
    _, x0, committed, latents = problem
    state_field, action_field = _stagewise_fields()
    kz, ka = 6, 6
    # All 8 transitions arrive during the action flow (released = 0 through the state flow).
    released = jnp.concatenate([jnp.zeros(kz + 1, jnp.int32), jnp.array([1, 2, 4, 6, 8, 8], jnp.int32)])
    rz, ra = samplers.split_clock(released, kz)
    sz = samplers.make_schedule(solvers.flow_times(kz), rz)
    sa = samplers.make_schedule(solvers.flow_times(ka), ra)

    def run(mode):
        return samplers.sample_stagewise(
            state_field, action_field, x0.z, x0.a, _constraints(committed), samplers.guidance_params(mode=mode),
            sz, sa, world=world.replay_world(), world_state=(latents, 0), overlap_actions=committed)

    rtc, fbfm = run(masks.Mode.RTC), run(masks.Mode.FBFM)
    # The state flow was not restarted: identical state endpoints.
    chex.assert_trees_all_equal(rtc.x.z, fbfm.x.z)
    # The refreshed context holds the observations for observed slots, the prediction elsewhere.
    np.testing.assert_array_equal(fbfm.context[:2], jnp.stack([latents[3], latents[7]]))
    np.testing.assert_array_equal(fbfm.context[2:], fbfm.x.z[2:])
    chex.assert_trees_all_equal(rtc.context, rtc.x.z)
    # ... and it changed the actions generated after it arrived.
    assert float(jnp.abs(rtc.x.a[8:] - fbfm.x.a[8:]).max()) > 1e-3
    assert rtc.diagnostics.tau.shape == (kz + ka,)


def test_release_all_false_leaves_the_last_transitions_to_the_caller(problem):
    """`release_all=False` returns after the last evaluation's release; executing the rest with
    `samplers.execute` gives, bitwise, what the sampler gives with `release_all=True`."""
    field, x0, committed, latents = problem
    state_field, action_field = _stagewise_fields()
    delay, kz, ka = 8, 4, 6
    released = clock.uniform_clock(K, delay)  # [0, 0, 1, ..., 7, 8]: the 8th arrives after the last evaluation
    rz, ra = samplers.split_clock(released, kz)
    common = dict(world=world.replay_world(), world_state=(latents, 0), overlap_actions=committed)
    params = samplers.guidance_params(mode=masks.Mode.FBFM)
    runs = {
        "joint": lambda release_all: samplers.sample_joint(
            field, x0, _constraints(committed), params, samplers.make_schedule(solvers.flow_times(K), released),
            release_all=release_all, **common),
        "stagewise": lambda release_all: samplers.sample_stagewise(
            state_field, action_field, x0.z, x0.a, _constraints(committed), params,
            samplers.make_schedule(solvers.flow_times(kz), rz), samplers.make_schedule(solvers.flow_times(ka), ra),
            release_all=release_all, **common),
    }
    for name, run in runs.items():
        full, part = run(True), run(False)
        assert int(full.exec.done) == delay and int(part.exec.done) == int(released[-2]) == delay - 1, name
        assert int(part.exec.feedback.n_stream) == delay - 1 and bool(full.exec.feedback.observed[1]), name
        assert not bool(part.exec.feedback.observed[1]), name  # slot 2 (offset 8) awaits the 8th transition
        rest = world.execute(world.replay_world(), part.exec, committed, OFFSETS, 1, delay)
        chex.assert_trees_all_equal(rest, full.exec, custom_message=name)
        chex.assert_trees_all_equal(part.x, full.x, custom_message=name)
        chex.assert_trees_all_equal(part.diagnostics, full.diagnostics, custom_message=name)


def test_stagewise_state_flow_is_guided_by_feedback(problem):
    _, x0, committed, latents = problem
    state_field, action_field = _stagewise_fields()
    rz, ra = samplers.split_clock(clock.lockstep_clock(2 * K, 8), K)
    sz, sa = samplers.make_schedule(solvers.flow_times(K), rz), samplers.make_schedule(solvers.flow_times(K), ra)
    res = {m: samplers.sample_stagewise(
        state_field, action_field, x0.z, x0.a, _constraints(committed), samplers.guidance_params(mode=m),
        sz, sa, world=world.replay_world(), world_state=(latents, 0), overlap_actions=committed) for m in masks.Mode}
    none_err = float(jnp.abs(res[masks.Mode.NONE].x.z[0] - latents[3]).max())
    assert float(jnp.abs(res[masks.Mode.FBFM].x.z[0] - latents[3]).max()) < 0.2 * none_err
    chex.assert_trees_all_equal(res[masks.Mode.NONE].x.z, res[masks.Mode.RTC].x.z)
    assert float(jnp.abs(res[masks.Mode.RTC].x.a[:8] - committed[:8]).max()) < 0.05


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(action_target=jnp.zeros((H + 1, DA))), "action_target must have shape"),
        (dict(action_weight=jnp.zeros(H - 1)), "action_weight must have shape"),
        (dict(offsets=jnp.arange(N + 1)), "offsets must have shape"),
        (dict(action_weight=jnp.full(H, 2.0)), r"action_weight must lie in \[0.0, 1.0\]"),
    ],
)
def test_bad_constraints_raise(problem, change, match):
    field, x0, committed, _ = problem
    cons = dataclasses.replace(_constraints(committed), **change)
    with pytest.raises(ValueError, match=match):
        samplers.sample_joint(field, x0, cons, samplers.guidance_params(),
                              samplers.make_schedule(solvers.flow_times(K)))


def test_bad_params_raise():
    with pytest.raises(ValueError, match="beta must be > 0"):
        samplers.guidance_params(beta=0.0)
    with pytest.raises(ValueError, match=r"confidence must lie in \[0.0, 1.0\]"):
        samplers.guidance_params(confidence=jnp.array([1.0, -0.1]))
    with pytest.raises(ValueError, match="released must have shape"):
        samplers.make_schedule(solvers.flow_times(4), jnp.zeros(3, jnp.int32))


def test_a_state_flow_that_reads_measurements_sees_the_feedback_of_its_mode(problem):
    """`sample_stagewise(measured=True)` hands the state field the snapshot's target and slot weights
    (`measured_slots`): under NONE and RTC the weights are 0, so a field that adds c W (Y - z) answers bitwise
    as the field without it; under FBFM with every transition released before the first evaluation, it equals
    the plain sampler run on that field with the final feedback's Y and W fixed in."""
    _, x0, committed, latents = problem
    base, action_field = _stagewise_fields()
    c = 0.7

    def with_measured(z, tau, measured):
        y, w = measured
        return base(z, tau) + c * w[:, None] * (y - z)

    kz = ka = 4
    common = dict(world=world.replay_world(), world_state=(latents, 0), overlap_actions=committed)

    def run(field, mode, measured, clock_total):
        rz, ra = samplers.split_clock(clock_total, kz)
        sz, sa = samplers.make_schedule(solvers.flow_times(kz), rz), samplers.make_schedule(solvers.flow_times(ka), ra)
        return samplers.sample_stagewise(field, action_field, x0.z, x0.a, _constraints(committed),
                                         samplers.guidance_params(mode=mode), sz, sa, measured=measured, **common)

    lockstep, instant = clock.lockstep_clock(kz + ka, 8), jnp.full((kz + ka + 1,), 8, jnp.int32)
    for clock_total in (lockstep, instant):
        for mode in (masks.Mode.NONE, masks.Mode.RTC):
            chex.assert_trees_all_equal(run(with_measured, mode, True, clock_total).x,
                                        run(base, mode, False, clock_total).x)
    # The instant clock releases all 8 transitions before the first evaluation: Y and W are fixed.
    fbfm = run(with_measured, masks.Mode.FBFM, True, instant)
    y, w = samplers.measured_slots(fbfm.exec.feedback, 1.0, 1.0)
    np.testing.assert_array_equal(w, jnp.array([1.0, 1.0, 0.0, 0.0]))
    fixed = run(lambda z, tau: with_measured(z, tau, (y, w)), masks.Mode.FBFM, False, instant)
    np.testing.assert_allclose(fbfm.x.z, fixed.x.z, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fbfm.x.a, fixed.x.a, rtol=0, atol=1e-6)
    assert float(jnp.abs(fbfm.x.z - run(base, masks.Mode.FBFM, False, instant).x.z).max()) > 1e-3


def test_refresh_zero_runs_the_action_flow_on_the_state_flows_own_endpoint(problem):
    """guidance_params(refresh=0) (the ablation fbfm_own_context): the same guided state flow, bitwise; the action
    context is that flow's endpoint, unrefreshed, so the chunk equals the plain sampler's action flow on the fixed
    context Z_hat; and refresh outside [0, 1] is refused by name."""
    _, x0, committed, latents = problem
    state_field, action_field = _stagewise_fields()
    rz, ra = samplers.split_clock(clock.lockstep_clock(2 * K, 8), K)
    sz, sa = samplers.make_schedule(solvers.flow_times(K), rz), samplers.make_schedule(solvers.flow_times(K), ra)

    def run(refresh, afield=action_field):
        return samplers.sample_stagewise(
            state_field, afield, x0.z, x0.a, _constraints(committed),
            samplers.guidance_params(mode=masks.Mode.FBFM, refresh=refresh), sz, sa, world=world.replay_world(),
            world_state=(latents, 0), overlap_actions=committed)

    paper, own = run(1.0), run(0.0)
    chex.assert_trees_all_equal(own.x.z, paper.x.z)
    np.testing.assert_array_equal(own.context, own.x.z)
    np.testing.assert_array_equal(paper.context[:2], jnp.stack([latents[3], latents[7]]))
    fixed = run(0.0, lambda a, tau, ctx: action_field(a, tau, jax.lax.stop_gradient(own.x.z)))
    np.testing.assert_allclose(own.x.a, fixed.x.a, rtol=0, atol=1e-6)
    assert float(jnp.abs(own.x.a - paper.x.a).max()) > 1e-3
    with pytest.raises(ValueError, match="refresh"):
        samplers.guidance_params(refresh=1.5)


def test_a_joint_flow_that_reads_measurements_sees_the_feedback_of_its_mode(problem):
    """`sample_joint(measured=True)`, as the stage-wise state flow: under NONE and RTC the field is handed weight 0,
    so a field that adds c W (Y - z) to the states and its mean to the actions answers bitwise as the field without
    it; under FBFM with every transition released before the first evaluation, it equals the plain sampler on that
    field with the final feedback's Y and W fixed in, and the actions differ from the field's without it."""
    base, x0, committed, latents = problem
    c = 0.7

    def with_measured(x, tau, measured):
        y, w = measured
        v, r = base(x, tau), c * w[:, None] * (y - x.z)
        return JointChunk(v.z + r, v.a + jnp.mean(r))

    def run(field, mode, measured, released):
        sched = samplers.make_schedule(solvers.flow_times(K), released)
        return samplers.sample_joint(field, x0, _constraints(committed), samplers.guidance_params(mode=mode), sched,
                                     world=world.replay_world(), world_state=(latents, 0), overlap_actions=committed,
                                     measured=measured)

    lockstep, instant = clock.lockstep_clock(K, 8), jnp.full((K + 1,), 8, jnp.int32)
    for released in (lockstep, instant):
        for mode in (masks.Mode.NONE, masks.Mode.RTC):
            chex.assert_trees_all_equal(run(with_measured, mode, True, released).x, run(base, mode, False, released).x)
    fbfm = run(with_measured, masks.Mode.FBFM, True, instant)
    y, w = samplers.measured_slots(fbfm.exec.feedback, 1.0, 1.0)
    np.testing.assert_array_equal(w, jnp.array([1.0, 1.0, 0.0, 0.0]))
    fixed = run(lambda x, tau: with_measured(x, tau, (y, w)), masks.Mode.FBFM, False, instant)
    chex.assert_trees_all_close(fbfm.x, fixed.x, rtol=0, atol=1e-6)
    assert float(jnp.abs(fbfm.x.a - run(base, masks.Mode.FBFM, False, instant).x.a).max()) > 1e-3
