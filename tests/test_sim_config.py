"""Config validation, the registry and the encoders (no compilation needed)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from sim import registry
from sim.encoder import AffineEncoder

EXPECTED_SIZES = {  # task: (obs, action, condition)
    "push": (8, 2, 2),
    "ball_stop": (8, 2, 2),
    "push_sequence": (9, 2, 4),
    "ball_collision": (8, 0, 0),
}


def test_registry_lists_the_four_tasks():
    assert set(registry.ALL) == set(EXPECTED_SIZES)
    assert "ball_collision" not in registry.AGENT_TASKS


@pytest.mark.parametrize("name", registry.ALL)
def test_task_attributes(name):
    env = registry.load(name)
    assert (env.observation_size, env.action_size, env.condition_size) == EXPECTED_SIZES[name]
    assert env.latent_size == env.observation_size
    assert env.dt == pytest.approx(env.sim_dt * env.n_substeps) and env.dt == pytest.approx(0.05)
    assert env.episode_length >= (400 if name == "push_sequence" else 120)
    assert len(env.observation_names) == env.observation_size
    assert dataclasses.is_dataclass(env.config) and type(env).default_config() == env.config
    with pytest.raises(dataclasses.FrozenInstanceError):
        env.config.episode_length = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    "overrides, parameter",
    [
        ({"disturb_magnitude": -0.1}, "disturb_magnitude"),
        ({"disturb_prob": 1.5}, "disturb_prob"),
        ({"disturb_prob": -0.01}, "disturb_prob"),
        ({"disturb_window": (10, 5)}, "disturb_window"),
        ({"disturb_window": (-1, 5)}, "disturb_window"),
        ({"disturb_window": (10, 10_000)}, "disturb_window"),
        ({"substeps": 0}, "substeps"),
        ({"physics_dt": 0.0}, "physics_dt"),
        ({"episode_length": 0}, "episode_length"),
        ({"disturb_prob": "often"}, "disturb_prob"),
    ],
)
@pytest.mark.parametrize("name", registry.ALL)
def test_invalid_config_raises_naming_the_parameter(name, overrides, parameter):
    with pytest.raises(ValueError, match=parameter):
        registry.load(name, overrides)


def test_task_specific_validation():
    with pytest.raises(ValueError, match="max_speed"):
        registry.load("push", {"max_speed": -1.0})
    with pytest.raises(ValueError, match="goal_radius"):
        registry.load("push_sequence", {"goal_radius": 0.0})
    with pytest.raises(ValueError, match="launch_speed"):
        registry.load("ball_stop", {"launch_speed": (0.8, 0.5)})
    with pytest.raises(ValueError, match="stop_speed"):
        registry.load("ball_stop", {"stop_speed": 0.0})
    with pytest.raises(ValueError, match="collision_time"):
        registry.load("ball_collision", {"collision_time": (0.0, 1.0)})


def test_unknown_override_and_unknown_task_list_valid_options():
    with pytest.raises(
        ValueError, match=r"unknown config override.*disturb_probability.*valid keys.*disturb_prob"
    ):
        registry.load("push", {"disturb_probability": 0.5})
    with pytest.raises(
        ValueError, match=r"unknown task 'pusher'.*push.*ball_stop.*push_sequence.*ball_collision"
    ):
        registry.load("pusher")
    with pytest.raises(ValueError, match="unknown task"):
        registry.get_expert("nope")


def test_overrides_are_applied_and_coerced():
    env = registry.load(
        "push", {"episode_length": 200.0, "disturb_window": [10, 20], "disturb_prob": "0.25"}
    )
    assert env.episode_length == 200 and isinstance(env.config.episode_length, int)
    assert env.config.disturb_window == (10, 20)
    assert env.config.disturb_prob == 0.25
    assert registry.load("push").config.episode_length == 150  # defaults untouched


@pytest.mark.parametrize("name", registry.ALL)
def test_encode_decode_round_trip(name):
    env = registry.load(name)
    obs = np.asarray(
        jax.random.uniform(jax.random.PRNGKey(0), (5, 7, env.observation_size), minval=-1, maxval=1)
    )
    z = np.asarray(env.encode(obs))
    assert z.shape == obs.shape
    np.testing.assert_allclose(np.asarray(env.decode(z)), obs, rtol=0, atol=1e-6)
    # Positions are divided by the table half-width: the workspace maps to [-1, 1].
    corner = np.zeros(env.observation_size, np.float32)
    corner[:4] = 0.5
    np.testing.assert_allclose(np.asarray(env.encode(corner))[:4], 1.0)


def test_affine_encoder_rejects_bad_parameters_and_can_be_replaced():
    with pytest.raises(ValueError, match="scale"):
        AffineEncoder([0.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="equal length"):
        AffineEncoder([0.0], [1.0, 2.0])
    env = registry.load("push")
    doubled = AffineEncoder(np.zeros(8), np.full(8, 0.25))
    custom = type(env)(env.config, encoder=doubled)
    assert custom.encoder is doubled
    np.testing.assert_allclose(np.asarray(custom.encode(np.full(8, 0.5))), 2.0)
