"""Tests of the versioned feedback state and the rolling causal target (App. C)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
    # Slots every 2 transitions, 3 consecutive observations per target (encoder stride 0): the first window
    # reaches before the launch.
    offsets = clock.slot_offsets(2, 2)
    st = _fresh(window=3, n_slots=2)
    for j in range(1, 5):
        st = feedback.observe(st, jnp.array([j, 10 * j], jnp.float32), offsets, window=3)
    launch = [100.0, 101.0]
    np.testing.assert_array_equal(st.target[0], launch + [1, 10, 2, 20])
    np.testing.assert_array_equal(st.target[1], [2, 20, 3, 30, 4, 40])
    assert int(st.version) == 2 and int(st.rejected) == 0


def _rolling(n, window, encoder_stride, offsets, latents=None):
    """Observes transitions 1..n (latent j = [j] unless given) from a launch latent [0]; returns the states."""
    st = feedback.feedback_init(jnp.zeros(1), len(offsets), window, 24, encoder_stride)
    states = []
    for j in range(1, n + 1):
        st = feedback.observe(st, jnp.array([j], jnp.float32) if latents is None else latents[j - 1],
                              jnp.asarray(offsets), window=window)
        states.append(st)
    return states


def test_rolling_target_is_dreamzeros():
    # App. C: DreamZero's two slots over H = 16 actions, an anchor and four images at a three-action stride. During
    # the eight-action overlap the first slot is refreshed after action 3 with [0, 0, 0, 0, 3] and after action 6
    # with [0, 0, 0, 3, 6] ("only these two offsets"; 8 is off the stride), and the second slot stays unmasked.
    states = _rolling(8, window=5, encoder_stride=3, offsets=[8, 16])
    assert [int(s.version) for s in states] == [0, 0, 1, 1, 1, 2, 2, 2]
    np.testing.assert_array_equal(states[2].target[0], [0, 0, 0, 0, 3])
    np.testing.assert_array_equal(states[5].target[0], [0, 0, 0, 3, 6])
    np.testing.assert_array_equal(states[7].target, [[0, 0, 0, 3, 6], [0, 0, 0, 0, 0]])
    assert [bool(s.observed[0]) for s in states] == [False, False] + [True] * 6
    assert not any(bool(s.observed[1]) for s in states) and int(states[-1].rejected) == 0
    # Past the overlap the second slot (span 9..16) is refreshed at 9, 12 and 15, on the same stride grid.
    late = _rolling(16, window=5, encoder_stride=3, offsets=[8, 16])
    assert [int(s.version) for s in late[8:]] == [3, 3, 3, 4, 4, 4, 5, 5]
    np.testing.assert_array_equal(late[8].target[1], [0, 0, 3, 6, 9])
    np.testing.assert_array_equal(late[15].target, [[0, 0, 0, 3, 6], [3, 6, 9, 12, 15]])
    # Slots of 12 actions (4 images x 3): the full window at the slot's time.
    np.testing.assert_array_equal(_rolling(12, 5, 3, [12, 24])[-1].target[0], [0, 3, 6, 9, 12])


def test_rolling_refresh_keeps_the_last_finite_target():
    bad = [jnp.array([jnp.nan if j == 6 else j], jnp.float32) for j in range(1, 9)]
    st = _rolling(8, window=2, encoder_stride=3, offsets=[12, 24], latents=bad)[-1]
    np.testing.assert_array_equal(st.target[0], [0, 3])  # the refresh at 6 read a NaN: rejected, counted
    assert int(st.version) == 1 and int(st.rejected) == 1 and bool(st.observed[0])


def test_encoder_stride_of_the_slot_span_installs_like_the_default():
    # One observation per target: e = 4 (the slot span) installs slot i at transition 4 (i + 1), as e = 0 does.
    a = _rolling(16, 1, 0, [4, 8, 12, 16])
    b = _rolling(16, 1, 4, [4, 8, 12, 16])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.target, y.target)
        assert int(x.version) == int(y.version)
    assert [int(s.version) for s in a] == [j // 4 for j in range(1, 17)]
    np.testing.assert_array_equal(a[-1].target[:, 0], [4, 8, 12, 16])


def test_install_then_observe():
    # e = 0: reaching an installed slot's time is a duplicate (rejected, counted, the install stays);
    # e = 1: the rolling target replaces it at each refresh (transitions 1, 2 for slot 0; 3, 4 for slot 1).
    offsets = jnp.array([2, 4])
    for e, target, version, rejected in [(0, [42.0, 4.0], 2, 1), (1, [2.0, 4.0], 5, 0)]:
        st = feedback.install(feedback.feedback_init(jnp.zeros(1), 2, 1, 4, e), 0, jnp.array([42.0]))
        for j in range(1, 5):
            st = feedback.observe(st, jnp.array([float(j)]), offsets)
        np.testing.assert_array_equal(st.target[:, 0], target)
        assert (int(st.version), int(st.rejected)) == (version, rejected), e


def test_encoder_stride_is_traced():
    f = jax.jit(lambda e: feedback.observe(feedback.observe(feedback.observe(
        feedback.feedback_init(jnp.zeros(1), 2, 2, 8, e), jnp.ones(1), jnp.array([4, 8]), 2),
        2 * jnp.ones(1), jnp.array([4, 8]), 2), 3 * jnp.ones(1), jnp.array([4, 8]), 2))
    assert int(f(0).version) == 0 and int(f(1).version) == 3 and int(f(2).version) == 1
    np.testing.assert_array_equal(f(1).target[0], [2, 3])
    np.testing.assert_array_equal(f(2).target[0], [0, 2])


def test_non_finite_observation_is_rejected_and_counted():
    offsets = clock.slot_offsets(2, 1)
    st = feedback.observe(_fresh(n_slots=2), jnp.array([jnp.inf, 0.0]), offsets)
    assert int(st.rejected) == 1 and int(st.version) == 0 and not bool(st.observed[0])


def test_bad_encoder_stride():
    with pytest.raises(ValueError, match=r"encoder_stride must lie in \[0, 16\]"):
        feedback.feedback_init(jnp.zeros(2), 4, 2, 16, encoder_stride=-1)
