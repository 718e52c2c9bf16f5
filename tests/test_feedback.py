"""Tests of the versioned feedback state and the rolling causal target (App. C)."""

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import clock, feedback


def _fresh(d=2, n_slots=4, horizon=16, window=1):
    return feedback.feedback_init(jnp.arange(d, dtype=jnp.float32) + 100.0, n_slots, window * d, horizon)


def test_install_bumps_version_and_rejects_bad_installs():
    st = _fresh()
    st = feedback.install(st, 1, jnp.array([1.0, 2.0]))
    assert int(st.version) == 1 and int(st.rejected) == 0
    np.testing.assert_array_equal(st.observed, [False, True, False, False])
    np.testing.assert_array_equal(st.target[1], [1.0, 2.0])
    # Duplicate: rejected and counted; the first value stays.
    st = feedback.install(st, 1, jnp.array([9.0, 9.0]))
    assert int(st.version) == 1 and int(st.rejected) == 1
    np.testing.assert_array_equal(st.target[1], [1.0, 2.0])
    # Out of range on either side.
    st = feedback.install(st, 4, jnp.array([1.0, 1.0]))
    st = feedback.install(st, -1, jnp.array([1.0, 1.0]))
    assert int(st.rejected) == 3 and int(st.version) == 1
    # Non-finite values never enter a target.
    st = feedback.install(st, 2, jnp.array([jnp.nan, 0.0]))
    assert int(st.rejected) == 4 and not bool(st.observed[2])
    assert bool(jnp.all(jnp.isfinite(st.target)))


def test_install_under_jit():
    f = jax.jit(feedback.install)
    st = f(_fresh(), 0, jnp.ones(2))
    st = f(st, 0, jnp.ones(2))
    assert int(st.version) == 1 and int(st.rejected) == 1


def test_observe_installs_slots_at_their_stride_only():
    offsets = clock.slot_offsets(4, 4)
    st = _fresh()
    versions = []
    for j in range(1, 9):
        st = feedback.observe(st, jnp.array([j, -j], jnp.float32), offsets)
        versions.append(int(st.version))
    # Slots realized after 4 and 8 transitions; never earlier, never copied forward.
    assert versions == [0, 0, 0, 1, 1, 1, 1, 2]
    np.testing.assert_array_equal(st.observed, [True, True, False, False])
    np.testing.assert_array_equal(st.target[:2], [[4, -4], [8, -8]])
    np.testing.assert_array_equal(st.target[2:], 0.0)
    assert int(st.n_stream) == 8 and int(st.rejected) == 0


def test_window_pads_missing_left_history_with_launch_observation():
    # Slots every 2 transitions, 3 observations per target: the first window reaches before the launch.
    offsets = clock.slot_offsets(2, 2)
    st = _fresh(window=3, n_slots=2)
    for j in range(1, 5):
        st = feedback.observe(st, jnp.array([j, 10 * j], jnp.float32), offsets, window=3)
    launch = [100.0, 101.0]
    np.testing.assert_array_equal(st.target[0], launch + [1, 10, 2, 20])
    np.testing.assert_array_equal(st.target[1], [2, 20, 3, 30, 4, 40])


def test_non_finite_observation_is_rejected_and_counted():
    offsets = clock.slot_offsets(2, 1)
    st = feedback.observe(_fresh(n_slots=2), jnp.array([jnp.inf, 0.0]), offsets)
    assert int(st.rejected) == 1 and int(st.version) == 0 and not bool(st.observed[0])
