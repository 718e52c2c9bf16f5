"""The goal-queue condition map: its closed form, and that training windows and the policy read the same condition."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from fbfm_jax.masks import JointChunk
from fbfm_jax.rollout import Condition
from models import checkpoint, condition_map, dataset, normalize, policy, train, wam
from models.config import WAMConfig
from tests.helpers import randomize_heads

A, B = np.array([0.2, -0.1], np.float32), np.array([-0.25, 0.15], np.float32)


def test_goal_queue_closed_form():
    c = jnp.asarray(np.concatenate([A, B]))
    before = jnp.array([0.3, 0.1, -1.0])  # stage flag -1: goal A not reached yet
    after = jnp.array([0.3, 0.1, 1.0])
    np.testing.assert_array_equal(condition_map.apply("goal_queue", c, before), np.concatenate([A, B]))
    np.testing.assert_array_equal(condition_map.apply("goal_queue", c, after), np.concatenate([B, B]))
    # Leading batch dimensions broadcast, row by row.
    out = condition_map.apply("goal_queue", jnp.stack([c, c]), jnp.stack([before, after]))
    np.testing.assert_array_equal(out, [np.concatenate([A, B]), np.concatenate([B, B])])
    np.testing.assert_array_equal(condition_map.apply("identity", c, after), c)


def test_condition_map_validation_names_the_parameter():
    with pytest.raises(ValueError, match="condition_map must be one of"):
        WAMConfig(arch="joint", d_z=3, d_a=2, d_c=4, condition_map="latest")
    with pytest.raises(ValueError, match="even d_c >= 2"):
        WAMConfig(arch="joint", d_z=3, d_a=2, d_c=3, condition_map="goal_queue")
    with pytest.raises(ValueError, match="condition_map must be ''"):
        train.TrainConfig(condition_map="latest")
    # Configs stored before the field existed read the condition as given.
    old = WAMConfig(arch="joint", d_z=3, d_a=2, d_c=4).to_dict()
    del old["condition_map"]
    assert WAMConfig.from_dict(old).condition_map == "identity"


def _episode(steps=30, t_a=12, seed=0):
    """One episode of a 3-d latent (x, y, stage flag) whose flag turns +1 at step t_a."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(1, steps + 1, 3)).astype(np.float32) * 0.3
    z[0, :, 2] = np.where(np.arange(steps + 1) >= t_a, 1.0, -1.0)
    a = rng.normal(size=(1, steps, 2)).astype(np.float32) * 0.5
    return z, a, np.concatenate([A, B])[None]


def test_training_windows_and_policy_see_the_same_condition():
    cfg = WAMConfig(arch="joint", d_z=3, d_a=2, d_c=4, horizon=8, state_stride=4, n_hist=2, hist_stride=2, width=32,
                    depth=1, heads=2, condition_map="goal_queue")
    z, a, c = _episode()
    norm = normalize.fit(z, a, np.concatenate([c, c[:, ::-1]]))  # distinct per-coordinate condition statistics
    demos = dataset.to_demos(z, a, c, norm, cfg.horizon, condition_map=cfg.condition_map)
    graphdef, params = nnx.split(wam.build(cfg), nnx.Param)
    model = nnx.merge(graphdef, randomize_heads(nnx.to_pure_dict(params), 0, scale=0.3))
    pol = policy.policy(*nnx.split(model, nnx.Param), norm)
    x = JointChunk(jnp.full((cfg.n_slots, 3), 0.2), jnp.full((cfg.horizon, 2), -0.1))
    seen = []
    for t in (0, 11, 12, 20):
        w = dataset.window(demos, cfg, 0, t)
        want = norm.c(jnp.asarray(np.concatenate([B, B]) if t >= 12 else c[0]))
        np.testing.assert_array_equal(w.task, want)  # the window's condition follows z_t's stage flag
        # The policy, given the same history and the raw episode condition, feeds the model the same token.
        got = pol.field(x, 0.3, Condition(history=w.history, task=jnp.asarray(c[0])))
        ref = model(x.z, x.a, 0.3, w.history, w.task)
        np.testing.assert_array_equal(got.z, ref[0])
        np.testing.assert_array_equal(got.a, ref[1])
        seen.append(np.asarray(got.a))
    assert not np.array_equal(seen[1], seen[2])  # the stage flip changes what the model is told


def test_warm_start_may_change_only_the_condition_map(tmp_path):
    z, a, c = _episode(steps=20)
    z, a, c = np.repeat(z, 8, 0), np.repeat(a, 8, 0), np.repeat(c, 8, 0)
    data = tmp_path / "d.latents.npz"
    dataset.save_latents(data, z, a, c, {"task": "push_sequence"})
    small = dict(task="push_sequence", data=str(data), steps=50, batch_size=16, steps_per_call=50, val_every=50,
                 horizon=8, width=16, depth=1, progress=False)
    origin = {"command": "fbfm train --task push_sequence", "commit": "abc1234"}
    first = train.train(train.TrainConfig(out=str(tmp_path / "a"), **small), provenance=origin)
    assert first["model_config"]["condition_map"] == "identity"
    # The run's record carries the provenance it was given, in train.json and inside the checkpoint.
    assert json.loads((tmp_path / "a" / "train.json").read_text())["provenance"] == origin
    assert checkpoint.load(tmp_path / "a" / "model.ckpt").meta["provenance"] == origin
    init = str(tmp_path / "a" / "model.ckpt")
    second = train.train(train.TrainConfig(out=str(tmp_path / "b"), init=init, condition_map="goal_queue", **small))
    assert second["model_config"]["condition_map"] == "goal_queue"
    assert checkpoint.load(tmp_path / "b" / "model.ckpt").config.condition_map == "goal_queue"
    with pytest.raises(ValueError, match="has config"):
        train.train(train.TrainConfig(out=str(tmp_path / "c"), init=init, **(small | {"width": 32})))
