"""Tests of prefix weights, action/state/joint masks and mode gates."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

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


# Property tests (hypothesis): the invariants of the masks over their whole allowed range.
# One compiled program per horizon: delay, end and the schedule code are traced.
_PREFIX = jax.jit(masks.prefix_weights_coded, static_argnums=2)
_HORIZONS = (1, 7, 16)


@st.composite
def _prefix_args(draw):
    horizon = draw(st.sampled_from(_HORIZONS))
    delay = draw(st.integers(0, horizon))
    end = draw(st.integers(delay, horizon))
    return delay, end, horizon


@given(_prefix_args())
def test_prefix_weights_invariants(args):
    delay, end, horizon = args
    i = np.arange(horizon)
    by_name = {name: np.asarray(_PREFIX(delay, end, horizon, masks.schedule_code(name)))
               for name in masks.PREFIX_SCHEDULES}
    for name, w in by_name.items():
        assert w.dtype == np.float32 and w.shape == (horizon,)
        assert np.all((w >= 0) & (w <= 1)), name
        np.testing.assert_array_equal(w[i < delay], 1.0, err_msg=name)  # committed steps: exactly 1
        np.testing.assert_array_equal(w[i >= end], 0.0, err_msg=name)  # beyond the overlap: exactly 0
        assert np.all(np.diff(w) <= 0), (name, w)  # a prefix mask never rises along the chunk
    # eq. hard-overlap-action-mask: "ones" is the indicator of the aligned overlap; "zeros" of the committed steps.
    np.testing.assert_array_equal(by_name["ones"], (i < end).astype(np.float32))
    np.testing.assert_array_equal(by_name["zeros"], (i < delay).astype(np.float32))
    # The soft schedules lie between the hard ones: w * expm1(w) / (e - 1) <= w on [0, 1].
    assert np.all(by_name["zeros"] <= by_name["exp"]) and np.all(by_name["exp"] <= by_name["linear"] + 1e-7)
    assert np.all(by_name["linear"] <= by_name["ones"])


@st.composite
def _protocol_args(draw):
    """(horizon, delay, execution) of RTC's protocol: delay <= H / 2, max(delay, 1) <= s <= H - delay."""
    horizon = draw(st.sampled_from((8, 16)))
    delay = draw(st.integers(0, horizon // 2))
    return horizon, delay, draw(st.integers(max(delay, 1), horizon - delay))


@given(_protocol_args())
def test_action_weights_hard_overlap_is_ones_on_the_overlap(args):
    horizon, delay, execution = args
    w = np.asarray(masks.action_weights(delay, execution, horizon, "ones"))
    np.testing.assert_array_equal(w, (np.arange(horizon) < horizon - execution).astype(np.float32))
    # the committed steps are inside the overlap (execution <= horizon - delay): every schedule keeps them at 1
    for name in masks.PREFIX_SCHEDULES:
        np.testing.assert_array_equal(np.asarray(masks.action_weights(delay, execution, horizon, name))[:delay], 1.0)


@given(st.lists(st.integers(0, 12), min_size=4, max_size=4),
       st.lists(st.floats(0.0, 1.0, width=32), min_size=4, max_size=4))
def test_state_weights_are_confidences_of_released_slots_and_grow_with_k(release, conf):
    release, conf = np.array(release, np.int32), np.array(conf, np.float32)
    ws = np.stack([np.asarray(masks.state_weights(release, k, conf)) for k in range(12)])
    assert np.all((ws >= 0) & (ws <= 1))
    np.testing.assert_array_equal(ws, np.where(release[None] <= np.arange(12)[:, None], conf[None], 0.0))
    assert np.all(np.diff(ws, axis=0) >= 0)  # an installed slot stays installed over the evaluations


class MaskVariantsTest(chex.TestCase):
    """The mask constructors give the same weights traced and eager (chex variants)."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_prefix_weights_coded(self):
        f = self.variant(masks.prefix_weights_coded, static_argnums=2)
        lin = f(2, 6, 10, masks.schedule_code("linear"))
        chex.assert_shape(lin, (10,))
        np.testing.assert_allclose(lin, [1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0], atol=1e-6)
        np.testing.assert_array_equal(f(2, 6, 10, masks.schedule_code("ones")), np.arange(10) < 6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_action_weights(self):
        w = self.variant(masks.action_weights, static_argnums=2)(4, 8, 16, masks.schedule_code("linear"))
        np.testing.assert_allclose(w, [1, 1, 1, 1, 0.8, 0.6, 0.4, 0.2] + [0] * 8, atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_state_and_joint_weights(self):
        conf = jnp.array([1.0, 0.5, 1.0, 1.0])
        w_z = self.variant(masks.state_weights)(jnp.array([2, 5, 11, 99]), 5, conf)
        np.testing.assert_array_equal(w_z, [1, 0.5, 0, 0])
        joint = self.variant(masks.joint_weights, static_argnums=(2, 3))(w_z, jnp.array([1.0, 0.0]), 3, 2)
        chex.assert_shape([joint.z, joint.a], [(4, 3), (2, 2)])
        expected = masks.JointChunk(jnp.repeat(w_z[:, None], 3, 1), jnp.array([[1.0, 1.0], [0.0, 0.0]]))
        chex.assert_trees_all_equal(joint, expected)

    @chex.variants(with_jit=True, without_jit=True)
    def test_mode_gates(self):
        g = self.variant(jax.vmap(masks.mode_gates))(jnp.array([0, 1, 2]))
        np.testing.assert_array_equal(g.action, [0, 1, 1])
        np.testing.assert_array_equal(g.state, [0, 0, 1])
