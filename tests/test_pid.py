"""Tests of the PID law inside the flow: closed forms, the proportional limit, gains as data."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import feedback, guidance, masks, rollout, samplers, solvers
from fbfm_jax import pid as pid_law
from fbfm_jax.masks import JointChunk
from tests.helpers import count_traces, joint_field, mlp_field, tree_equal

N, DZ, H, DA, K = 4, 3, 16, 2, 8


def test_integral_of_a_constant_residual_is_its_sum_over_the_steps():
    """A field whose endpoint x1_hat = c + B x does not depend on tau: at a fixed sample the residual
    is the same at every evaluation, so I_k = e sum_{j <= k} h_j = e tau_{k+1}, D_k = 0 and the field
    is v_k + lam_k B^T e (1 + ki tau_{k+1}), in closed form."""
    d, ki, kd = 5, 0.7, 0.3
    rng = np.random.default_rng(0)
    bm, c, x, y = rng.normal(size=(d, d)) / 2, rng.normal(size=d), rng.normal(size=d), rng.normal(size=d)
    w = np.array([1.0, 1.0, 0.5, 0.0, 1.0])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731

    def field(x_, tau):
        return (f32(c) + x_ @ f32(bm).T - x_) / (1.0 - tau)

    taus = np.asarray(solvers.flow_times(K), np.float64)
    gains, state = pid_law.pid_gains(ki, kd), pid_law.pid_init(f32(x))
    e = w * (y - (c + bm @ x))
    for k in range(K):
        tau, h = taus[k], taus[k + 1] - taus[k]
        v, _, pullback = guidance.linearize_endpoint(field, f32(x), f32(tau))
        v_guided, aux = guidance.guide_from_linearization(v, pullback, f32(x), f32(tau), f32(y), f32(w),
                                                          pid=(gains, state, f32(h)))
        state = aux.pid
        np.testing.assert_allclose(state.integral, e * taus[k + 1], rtol=1e-5, atol=1e-6)
        lam = 10.0 if k == 0 else min(10.0, (tau**2 + (1 - tau) ** 2) / (tau * (1 - tau)))
        expected = (c + bm @ x - x) / (1 - tau) + lam * bm.T @ (e * (1 + ki * taus[k + 1]))
        np.testing.assert_allclose(v_guided, expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(aux.u, e * (1 + ki * taus[k + 1]), rtol=1e-5, atol=1e-6)


def test_derivative_measures_the_flow_not_newly_arrived_feedback():
    x1_prev = jnp.array([1.0, 2.0, -1.0, 0.5])
    y = jnp.array([3.0, 0.0, 1.0, 2.0])
    gains, h, dt = pid_law.pid_gains(0.0, 0.25), 0.125, 0.125
    _, state = pid_law.pid_update(gains, pid_law.pid_init(x1_prev), jnp.zeros(4), jnp.zeros(4), x1_prev, 0.25, h)
    # A slot opens (weight 0 -> 1) while the endpoint stands still: e jumps, D stays 0.
    w = jnp.array([1.0, 1.0, 0.0, 1.0])
    e = guidance.masked_residual(y, x1_prev, w, 2.0)
    de = guidance.masked_residual(state.x1_prev, x1_prev, w, 2.0)
    u, _ = pid_law.pid_update(gains, state, e, de, x1_prev, 0.25 + dt, h)
    chex.assert_trees_all_equal(u, e)
    # The endpoint moves by delta: D = P W (x1_prev - x1) / dt.
    delta = jnp.array([0.5, -0.25, 4.0, 1.0])
    x1 = x1_prev + delta
    e = guidance.masked_residual(y, x1, w, 2.0)
    de = guidance.masked_residual(state.x1_prev, x1, w, 2.0)
    u, _ = pid_law.pid_update(gains, state, e, de, x1, 0.25 + dt, h)
    np.testing.assert_allclose(u, e + 0.25 * 2.0 * w * (-delta) / dt, rtol=1e-6)


@pytest.fixture(scope="module")
def problem():
    field = joint_field(jax.random.PRNGKey(0), N, DZ, H, DA)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(1), 4)
    x0 = JointChunk(jax.random.normal(k1, (N, DZ)), jax.random.normal(k2, (H, DA)))
    fb = feedback.feedback_init(jnp.zeros(DZ), N, DZ, H)
    for i, z in enumerate(jax.random.normal(k4, (2, DZ))):
        fb = feedback.install(fb, i, z)
    cons = samplers.Constraints(jax.random.normal(k3, (H, DA)), masks.action_weights(8, 8, H), fb,
                                jnp.arange(1, N + 1) * 4)
    return field, x0, cons, samplers.make_schedule(solvers.flow_times(K))


def _stagewise_fields():
    fz = mlp_field(jax.random.PRNGKey(7), N * DZ)
    fa = mlp_field(jax.random.PRNGKey(8), H * DA, cond_dim=N * DZ)
    return (lambda z, tau: fz(z.ravel(), tau).reshape(z.shape),
            lambda a, tau, ctx: fa(a.ravel(), tau, ctx.ravel()).reshape(a.shape))


def test_sampler_carries_the_law_as_a_python_loop_of_it_does(problem):
    field, x0, cons, sched = problem
    params = samplers.guidance_params(kp=2.0, ki=0.7, kd=0.05)
    res = jax.jit(lambda p: samplers.sample_joint(field, x0, cons, p, sched))(params)
    weight = masks.joint_weights(feedback.slot_weights(cons.feedback), cons.action_weight, DZ, DA)
    target = JointChunk(cons.feedback.target, cons.action_target)
    x, state, taus = x0, pid_law.pid_init(x0), sched.taus
    for k in range(K):
        v, _, pullback = guidance.linearize_endpoint(field, x, taus[k])
        vg, aux = guidance.guide_from_linearization(v, pullback, x, taus[k], target, weight,
                                                    precond=JointChunk(2.0, 1.0),
                                                    pid=(params.pid, state, taus[k + 1] - taus[k]))
        x, state = jax.tree.map(lambda xi, vi, k=k: xi + (taus[k + 1] - taus[k]) * vi, x, vg), aux.pid
    chex.assert_trees_all_close(res.x, x, rtol=1e-5, atol=1e-5)
    plain = jax.jit(lambda p: samplers.sample_joint(field, x0, cons, p, sched))(samplers.guidance_params(kp=2.0))
    assert float(jnp.abs(plain.x.a - res.x.a).max()) > 1e-3  # the extra terms act


def test_zero_gains_are_exactly_the_proportional_field(problem):
    """ki = kd = 0 selects e_k itself: bitwise the proportional field under op-by-op execution, joint and
    stage-wise; compiled, the two programs (with and without the law) agree to float32 rounding."""
    field, x0, cons, sched = problem
    state_field, action_field = _stagewise_fields()
    runs = {
        "joint": lambda p: samplers.sample_joint(field, x0, cons, p, sched),
        "stagewise": lambda p: samplers.sample_stagewise(state_field, action_field, x0.z, x0.a, cons, p, sched, sched),
    }
    p, zero = samplers.guidance_params(kp=2.0), samplers.guidance_params(kp=2.0, ki=0.0, kd=0.0)
    for name, run in runs.items():
        with jax.disable_jit():
            a, b = run(p), run(zero)
        chex.assert_trees_all_equal(a.x, b.x, custom_message=name)
        chex.assert_trees_all_equal(a.diagnostics, b.diagnostics, custom_message=name)
        chex.assert_trees_all_close(jax.jit(run)(p).x, jax.jit(run)(zero).x, rtol=1e-6, atol=1e-6)
    # One evaluation, eagerly: u is e and the field is the proportional one, bitwise.
    v, aux = guidance.guided_velocity(field, x0, 0.3, JointChunk(cons.feedback.target, cons.action_target), 1.0,
                                      pid=(zero.pid, pid_law.pid_init(x0), 0.1))
    chex.assert_trees_all_equal(aux.u, aux.e)
    chex.assert_trees_all_equal(v, guidance.guided_velocity(
        field, x0, 0.3, JointChunk(cons.feedback.target, cons.action_target), 1.0)[0])


def test_gains_are_data_no_recompile_and_vmap(problem):
    field, x0, cons, sched = problem
    run = jax.jit(lambda p: samplers.sample_joint(field, x0, cons, p, sched).x)
    gains = [(0.0, 0.0), (0.5, 0.0), (0.0, 0.05), (1.0, 0.1)]
    inputs = [samplers.guidance_params(kp=2.0, ki=ki, kd=kd) for ki, kd in gains]
    first = jax.block_until_ready(run(inputs[0]))
    with count_traces() as traces:
        outs = [first] + [run(p) for p in inputs[1:]]
        jax.block_until_ready(outs)
    assert traces["n"] == 0
    assert all(not tree_equal(outs[i], outs[j]) for i in range(4) for j in range(i))
    batched = jax.jit(jax.vmap(run))(jax.tree.map(lambda *a: jnp.stack(a), *inputs))
    for i, out in enumerate(outs):
        chex.assert_trees_all_close(jax.tree.map(lambda b, i=i: b[i], batched), out, rtol=1e-5, atol=1e-5)


def test_rejected_evaluations_leave_the_law_untouched(problem):
    field, x0, cons, sched = problem
    bad = samplers.Constraints(cons.action_target.at[0, 0].set(jnp.nan), cons.action_weight, cons.feedback,
                               cons.offsets)
    res = jax.jit(lambda p: samplers.sample_joint(field, x0, bad, p, sched))(samplers.guidance_params(ki=1.0, kd=0.1))
    assert bool(res.diagnostics.rejected.all())
    chex.assert_trees_all_equal(res.x, samplers.sample_unguided(field, x0, sched.taus))


@pytest.mark.parametrize("name, bad", [("ki", -0.1), ("kd", -1.0), ("ki", float("inf")), ("kd", float("nan"))])
def test_bad_gains_raise(name, bad):
    match = rf"{name} must be finite and >= 0 \(allowed range \[0, inf\)\)"
    for make in (lambda: samplers.guidance_params(**{name: bad}), lambda: pid_law.pid_gains(**{name: bad}),
                 lambda: rollout.rollout_params(16, **{name: bad})):
        with pytest.raises(ValueError, match=match):
            make()
