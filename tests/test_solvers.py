"""Tests of the solvers: convergence orders, native-only history, native schedules."""

import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import samplers, solvers
from tests.helpers import x64


def _error(solver, steps):
    # dx/dtau = cos(tau) x, x(0) = 1: x(1) = exp(sin(1)).
    with x64():
        taus = jnp.linspace(0.0, 1.0, steps + 1, dtype=jnp.float64)
        x = samplers.sample_unguided(lambda x, t: jnp.cos(t) * x, jnp.ones((), jnp.float64), taus, solver=solver)
        return abs(float(x) - np.exp(np.sin(1.0)))


@pytest.mark.parametrize("solver, order", [(solvers.Euler(), 1), (solvers.AdamsBashforth2(), 2)])
def test_convergence_order(solver, order):
    errs = [_error(solver, n) for n in (128, 256, 512)]
    slopes = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    np.testing.assert_allclose(slopes, order, atol=0.15)


def test_ab2_history_holds_native_velocity_only():
    ab2 = solvers.AdamsBashforth2()
    st = ab2.init(jnp.zeros(3))
    x1, st = ab2.update(st, jnp.zeros(3), v_used=jnp.full(3, 5.0), v_native=jnp.ones(3), h=0.1)
    np.testing.assert_allclose(x1, 0.5)  # Euler on the guided velocity at the first step
    np.testing.assert_array_equal(st.v_prev, jnp.ones(3))  # but only the native one is remembered
    x2, _ = ab2.update(st, x1, v_used=jnp.full(3, 5.0), v_native=jnp.ones(3), h=0.1)
    np.testing.assert_allclose(x2, x1 + 0.1 * (1.5 * 5.0 - 0.5 * 1.0))


def test_native_schedule():
    np.testing.assert_array_equal(solvers.native_schedule(16, 8), np.arange(16) % 2 == 0)
    np.testing.assert_array_equal(solvers.native_schedule(4, 4), [True] * 4)
    # 3 of 10: step k evaluates when floor(3 k / 10) starts a new block: k = 0, 4 (12 // 10 = 1), 7 (21 // 10 = 2).
    T, F = True, False
    np.testing.assert_array_equal(solvers.native_schedule(10, 3), [T, F, F, F, T, F, F, T, F, F])
    with pytest.raises(ValueError, match="num_native must lie in"):
        solvers.native_schedule(4, 5)


def test_flow_times():
    np.testing.assert_allclose(solvers.flow_times(4), [0, 0.25, 0.5, 0.75, 1.0])
    # shift 3: u / (3 - 2 u) at u = k / 8, i.e. k / (24 - 2 k): 0, 1/22, 1/10, 1/6, 1/4, 5/14, 1/2, 7/10, 1.
    t = solvers.flow_times(8, shift=3.0)
    assert t.dtype == jnp.float32 and t.shape == (9,)
    np.testing.assert_allclose(t, [k / (24 - 2 * k) for k in range(9)], rtol=1e-6, atol=0)
    # Exact where every operation is (dyadic u): the endpoints and the midpoint 0.5 / 2.
    assert float(t[0]) == 0.0 and float(t[4]) == 0.25 and float(t[8]) == 1.0
    with pytest.raises(ValueError, match="solver must be one of"):
        solvers.make_solver("rk4")
