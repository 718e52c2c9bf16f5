"""Tests of prefix weights, action/state/joint masks and mode gates."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import masks


def test_prefix_linear_matches_rtc_example():
    np.testing.assert_allclose(
        masks.prefix_weights(2, 6, 10, "linear"), [1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0], atol=1e-6
    )


def test_prefix_other_schedules_by_hand():
    np.testing.assert_array_equal(masks.prefix_weights(2, 6, 10, "zeros"), [1, 1, 0, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(masks.prefix_weights(2, 6, 10, "ones"), [1, 1, 1, 1, 1, 1, 0, 0, 0, 0])
    lin = np.array([1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0])
    np.testing.assert_allclose(
        masks.prefix_weights(2, 6, 10, "exp"), lin * np.expm1(lin) / (math.e - 1), atol=1e-6
    )
    # An empty soft region (end == delay) is the hard prefix for every schedule (the paper's d = H - s).
    for s in masks.PREFIX_SCHEDULES:
        np.testing.assert_array_equal(masks.prefix_weights(8, 8, 16, s), (np.arange(16) < 8).astype(np.float32))


def test_prefix_traced_delay_equals_eager():
    f = jax.jit(lambda d, e, c: masks.prefix_weights_coded(d, e, 12, c))
    for d, e in [(0, 4), (3, 9), (6, 6), (2, 12)]:
        for name in masks.PREFIX_SCHEDULES:
            np.testing.assert_array_equal(f(d, e, masks.schedule_code(name)), masks.prefix_weights(d, e, 12, name))


def test_action_weights_use_the_overlap_end():
    # H=16, delay 4, execution 8: overlap is 16 - 8 = 8 steps, 4 of them committed; ramp (8 - i) / 5 on [4, 8).
    np.testing.assert_allclose(masks.action_weights(4, 8, 16, "linear"),
                               [1, 1, 1, 1, 0.8, 0.6, 0.4, 0.2] + [0] * 8, atol=1e-6)
    # eq. hard-overlap-action-mask: 1[i in I^A] on the whole aligned overlap [0, H - s), whatever the delay;
    # RTC's "zeros" keeps only the committed steps, and the two agree when d = H - s.
    np.testing.assert_array_equal(masks.action_weights(4, 8, 16, "ones"), np.arange(16) < 8)
    np.testing.assert_array_equal(masks.action_weights(4, 8, 16, "zeros"), np.arange(16) < 4)
    np.testing.assert_array_equal(masks.action_weights(8, 8, 16, "zeros"), masks.action_weights(8, 8, 16, "ones"))


def test_state_weights_follow_release_steps():
    release = jnp.array([2, 5, 11, 99])
    conf = jnp.array([1.0, 0.5, 1.0, 1.0])
    np.testing.assert_array_equal(masks.state_weights(release, 1, conf), [0, 0, 0, 0])
    np.testing.assert_array_equal(masks.state_weights(release, 5, conf), [1, 0.5, 0, 0])
    np.testing.assert_array_equal(masks.state_weights(release, 11, conf), [1, 0.5, 1, 0])


def test_joint_weights_are_block_diagonal():
    w = masks.joint_weights(jnp.array([1.0, 0.0]), jnp.array([1.0, 1.0, 0.0]), d_z=3, d_a=2)
    assert w.z.shape == (2, 3) and w.a.shape == (3, 2)
    np.testing.assert_array_equal(w.z, [[1, 1, 1], [0, 0, 0]])
    np.testing.assert_array_equal(w.a, [[1, 1], [1, 1], [0, 0]])


def test_mode_gates():
    g = jax.vmap(masks.mode_gates)(jnp.array([0, 1, 2]))
    np.testing.assert_array_equal(g.action, [0, 1, 1])
    np.testing.assert_array_equal(g.state, [0, 0, 1])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: masks.prefix_weights(11, 11, 10, "zeros"), r"delay must lie in \[0, 10\]"),
        (lambda: masks.prefix_weights(4, 2, 10, "zeros"), r"end must lie in \[delay, horizon\]"),
        (lambda: masks.prefix_weights(2, 6, 10, "cosine"), "schedule must be one of"),
        (lambda: masks.action_weights(17, 8, 16), r"delay must lie in \[0, 16\]"),
        (lambda: masks.action_weights(8, 4, 16), r"execution horizon must lie in \[delay, horizon - delay\]"),
        (lambda: masks.action_weights(8, 12, 16),
         r"execution horizon must lie in \[delay, horizon - delay\] = \[8, 8\]"),
        (lambda: masks.state_weights(jnp.zeros(3), 0, 1.5), r"confidence must lie in \[0.0, 1.0\]"),
        (lambda: masks.mode_gates(3), r"mode must lie in \[0, 2\]"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()
