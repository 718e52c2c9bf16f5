"""Tests of the modality preconditioner and the p_z screening rules (App. E)."""

import numpy as np
import pytest

from fbfm_jax import precondition


def test_p_z_rules_match_the_paper():
    # DreamZero's counts: 56 active action and 9600 active state coordinates.
    np.testing.assert_allclose(precondition.p_z_balance("one", 56, 9600), 1.0)
    np.testing.assert_allclose(precondition.p_z_balance("rms", 56, 9600), np.sqrt(56 / 9600), rtol=1e-6)
    np.testing.assert_allclose(precondition.p_z_balance("l1", 56, 9600), 56 / 9600, rtol=1e-6)
    # Nothing to balance when a modality is inactive.
    np.testing.assert_allclose(precondition.p_z_balance("l1", 56, 0), 1.0)


def test_preconditioner_blocks():
    p = precondition.preconditioner(kp=0.0486968, p_z=56 / 9600, p_a=1.0)
    np.testing.assert_allclose(p.z, 0.0486968 * 56 / 9600, rtol=1e-6)
    np.testing.assert_allclose(p.a, 1.0)


@pytest.mark.parametrize("name", ["kp", "p_z", "p_a"])
def test_non_positive_gain_raises(name):
    kwargs = dict(kp=1.0, p_z=1.0, p_a=1.0)
    kwargs[name] = 0.0
    with pytest.raises(ValueError, match=f"{name} must be > 0"):
        precondition.preconditioner(**kwargs)


def test_unknown_rule_raises():
    with pytest.raises(ValueError, match="rule must be one of"):
        precondition.p_z_balance("median", 1, 1)
