"""Bad-input fuzzing of fbfm_jax.validation (hypothesis): every invalid value raises a ValueError naming the
parameter and its allowed range; every valid value passes; traced values are left to the numerical guards."""

import re

import jax
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from fbfm_jax import masks, rollout, samplers, validation

NAMES = st.from_regex(r"[a-z][a-z_]{0,11}", fullmatch=True)
FINITE = st.floats(-1e6, 1e6, allow_nan=False)
NON_FINITE = st.sampled_from([float("nan"), float("inf"), float("-inf")])


def _raises_naming(name, call, *, allowed=None):
    with pytest.raises(ValueError) as err:
        call()
    message = str(err.value)
    assert message.startswith(name), message
    if allowed is not None:
        assert allowed in message, message


@st.composite
def _range_and_outside(draw):
    low = draw(st.floats(-100, 100))
    high = low + draw(st.floats(1e-3, 100))
    below = low - draw(st.floats(1e-2, 1e3))
    above = high + draw(st.floats(1e-2, 1e3))
    return low, high, draw(st.one_of(st.just(below), st.just(above), NON_FINITE))


@given(NAMES, _range_and_outside(), st.integers(0, 3))
def test_in_range_rejects_every_value_outside(name, case, position):
    low, high, bad = case
    values = np.full(4, (low + high) / 2)
    values[position] = bad  # one bad entry among valid ones is enough
    _raises_naming(name, lambda: validation.check_in_range(name, values, low, high), allowed=f"[{low}, {high}]")
    validation.check_in_range(name, np.delete(values, position), low, high)  # the valid rest passes


@given(NAMES, st.one_of(st.floats(-1e6, 0.0), NON_FINITE))
def test_positive_rejects_zero_negative_and_non_finite(name, bad):
    _raises_naming(name, lambda: validation.check_positive(name, bad), allowed="(0, inf)")


@given(NAMES, st.floats(1e-30, 1e30))
def test_positive_accepts_positive(name, good):
    validation.check_positive(name, good)


@given(NAMES, st.one_of(st.floats(1.0, 1e6, exclude_min=True), st.floats(-1e6, 0.0, exclude_max=True), NON_FINITE))
def test_unit_interval_rejects_outside(name, bad):
    _raises_naming(name, lambda: validation.check_unit_interval(name, np.array([0.5, bad])),
                   allowed="[0.0, 1.0]")


@given(NAMES, st.lists(st.text(min_size=1, max_size=6), min_size=1, max_size=4, unique=True), st.text(max_size=6))
def test_choice_rejects_other_values_and_lists_the_choices(name, choices, value):
    assume(value not in choices)
    _raises_naming(name, lambda: validation.check_choice(name, value, tuple(choices)), allowed=repr(tuple(choices)))
    validation.check_choice(name, choices[0], tuple(choices))


SHAPES = st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple)


@given(NAMES, SHAPES, SHAPES)
def test_same_shape_and_broadcastable(name, shape, expected):
    if shape != expected:
        _raises_naming(name, lambda: validation.check_same_shape(name, shape, expected, "x"), allowed=str(expected))
    else:
        validation.check_same_shape(name, shape, expected, "x")
    try:
        grows = np.broadcast_shapes(shape, expected) != expected
    except ValueError:
        grows = True
    if grows:
        _raises_naming(name, lambda: validation.check_broadcastable(name, shape, expected, "x"))
    else:
        validation.check_broadcastable(name, shape, expected, "x")


@given(st.integers(2, 32).flatmap(lambda h: st.tuples(st.just(h), st.integers(0, h // 2), st.integers(-4, h + 4))))
def test_delay_and_execution_follow_the_protocol(args):
    horizon, delay, execution = args
    lo, hi = max(delay, 1), horizon - delay
    if lo <= execution <= hi:
        validation.check_delay_and_execution(delay, execution, horizon)
    else:
        _raises_naming("execution", lambda: validation.check_delay_and_execution(delay, execution, horizon),
                       allowed=f"[{lo}, {hi}]")


@given(st.integers(2, 32).flatmap(lambda h: st.tuples(st.just(h), st.one_of(st.integers(-8, -1),
                                                                            st.integers(h + 1, h + 8)))))
def test_delay_outside_the_chunk_is_rejected(args):
    horizon, delay = args
    _raises_naming("delay", lambda: validation.check_delay_and_execution(delay, 1, horizon), allowed=f"[0, {horizon}]")


def test_traced_values_are_not_inspected():
    # A traced value cannot be read at trace time: the checks let it through (the samplers guard it numerically).
    out = jax.jit(lambda v: (validation.check_positive("kp", v), validation.check_in_range("tau", v, 0, 1), v)[-1])
    assert float(out(-1.0)) == -1.0


# The public entry points route their knobs through these checks: fuzz them with invalid values.
@given(st.sampled_from(["kp", "p_z", "p_a", "beta"]), st.one_of(st.floats(-1e3, 0.0), NON_FINITE))
def test_guidance_params_name_the_bad_gain(name, bad):
    _raises_naming(name, lambda: samplers.guidance_params(**{name: bad}), allowed="(0, inf)")


@given(st.one_of(st.floats(1.0, 10.0, exclude_min=True), st.floats(-10.0, 0.0, exclude_max=True), NON_FINITE))
def test_guidance_params_name_a_bad_confidence(bad):
    _raises_naming("confidence", lambda: samplers.guidance_params(confidence=np.array([1.0, bad])))


@given(st.one_of(st.integers(-5, -1), st.integers(3, 9)))
def test_bad_mode_names_the_mode(bad):
    _raises_naming("mode", lambda: masks.mode_gates(bad), allowed="[0, 2]")


@given(st.integers(-4, 40))
def test_rollout_params_name_a_bad_encoder_stride(stride):
    if 0 <= stride <= 16:
        rollout.rollout_params(16, encoder_stride=stride)
    else:
        _raises_naming("encoder_stride", lambda: rollout.rollout_params(16, encoder_stride=stride), allowed="[0, 16]")


@given(st.text(min_size=1, max_size=8))
def test_bad_schedule_names_the_schedule(name):
    assume(name not in masks.PREFIX_SCHEDULES)
    _raises_naming("schedule", lambda: masks.prefix_weights(2, 6, 10, name),
                   allowed=re.escape(str(masks.PREFIX_SCHEDULES)).replace("\\", ""))
