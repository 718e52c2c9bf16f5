"""Tests of the guided field and the guidance weight (eq. fbfm-guided-field, App. B)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fbfm_jax import guidance
from fbfm_jax.masks import JointChunk
from tests.helpers import flat, joint_field, mlp_field


@pytest.fixture(scope="module")
def field():
    return mlp_field(jax.random.PRNGKey(0), 12)


def _problem(seed=1, dim=12):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    x = jax.random.normal(k1, (dim,))
    y = jax.random.normal(k2, (dim,))
    w = (jax.random.uniform(k3, (dim,)) > 0.5).astype(jnp.float32)
    return x, y, w


def test_guidance_weight_matches_formula_and_clip():
    beta = 10.0
    for tau in [0.05, 0.1, 0.3, 0.5, 0.7, 0.9, 0.97]:
        r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
        expected = min(beta, (1 - tau) / (tau * r2))
        np.testing.assert_allclose(guidance.guidance_weight(tau, beta), expected, rtol=1e-6)
    taus = jnp.linspace(0.0, 1.0, 1001)
    lam = guidance.guidance_weight(taus, beta)
    assert bool(jnp.all(jnp.isfinite(lam)))
    assert float(lam.max()) <= beta
    assert float(guidance.guidance_weight(0.0, beta)) == beta
    assert float(guidance.guidance_weight(1.0, 3.0)) == 3.0
    # Away from the clip the weight is at least 2 (its minimum, at tau = 1/2).
    np.testing.assert_allclose(guidance.guidance_weight(0.5, 100.0), 2.0, rtol=1e-6)
    np.testing.assert_array_equal(guidance.constant_weight(taus, 2.5), jnp.full_like(taus, 2.5))
    # Gradients stay finite at the endpoints (no NaN from the masked branch).
    g = jax.grad(lambda t: guidance.guidance_weight(t, 10.0))(0.0)
    assert bool(jnp.isfinite(g))


def test_zero_weight_is_bitwise_unguided(field):
    x, y, _ = _problem()
    for tau in [0.0, 0.3, 0.9]:
        v_guided, aux = guidance.guided_velocity(field, x, tau, y, jnp.zeros_like(x))
        chex.assert_trees_all_equal(v_guided, field(x, tau))
        assert float(jnp.abs(aux.g).max()) == 0.0
        jitted = jax.jit(lambda x_, t_: guidance.guided_velocity(field, x_, t_, y, 0.0)[0])
        chex.assert_trees_all_equal(jitted(x, tau), jax.jit(field)(x, tau))


def test_correction_equals_jacrev(field):
    x, y, w = _problem()
    tau, p = 0.35, 0.7
    _, aux = guidance.guided_velocity(field, x, tau, y, w, precond=p)
    jac = jax.jacrev(lambda x_: x_ + (1 - tau) * field(x_, tau))(x)
    e = p * w * (y - (x + (1 - tau) * field(x, tau)))
    np.testing.assert_allclose(aux.e, e, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(aux.g, jac.T @ e, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(aux.x1_hat, x + (1 - tau) * field(x, tau), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(aux.lam, guidance.guidance_weight(tau, 10.0), rtol=1e-6)


def test_guided_field_is_the_equation_by_jacrev(field):
    """eq. fbfm-guided-field end to end: v + lam J^T P W (Y - x1_hat), every term computed here, none read from
    aux; the sign is that of a step toward Y (the endpoint moves toward the target along the correction)."""
    x, y, w = _problem(seed=3)
    p, beta = 0.7, 10.0

    def endpoint(x_, tau):
        return x_ + (1 - tau) * field(x_, tau)

    def residual_after_step(v, tau, h=1e-3):
        return float(jnp.sum(w * (y - endpoint(x + h * v, tau)) ** 2))

    for tau in [0.2, 0.35, 0.8]:
        v_guided, _ = guidance.guided_velocity(field, x, tau, y, w, precond=p, beta=beta)
        r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
        lam = min(beta, (1 - tau) / (tau * r2))
        jac = jax.jacrev(endpoint)(x, tau)
        expected = field(x, tau) + lam * jac.T @ (p * w * (y - endpoint(x, tau)))
        # float32 VJP against a float32 jacrev-then-matmul: the same products summed in another order; the
        # tolerance of test_correction_equals_jacrev (|lam g| ~ 10 here, so ~1e-6 relative rounding suffices).
        np.testing.assert_allclose(v_guided, expected, rtol=1e-4, atol=1e-5)
        # To first order a step h v changes |W (Y - x1_hat)|^2 by -2 h (W (Y - x1_hat))^T J v; the correction adds
        # -2 h lam / p |J^T e|^2 <= 0 to it, so a small step along the guided field ends nearer Y than the native.
        assert residual_after_step(v_guided, tau) < residual_after_step(field(x, tau), tau)


def test_correction_equals_jacrev_on_joint_pytree():
    n, dz, h, da = 3, 2, 8, 2
    field = joint_field(jax.random.PRNGKey(4), n, dz, h, da)
    x = JointChunk(jax.random.normal(jax.random.PRNGKey(5), (n, dz)), jax.random.normal(jax.random.PRNGKey(6), (h, da)))
    y = JointChunk(jnp.ones((n, dz)), -jnp.ones((h, da)))
    w = JointChunk(jnp.array([1.0, 0.5, 0.0])[:, None], (jnp.arange(h) < 4).astype(jnp.float32)[:, None])
    p = JointChunk(jnp.float32(0.2), jnp.float32(1.0))
    tau = 0.6
    _, aux = guidance.guided_velocity(field, x, tau, y, w, precond=p)

    def endpoint(f):
        xx = JointChunk(f[: n * dz].reshape(n, dz), f[n * dz :].reshape(h, da))
        return f + (1 - tau) * flat(field(xx, tau))

    jac = jax.jacrev(endpoint)(flat(x))
    np.testing.assert_allclose(flat(aux.g), jac.T @ flat(aux.e), rtol=1e-4, atol=1e-5)


def test_sigma_convention_gives_same_field(field):
    x, y, w = _problem(seed=7)

    def field_sigma(x_, sigma):
        return -field(x_, 1.0 - sigma)

    for tau in [0.1, 0.5, 0.8]:
        v, aux = guidance.guided_velocity(field, x, tau, y, w, precond=0.3)
        vt, aux_s = guidance.guided_velocity_sigma(field_sigma, x, 1.0 - tau, y, w, precond=0.3)
        np.testing.assert_allclose(vt, -v, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(aux_s.x1_hat, aux.x1_hat, rtol=1e-5, atol=1e-6)


def test_nan_in_unobserved_target_is_ignored(field):
    x, y, w = _problem(seed=2)
    y_nan = jnp.where(w > 0, y, jnp.nan)
    v1, _ = guidance.guided_velocity(field, x, 0.4, y, w)
    v2, _ = guidance.guided_velocity(field, x, 0.4, y_nan, w)
    chex.assert_trees_all_equal(v1, v2)


def test_nan_in_observed_target_is_visible(field):
    x, y, w = _problem(seed=2)
    y_bad = y.at[int(jnp.argmax(w))].set(jnp.nan)
    v, _ = guidance.guided_velocity(field, x, 0.4, y_bad, w)
    # Reported, not hidden: the sampler's safeguard rejects such an update (test_samplers).
    assert not bool(jnp.all(jnp.isfinite(v)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(beta=0.0), "beta must be > 0"),
        (dict(beta=-1.0), "beta must be > 0"),
        (dict(weight=jnp.full((12,), 1.5)), r"weight must lie in \[0.0, 1.0\]"),
        (dict(weight=jnp.ones((5,))), "weight.*does not broadcast"),
        (dict(target=jnp.ones((6,))), "target must have shape"),
    ],
)
def test_bad_input_raises(field, kwargs, match):
    x, y, w = _problem()
    args = dict(target=y, weight=w, beta=10.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        guidance.guided_velocity(field, x, 0.5, args["target"], args["weight"], beta=args["beta"])


def test_a_velocity_that_only_broadcasts_against_x_is_refused():
    x, y, w = _problem()
    # [1] broadcasts against x [12]: without the check the endpoint x + (1 - tau) v would be silently wrong.
    with pytest.raises(AssertionError, match="velocity shaped like x"):
        guidance.guided_velocity(lambda x_, tau: jnp.sum(x_, keepdims=True), x, 0.5, y, w)


def test_the_core_library_imports_neither_flax_nor_mujoco():
    # fbfm_jax's algorithm (everything outside fbfm_jax.apps, which wires in models and sim) is pure JAX:
    # a fresh interpreter that imports every core module has loaded no flax, optax or mujoco.
    import pathlib
    import subprocess
    import sys

    core = sorted(p.stem for p in (pathlib.Path(guidance.__file__).parent).glob("*.py") if p.stem != "__init__")
    assert {"guidance", "samplers", "rollout", "masks", "solvers"} <= set(core)
    code = ("import sys, importlib\n"
            f"for m in {core!r}: importlib.import_module('fbfm_jax.' + m)\n"
            "print(sorted(m for m in ('flax', 'optax', 'mujoco') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout + out.stderr


# The lambda schedule of App. B over its whole domain (hypothesis), against a float64 NumPy reference.
def _lam_reference(tau: float, beta: float) -> float:
    if tau in (0.0, 1.0):
        return beta  # the unclipped weight diverges at both ends
    r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
    return min(beta, (1 - tau) / (tau * r2))


@given(st.floats(0.0, 1.0), st.floats(1e-3, 1e3))
def test_guidance_weight_bounds(tau, beta):
    lam = float(guidance.guidance_weight(np.float32(tau), np.float32(beta)))
    beta32 = float(np.float32(beta))
    assert 0.0 < lam <= beta32
    # The unclipped weight (tau^2 + (1 - tau)^2) / (tau (1 - tau)) is at least 2 (at tau = 1/2): lam >= min(beta, 2).
    assert lam >= min(beta32, 2.0) * (1 - 1e-6)
    np.testing.assert_allclose(lam, _lam_reference(float(np.float32(tau)), beta32), rtol=1e-5)
    # Symmetric in tau <-> 1 - tau (r2 and the prefactor swap roles).
    np.testing.assert_allclose(float(guidance.guidance_weight(np.float32(1 - tau), np.float32(beta))), lam, rtol=1e-5)


class GuidedFieldVariantsTest(chex.TestCase):
    """The guided field and its weight give the same values traced and eager (chex variants)."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_guidance_weight(self):
        taus = jnp.linspace(0.0, 1.0, 11)
        lam = self.variant(guidance.guidance_weight)(taus, 4.0)
        chex.assert_shape(lam, (11,))
        np.testing.assert_allclose(lam, [_lam_reference(float(t), 4.0) for t in np.asarray(taus)], rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_guided_velocity_is_the_equation(self):
        field = mlp_field(jax.random.PRNGKey(0), 12)
        x, y, w = _problem(seed=5)
        tau, p = 0.35, 0.7
        v, aux = self.variant(lambda x_, t_: guidance.guided_velocity(field, x_, t_, y, w, precond=p))(x, tau)
        endpoint = lambda x_: x_ + (1 - tau) * field(x_, tau)  # noqa: E731
        lam = _lam_reference(tau, 10.0)
        expected = field(x, tau) + lam * jax.jacrev(endpoint)(x).T @ (p * w * (y - endpoint(x)))
        chex.assert_trees_all_close(v, expected, rtol=1e-4, atol=1e-5)
        chex.assert_trees_all_close(aux.x1_hat, endpoint(x), rtol=1e-6, atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_guided_velocity_on_a_joint_chunk(self):
        n, dz, h, da = 3, 2, 8, 2
        field = joint_field(jax.random.PRNGKey(4), n, dz, h, da)
        x = JointChunk(jnp.full((n, dz), 0.3), jnp.linspace(-1.0, 1.0, h * da).reshape(h, da))
        y = JointChunk(jnp.ones((n, dz)), -jnp.ones((h, da)))
        w = JointChunk(jnp.array([1.0, 0.5, 0.0])[:, None], (jnp.arange(h) < 4).astype(jnp.float32)[:, None])
        v, aux = self.variant(lambda x_: guidance.guided_velocity(field, x_, 0.6, y, w))(x)
        chex.assert_trees_all_equal_shapes(v, x)
        # the weight-zero coordinates carry no residual, exactly
        np.testing.assert_array_equal(aux.e.z[2], 0.0)
        np.testing.assert_array_equal(aux.e.a[4:], 0.0)
