"""Tests of the safeguards of the guided field: trust region, endpoint clip, selection as data."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import clock, feedback, guidance, masks, samplers, solvers, world
from fbfm_jax import safeguard as sg
from fbfm_jax.masks import JointChunk
from tests.helpers import count_traces, joint_field, mlp_field, tree_equal

N, DZ, H, DA, K = 3, 2, 4, 2, 10
NZ, NA = N * DZ, H * DA


def _linear_problem(seed=0, kp=50.0):
    """A linear joint field v = M x + b, its sample, target, mask and preconditioner (float64 copies)."""
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(NZ + NA, NZ + NA)) / np.sqrt(NZ + NA)
    m[:NZ, NZ:] = m[NZ:, :NZ] = 0.0  # no cross-modal blocks: each block's correction is its own residual's
    b = rng.normal(size=NZ + NA)
    m32, b32 = jnp.asarray(m, jnp.float32), jnp.asarray(b, jnp.float32)

    def field(x: JointChunk, tau):
        v = m32 @ jnp.concatenate([x.z.ravel(), x.a.ravel()]) + b32
        return JointChunk(v[:NZ].reshape(N, DZ), v[NZ:].reshape(H, DA))

    flat = rng.normal(size=NZ + NA).astype(np.float32)
    # The state target far from the endpoint at tau = 0.4, the action target near it.
    x1 = flat + 0.6 * (m @ flat + b)
    y = np.concatenate([rng.normal(size=NZ), x1[NZ:] + 0.05 * rng.normal(size=NA)]).astype(np.float32)
    w = np.concatenate([np.repeat([1.0, 1.0, 0.0], DZ), np.repeat([1.0, 1.0, 0.0, 0.0], DA)])
    p = np.concatenate([np.full(NZ, kp), np.full(NA, 1.0)])
    split = lambda f: JointChunk(jnp.asarray(f[:NZ].reshape(N, DZ), jnp.float32),  # noqa: E731
                                 jnp.asarray(f[NZ:].reshape(H, DA), jnp.float32))
    weight = JointChunk(jnp.asarray([1.0, 1.0, 0.0])[:, None], jnp.asarray([1.0, 1.0, 0.0, 0.0])[:, None])
    precond = JointChunk(jnp.float32(kp), jnp.float32(1.0))
    return field, (m, b, flat.astype(np.float64), y.astype(np.float64), w, p), split(flat), split(y), weight, precond


def _by_hand(m, b, x, y, w, p, tau, beta=10.0):
    """Native velocity and correction lam J^T P W (Y - x1_hat) of the linear field, in float64."""
    v = m @ x + b
    x1 = x + (1 - tau) * v
    jac = np.eye(len(x)) + (1 - tau) * m
    lam = min(beta, (tau**2 + (1 - tau) ** 2) / (tau * (1 - tau)))
    return v, lam * jac.T @ (p * w * (y - x1))


def test_trust_region_bound_holds_exactly_per_block_on_a_linear_field():
    field, (m, b, x, y, w, p), xj, yj, weight, precond = _linear_problem()
    tau, rho = 0.4, 0.5
    v, c = _by_hand(m, b, x, y, w, p, tau)
    blocks = (slice(0, NZ), slice(NZ, NZ + NA))
    scale = [min(1.0, rho * np.linalg.norm(v[s]) / np.linalg.norm(c[s])) for s in blocks]
    assert scale[0] < 0.1 and scale[1] == 1.0  # the state block (kp = 50) binds, the action block does not
    expected = v + np.concatenate([scale[0] * c[blocks[0]], scale[1] * c[blocks[1]]])
    params = sg.safeguard_params("trust_region", rho=rho)
    v_guided, aux = guidance.guided_velocity(field, xj, tau, yj, weight, precond=precond, safeguard=params)
    got = np.concatenate([np.ravel(v_guided.z), np.ravel(v_guided.a)]).astype(np.float64)
    # float32 against float64 of the same closed form: |v| ~ 2, |c| ~ 100 before scaling.
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    applied = got - (m @ x + b)
    np.testing.assert_allclose(np.linalg.norm(applied[blocks[0]]), rho * np.linalg.norm(v[blocks[0]]), rtol=1e-5)
    # The block within its region keeps the unguarded guided velocity bitwise.
    plain, _ = guidance.guided_velocity(field, xj, tau, yj, weight, precond=precond)
    np.testing.assert_array_equal(v_guided.a, plain.a)
    assert bool(aux.guarded)
    # The library's own bound, in its own arithmetic: |c_b| <= rho |v_b| to float32 rounding.
    c_tr, scaled = sg.trust_region(jax.tree.map(lambda vg, vn: vg - vn, plain, aux.v), aux.v, rho)
    for cb, vb in zip(jax.tree.leaves(c_tr), jax.tree.leaves(aux.v), strict=True):
        assert float(jnp.linalg.norm(cb)) <= rho * float(jnp.linalg.norm(vb)) * (1 + 1e-6)
    assert bool(scaled)


def test_clip_keeps_in_range_tokens_and_bounds_out_of_range_ones_exactly():
    field, _, xj, yj, weight, precond = _linear_problem(seed=1, kp=20.0)
    tau = 0.3
    plain, aux = guidance.guided_velocity(field, xj, tau, yj, weight, precond=precond)
    endpoint = jax.tree.map(lambda xi, vi: xi + (1 - tau) * vi, xj, plain)
    native = jax.tree.map(lambda xi, vi: xi + (1 - tau) * vi, xj, aux.v)
    norms = {k: np.linalg.norm(np.asarray(getattr(endpoint, k)), axis=-1) for k in ("z", "a")}
    native_max = max(np.linalg.norm(np.asarray(getattr(native, k)), axis=-1).max() for k in ("z", "a"))
    # Above every native token, below the largest guided one: some tokens in range, some out.
    bound = max(native_max * 1.01, 0.5 * max(n.max() for n in norms.values()))
    assert any((n > bound).any() for n in norms.values()) and any((n < bound).any() for n in norms.values())
    clipped, aux_c = guidance.guided_velocity(field, xj, tau, yj, weight, precond=precond,
                                              safeguard=sg.safeguard_params("clip", clip=bound))
    assert bool(aux_c.guarded)
    for k in ("z", "a"):
        vg, vc, xk = (np.asarray(getattr(t, k)) for t in (plain, clipped, xj))
        inside = norms[k] <= bound
        np.testing.assert_array_equal(vc[inside], vg[inside])  # in range: bitwise unchanged
        x1c = xk + (1 - tau) * vc
        np.testing.assert_allclose(np.linalg.norm(x1c[~inside], axis=-1), bound, rtol=1e-5)  # on the bound
        # ... along the guided endpoint's direction (a radial clip).
        x1g = xk + (1 - tau) * vg
        cos = np.sum(x1c[~inside] * x1g[~inside], -1) / (np.linalg.norm(x1c[~inside], axis=-1) * norms[k][~inside])
        np.testing.assert_allclose(cos, 1.0, rtol=1e-5)
    # A bound above every token changes nothing, bitwise.
    wide, aux_w = guidance.guided_velocity(field, xj, tau, yj, weight, precond=precond,
                                           safeguard=sg.safeguard_params("clip", clip=1e6))
    chex.assert_trees_all_equal(wide, plain)
    assert not bool(aux_w.guarded)


def test_safeguards_leave_the_native_field_alone():
    """Zero weight: whatever the bounds, the field is the native velocity, bitwise (the clip's radius
    is never below the native endpoint's token norm, the trust region scales only the correction)."""
    field, _, xj, yj, weight, precond = _linear_problem(seed=2)
    zero = jax.tree.map(jnp.zeros_like, weight)
    for name in sg.SAFEGUARDS:
        params = sg.safeguard_params(name, rho=1e-3, clip=1e-3)
        v, aux = guidance.guided_velocity(field, xj, 0.5, yj, zero, precond=precond, safeguard=params)
        chex.assert_trees_all_equal(v, field(xj, 0.5))
        assert not bool(aux.guarded), name


def _problem():
    field = joint_field(jax.random.PRNGKey(0), 4, 3, 16, 2)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(1), 4)
    x0 = JointChunk(jax.random.normal(k1, (4, 3)), jax.random.normal(k2, (16, 2)))
    committed, latents = jax.random.normal(k3, (16, 2)), jax.random.normal(k4, (16, 3))
    cons = samplers.Constraints(committed, masks.action_weights(8, 8, 16),
                                feedback.feedback_init(jnp.zeros(3), 4, 3, 16), clock.slot_offsets(4, 4))
    sched = samplers.make_schedule(solvers.flow_times(K), clock.lockstep_clock(K, 8))

    def run(params, cons=cons):
        return samplers.sample_joint(field, x0, cons, params, sched, world=world.replay_world(),
                                     world_state=(latents, 0), overlap_actions=committed)

    return field, x0, committed, run


@pytest.fixture(scope="module")
def sampler():
    field, x0, committed, run = _problem()
    return field, x0, committed, run, jax.jit(run)


def test_large_gain_is_bounded_by_each_safeguard_and_diverges_without(sampler):
    _, _, _, _, run = sampler
    bound = 3.0
    token = lambda x: max(float(jnp.linalg.norm(x.z, axis=-1).max()), float(jnp.linalg.norm(x.a, axis=-1).max()))  # noqa: E731
    for kp in (100.0, 1000.0):
        free = run(samplers.guidance_params(kp=kp))
        assert token(free.x) > 100 * bound  # the cliff: predicted states run away
        clipped = run(samplers.guidance_params(kp=kp, safeguard="clip", clip=bound))
        # Euler's last step lands on the last evaluation's (clipped) guided endpoint.
        assert token(clipped.x) <= bound * (1 + 1e-6)
        trusted = run(samplers.guidance_params(kp=kp, safeguard="trust_region", rho=1.0))
        assert token(trusted.x) < 2 * bound
        for res in (clipped, trusted):
            assert bool(res.diagnostics.guarded.any()) and not bool(res.diagnostics.rejected.any())


def test_non_finite_updates_are_still_rejected_and_counted():
    field, x0, committed, run = _problem()
    bad = samplers.Constraints(committed.at[0, 0].set(jnp.nan), masks.action_weights(8, 8, 16),
                               feedback.feedback_init(jnp.zeros(3), 4, 3, 16), clock.slot_offsets(4, 4))
    native = samplers.sample_unguided(field, x0, solvers.flow_times(K))
    for name in sg.SAFEGUARDS:
        res = jax.jit(lambda p: run(p, bad))(samplers.guidance_params(mode=masks.Mode.RTC, safeguard=name, clip=3.0))
        assert bool(res.diagnostics.rejected.all()) and not bool(res.diagnostics.guarded.any()), name
        chex.assert_trees_all_equal(res.x, native)


def test_selection_and_bounds_are_data_no_recompile_and_vmap(sampler):
    _, _, _, _, run = sampler
    rows = [dict(safeguard="none", rho=1.0, clip=3.0), dict(safeguard="trust_region", rho=0.3, clip=3.0),
            dict(safeguard="trust_region", rho=0.6, clip=3.0), dict(safeguard="clip", rho=1.0, clip=2.0),
            dict(safeguard="trust_region+clip", rho=0.6, clip=2.0)]
    inputs = [samplers.guidance_params(kp=3.0, **r) for r in rows]
    first = jax.block_until_ready(run(inputs[0]))
    with count_traces() as traces:
        outs = [first] + [run(p) for p in inputs[1:]]
        jax.block_until_ready(outs)
    assert traces["n"] == 0
    assert all(not tree_equal(outs[i].x, outs[j].x) for i in range(5) for j in range(i))
    batched = jax.jit(jax.vmap(lambda p: run(p).x))(jax.tree.map(lambda *a: jnp.stack(a), *inputs))
    for i, out in enumerate(outs):
        chex.assert_trees_all_close(jax.tree.map(lambda b, i=i: b[i], batched), out.x, rtol=1e-5, atol=1e-5)


def test_safeguard_none_is_exactly_no_safeguard(sampler):
    """Code 0 selects the unguarded field: bitwise under op-by-op execution (the arithmetic is a
    selection); compiled, the two programs agree to float32 rounding (XLA fuses them differently)."""
    _, _, _, run, jitted = sampler
    plain, none = samplers.guidance_params(kp=3.0), samplers.guidance_params(kp=3.0, safeguard="none", clip=0.1)
    with jax.disable_jit():
        chex.assert_trees_all_equal(run(plain).x, run(none).x)
    chex.assert_trees_all_close(jitted(plain).x, jitted(none).x, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(safeguard="box"), "safeguard must be one of"),
        (dict(safeguard=7), r"safeguard code must lie in \[0, 3\]"),
        (dict(safeguard="trust_region", rho=0.0), r"rho must be > 0 \(allowed range \(0, inf\)\)"),
        (dict(safeguard="trust_region", rho=float("nan")), "rho must be > 0"),
        (dict(safeguard="clip", clip=-1.0), r"clip must be > 0 \(allowed range \(0, inf\]"),
        (dict(safeguard="clip"), "clip .* is required with safeguard 'clip'"),
    ],
)
def test_bad_safeguard_values_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        samplers.guidance_params(**kwargs)
    with pytest.raises(ValueError, match=match):
        sg.safeguard_params(**kwargs)


def test_every_sampler_takes_the_safeguards():
    """Stage-wise and state-only samplers: the clip bounds every generated token at a gain that diverges
    unguarded, the trust region keeps them at the native scale (joint: the test above)."""
    fz = mlp_field(jax.random.PRNGKey(7), 4 * 3)
    fa = mlp_field(jax.random.PRNGKey(8), 16 * 2, cond_dim=4 * 3)
    state_field = lambda z, tau: fz(z.ravel(), tau).reshape(z.shape)  # noqa: E731
    action_field = lambda a, tau, ctx: fa(a.ravel(), tau, ctx.ravel()).reshape(a.shape)  # noqa: E731
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(3), 4)
    z0, a0 = jax.random.normal(k1, (4, 3)), jax.random.normal(k2, (16, 2))
    fb = feedback.feedback_init(jnp.zeros(3), 4, 3, 16)
    for i, z in enumerate(5.0 * jax.random.normal(k4, (2, 3))):
        fb = feedback.install(fb, i, z)
    cons = samplers.Constraints(3.0 * jax.random.normal(k3, (16, 2)), masks.action_weights(8, 8, 16), fb,
                                clock.slot_offsets(4, 4))
    sched = samplers.make_schedule(solvers.flow_times(K))
    runs = {
        "stagewise": jax.jit(lambda p: samplers.sample_stagewise(state_field, action_field, z0, a0, cons, p,
                                                                 sched, sched).x),
        "states": jax.jit(lambda p: samplers.sample_states(state_field, z0, fb, clock.slot_offsets(4, 4), p,
                                                           sched).x),
    }
    token = lambda x: max(float(jnp.linalg.norm(t, axis=-1).max()) for t in jax.tree.leaves(x))  # noqa: E731
    for name, run in runs.items():
        assert token(run(samplers.guidance_params(kp=1e3, p_a=1e3))) > 100.0, name
        assert token(run(samplers.guidance_params(kp=1e3, p_a=1e3, safeguard="clip", clip=4.0))) <= 4.0 * (1 + 1e-6)
        assert token(run(samplers.guidance_params(kp=1e3, p_a=1e3, safeguard="trust_region", rho=1.0))) < 10.0
