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


def test_uniform_schedule():
    # Evaluation k starts at k / K of the wave: floor(16 k / 26) transitions done; the 16th arrives after the solve.
    r = np.asarray(clock.uniform_clock(26, 16))
    np.testing.assert_array_equal(r, (np.arange(27) * 16) // 26)
    assert r[0] == 0 and r[25] == 15 and r[26] == 16


def test_block_clock_is_lingbots_schedule():
    # App. C: 26 video evaluations over 16 transitions; "the first 15 transitions have released 24 evaluations,
    # and the final transition releases the remaining two", so evaluation 24 (the last numerical update) sees all 16.
    r = np.asarray(clock.block_clock(26, 16))
    assert int(np.sum(r[:26] <= 15)) == 24 and r[24] == 16 and r[25] == 16 and r[26] == 16
    # Transition j releases evaluations floor((j - 1) 26 / 16) .. floor(26 j / 16) - 1,
    # i.e. r[k] = ceil(16 (k + 1) / 26).
    np.testing.assert_array_equal(r[:26], [-(-16 * (k + 1) // 26) for k in range(26)])
    block = [(26 * j) // 16 - (26 * (j - 1)) // 16 for j in range(1, 17)]
    np.testing.assert_array_equal(np.bincount(r[:26])[1:], block)
    np.testing.assert_array_equal(clock.block_clock(5, 0), np.zeros(6))


def test_block_clock_leads_the_lockstep_clock():
    # The two agree when each transition releases a whole number of evaluations (DreamZero's 8 and 16 over 8);
    # otherwise no evaluation sees fewer transitions under the block clock.
    for k, d in [(8, 8), (16, 8), (24, 8), (9, 3)]:
        np.testing.assert_array_equal(clock.block_clock(k, d), clock.lockstep_clock(k, d))
    # (ceil((k + 1) d / K) >= floor(k d / K) + 1 for d > 0, since (k + 1) d / K > k d / K >= floor(k d / K).)
    block, lockstep = (jax.jit(f, static_argnums=0) for f in (clock.block_clock, clock.lockstep_clock))
    for k in range(1, 31):
        for d in range(17):
            b, lock = np.asarray(block(k, d)), np.asarray(lockstep(k, d))
            assert np.all(b >= lock) and b[-1] == d and np.all(np.diff(b) >= 0), (k, d)


@pytest.mark.parametrize("name", sorted(clock.CLOCKS))
def test_clock_traced_delay_equals_eager(name):
    make = clock.CLOCKS[name]
    f = jax.jit(lambda d: make(10, d))
    for d in range(0, 17):
        np.testing.assert_array_equal(f(d), make(10, d))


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
