"""Tests of the pseudo-asynchronous clock (Section 4.2, App. C)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import clock


def test_lockstep_dreamzero_schedule():
    # 8 native evaluations over 8 actions; 16 solver steps over 8 actions.
    np.testing.assert_array_equal(clock.lockstep_clock(8, 8), [1, 2, 3, 4, 5, 6, 7, 8, 8])
    np.testing.assert_array_equal(clock.lockstep_clock(16, 8)[:-1], np.arange(16) // 2 + 1)
    np.testing.assert_array_equal(clock.lockstep_clock(10, 8), [1, 1, 2, 3, 4, 5, 5, 6, 7, 8, 8])
    np.testing.assert_array_equal(clock.lockstep_clock(5, 0), np.zeros(6))


def test_uniform_lingbot_schedule():
    r = np.asarray(clock.uniform_clock(26, 16))
    assert r[0] == 0 and r[-1] == 16 and np.all(np.diff(r) >= 0)
    # The last transition is released only near the end of the solve.
    assert int(np.argmax(r >= 16)) == 26
    assert r[24] == 14


def test_clock_traced_delay_equals_eager():
    f = jax.jit(lambda d: clock.lockstep_clock(10, d))
    for d in range(0, 17):
        np.testing.assert_array_equal(f(d), clock.lockstep_clock(10, d))


def test_slot_release_steps():
    offsets = clock.slot_offsets(4, 4)
    np.testing.assert_array_equal(offsets, [4, 8, 12, 16])
    rel = clock.lockstep_clock(10, 8)
    # Slot 1 (4 transitions) first seen at evaluation 4, slot 2 (8) at 9, slots 3-4 never (K + 1 = 11).
    np.testing.assert_array_equal(clock.slot_release_steps(rel, offsets), [4, 9, 11, 11])


@pytest.mark.parametrize(
    "released, delay, match",
    [
        ([0, 2, 1, 3], 3, "non-decreasing"),
        ([0, 1, 2, 2], 3, "must end at delay=3"),
        ([[0, 1]], 1, "shape"),
    ],
)
def test_custom_clock_validation(released, delay, match):
    with pytest.raises(ValueError, match=match):
        clock.custom_clock(jnp.asarray(released), delay)


def test_bad_num_evals():
    with pytest.raises(ValueError, match="num_evals must be a Python int >= 1"):
        clock.lockstep_clock(0, 4)
