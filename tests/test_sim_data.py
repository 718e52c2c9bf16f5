"""Demonstration generation: shard layout, noise injection, resume and config checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim import data, registry

SHORT = {"episode_length": 40, "disturb_window": (5, 20)}  # short episodes keep the test fast


@pytest.fixture(scope="module")
def push_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("push_data")
    cfg = data.DataConfig(
        task="push", episodes=10, out=str(out), shard_size=4, seed=3, task_overrides=SHORT
    )
    first = data.generate(cfg, progress=False)
    return cfg, first


def test_shards_and_meta(push_dataset):
    cfg, summary = push_dataset
    assert (
        summary["shards"] == 3
        and summary["generated_shards"] == 3
        and summary["skipped_shards"] == 0
    )
    meta = json.loads((data.shard_path(cfg.out, 0).parent / "meta.json").read_text())
    assert (
        meta["complete"]
        and meta["total_episodes"] == 10
        and meta["format_version"] == data.FORMAT_VERSION
    )
    assert [s["episodes"] for s in meta["shards"]] == [4, 4, 2]
    assert meta["task_config"]["episode_length"] == 40 and meta["data_config"]["seed"] == 3
    # The recorded rate is the mean of the stored per-episode flags (here 6 of 10 reach the goal).
    flags = np.concatenate([np.load(data.shard_path(cfg.out, i))["success"] for i in range(3)])
    assert flags.shape == (10,) and meta["success_rate"] == summary["success_rate"] == float(flags.mean())
    with np.load(data.shard_path(cfg.out, 2)) as shard:
        assert shard["obs"].shape == (2, 41, 8) and shard["obs"].dtype == np.float32
        assert shard["action"].shape == (2, 40, 2) and shard["label"].shape == (2, 40, 2)
        assert shard["condition"].shape == (2, 2) and shard["success"].dtype == bool
        assert shard["disturb_time"].dtype == np.int32


def test_load_concatenates_and_noise_is_injected(push_dataset):
    cfg, _ = push_dataset
    loaded = data.load(cfg.out)
    assert loaded["obs"].shape == (10, 41, 8) and loaded["meta"]["task"] == "push"
    env = data.make_env(cfg)
    assert np.all(np.abs(loaded["action"]) <= 1.0)
    assert np.all(np.abs(loaded["label"]) <= 1.0 + 1e-6)
    # Every episode is noisy (noisy_fraction 1) at the configured std.
    np.testing.assert_array_equal(loaded["noise_std"], np.full(10, cfg.action_noise, np.float32))
    # executed = clip(label + n), n an AR(1) process: n_t = rho n_{t-1} + sqrt(1 - rho^2) std eps_t, stationary
    # std 0.1 from t = 0 (sim/rollout.py). Where |label| <= 0.6, clipping needs |n| >= 0.4 (4 std): those entries
    # are unclipped (checked), and action - label is n (float32 rounding: ~1e-7).
    rho, std = cfg.noise_correlation, cfg.action_noise
    a, label = loaded["action"].astype(np.float64), loaded["label"].astype(np.float64)
    n, inner = a - label, np.abs(label) <= 0.6
    assert np.all(np.abs(a[inner]) < 1.0) and inner.sum() > 300
    # RMS of n there: for an AR(1) of m entries, Var(mean n^2) <= (2 std^4 / m) (1 + rho^2) / (1 - rho^2), so
    # the RMS has standard error <= std / sqrt(2 m_eff), m_eff = m (1 - rho^2) / (1 + rho^2) (~ 0.007 here).
    # Tolerance: 4 standard errors (the selection is on the label, a function of the past only).
    m_eff = inner.sum() * (1 - rho**2) / (1 + rho**2)
    assert abs(np.sqrt(np.mean(n[inner] ** 2)) - std) < 4 * std / np.sqrt(2 * m_eff)
    # The innovations n_t - rho n_{t-1} are i.i.d. N(0, (1 - rho^2) std^2), independent of the label at t and of
    # n_{t-1}: their RMS over the m entries with |label_t| <= 0.6 and an unclipped step t - 1 has standard error
    # sqrt(1 - rho^2) std / sqrt(2 m) (~ 0.002, 4 of them: 13 %). White noise of std 0.1 would give 0.128.
    known = inner[:, 1:] & (np.abs(a[:, :-1]) < 1.0)
    innovations = (n[:, 1:] - rho * n[:, :-1])[known]
    sd = np.sqrt(1 - rho**2) * std
    assert abs(np.sqrt(np.mean(innovations**2)) - sd) < 4 * sd / np.sqrt(2 * known.sum())
    # obs[0] is the reset observation of the condition's episode: the puck starts off the goal.
    start_distance = np.linalg.norm(loaded["obs"][:, 0, 2:4] - loaded["condition"], axis=-1)
    assert np.all(start_distance >= env.config.min_goal_distance - 1e-6)
    kicked = loaded["disturb_time"] >= 0
    assert 0 < kicked.sum() < 10  # default disturb_prob 0.5 with 10 episodes
    assert np.all((loaded["disturb_time"][kicked] >= 5) & (loaded["disturb_time"][kicked] < 20))


def test_resume_skips_finished_shards_and_regenerates_identically(push_dataset):
    cfg, _ = push_dataset
    before = data.load(cfg.out)
    again = data.generate(cfg, progress=False)
    assert again["generated_shards"] == 0 and again["skipped_shards"] == 3
    data.shard_path(cfg.out, 1).unlink()
    data.shard_path(cfg.out, 2).write_bytes(b"truncated")  # a corrupt shard is regenerated too
    repaired = data.generate(cfg, progress=False)
    assert repaired["generated_shards"] == 2
    after = data.load(cfg.out)
    for key in data.ARRAY_KEYS:
        np.testing.assert_array_equal(after[key], before[key])


def test_config_mismatch_raises(push_dataset):
    cfg, _ = push_dataset
    other = data.DataConfig(
        task="push", episodes=10, out=cfg.out, shard_size=4, seed=4, task_overrides=SHORT
    )
    with pytest.raises(ValueError, match="different config"):
        data.generate(other, progress=False)
    with pytest.raises(ValueError, match="action_noise"):
        data.DataConfig(task="push", episodes=1, out=cfg.out, action_noise=-1.0)
    with pytest.raises(ValueError, match="unknown task"):
        data.DataConfig(task="juggle", episodes=1, out=cfg.out)


def test_agent_free_task_records_empty_actions(tmp_path):
    cfg = data.DataConfig(
        task="ball_collision",
        episodes=3,
        out=str(tmp_path),
        shard_size=3,
        task_overrides={"episode_length": 30, "disturb_window": (5, 20)},
    )
    summary = data.generate(cfg, progress=False)
    loaded = data.load(tmp_path)
    assert loaded["action"].shape == (3, 30, 0) and loaded["label"].shape == (3, 30, 0)
    assert loaded["obs"].shape == (3, 31, 8) and loaded["condition"].shape == (3, 0)
    assert summary["generated_shards"] == 1
    assert registry.load("ball_collision").action_size == 0


@pytest.mark.slow
def test_forked_chunks_are_one_trajectory_and_leave_the_main_one_unchanged(push_dataset, tmp_path):
    """Recipe "chunks": each fork starts at the visited state, its states are the simulator's consequences of
    its own recorded actions (re-simulated here from reset, kicks included), a fork without a stale prefix
    executes the clean expert, and the main trajectory is the "trajectory" recipe's (to float rounding)."""
    import jax
    import jax.numpy as jnp

    cfg, _ = push_dataset
    assert cfg.recipe == "chunks"
    loaded = data.load(cfg.out)
    plain_cfg = data.DataConfig(task="push", episodes=10, out=str(tmp_path), shard_size=4, seed=3,
                                task_overrides=SHORT, recipe="trajectory")
    data.generate(plain_cfg, progress=False)
    plain = data.load(tmp_path)
    assert "fork_obs" not in plain
    for key in data.ARRAY_KEYS:
        # Two programs, with and without the forks: the same random stream and decisions, so integers and flags are
        # equal and floats agree to rounding (XLA promises no bitwise agreement between programs; at its default
        # compile they agree bitwise, under the suite's cheap flags to ~1e-6). A fork that drew from the main
        # trajectory's keys or stepped its state would move it by far more.
        if np.issubdtype(loaded[key].dtype, np.floating):
            np.testing.assert_allclose(loaded[key], plain[key], rtol=1e-5, atol=1e-5, err_msg=key)
        else:
            np.testing.assert_array_equal(loaded[key], plain[key], err_msg=key)
    every, horizon = cfg.fork_every, cfg.fork_horizon
    assert loaded["fork_obs"].shape == (10, 10, horizon + 1, 8) and loaded["fork_action"].shape == (10, 10, horizon, 2)
    np.testing.assert_array_equal(loaded["fork_obs"][:, :, 0], loaded["obs"][:, :-1:every])
    prefix = loaded["fork_prefix"]
    assert np.all(prefix[:, 0] == 0) and np.all((prefix >= 0) & (prefix <= cfg.stale_max))
    assert 0.1 < np.mean(prefix[:, 1:] > 0) < 0.5  # stale_fraction 0.3 of 90 forks
    clean = prefix == 0
    np.testing.assert_allclose(loaded["fork_action"][:, :, 0][clean],
                               np.clip(loaded["label"][:, ::every], -1, 1)[clean], atol=1e-6)
    # Re-simulate episode 0 of shard 0 from its reset: the executed actions up to t, then fork f's actions.
    env = data.make_env(cfg)
    key = jax.random.split(data.shard_key(cfg.seed, 0), cfg.shard_size)[0]
    state = env.reset(jax.random.split(key, 3)[0])

    @jax.jit
    def resimulate(executed, t, fork_actions):
        """The observations of the fork at step t: the state after the first t executed actions (the later ones
        leave it unchanged: one program for every t), then the fork's own actions from there."""
        def commit(s, step):
            i, a = step
            return jax.tree.map(lambda new, old: jnp.where(i < t, new, old), env.step(s, a), s), None

        def fork(s, a):
            s = env.step(s, a)
            return s, s.obs

        at_t, _ = jax.lax.scan(commit, state, (jnp.arange(executed.shape[0]), executed))
        return jax.lax.scan(fork, at_t, fork_actions)[1]

    kicked = int(loaded["disturb_time"][0])
    for f in (0, 3, 9) if kicked < 0 else (max(0, kicked // every - 1), kicked // every):
        fork_obs = resimulate(jnp.asarray(loaded["action"][0]), every * f, jnp.asarray(loaded["fork_action"][0, f]))
        np.testing.assert_allclose(fork_obs, loaded["fork_obs"][0, f, 1:], atol=1e-5)
    with pytest.raises(ValueError, match=r"stale_max must lie in \[1, fork_horizon - fork_every\] = \[1, 20\]"):
        data.DataConfig(task="push", episodes=1, out=cfg.out, stale_max=21)
    with pytest.raises(ValueError, match="recipe must be one of"):
        data.DataConfig(task="push", episodes=1, out=cfg.out, recipe="windows")


@pytest.mark.slow
def test_calm_forks_drop_only_the_episodes_future_kick(tmp_path):
    """fork_disturb "off": the main trajectory is bitwise the inherited recipe's, a fork whose window holds the
    episode's kick (fork step t <= kick < t + H) departs from its inherited twin first at observation
    kick - t + 1, and every other fork (kick before it, or after its window) is bitwise unchanged."""
    short = {"episode_length": 24, "disturb_window": (5, 20), "disturb_prob": 1.0}

    def make(mode):
        cfg = data.DataConfig(task="push", episodes=8, out=str(tmp_path / mode), shard_size=8, seed=3,
                              task_overrides=short, fork_horizon=8, fork_every=4, stale_fraction=0.0,
                              stale_max=4, fork_disturb=mode)
        data.generate(cfg, progress=False)
        return data.load(cfg.out)

    inherit, calm = make("inherit"), make("off")
    for key in data.ARRAY_KEYS:
        np.testing.assert_array_equal(inherit[key], calm[key])
    kick = inherit["disturb_time"][:, None]  # [E, 1]
    t = 4 * np.arange(inherit["fork_obs"].shape[1])[None]  # [1, F]
    inside = (t <= kick) & (kick < t + 8)
    differs = np.any(inherit["fork_obs"] != calm["fork_obs"], axis=-1)  # [E, F, H + 1]
    np.testing.assert_array_equal(differs.any(-1), inside)
    first = differs.argmax(-1)
    np.testing.assert_array_equal(first[inside], np.broadcast_to(kick - t + 1, inside.shape)[inside])
    # fork_kick records the kick's fork step where it fires inside the fork, -1 elsewhere (calm forks: none)
    np.testing.assert_array_equal(inherit["fork_kick"], np.where(inside, kick - t, -1))
    np.testing.assert_array_equal(calm["fork_kick"], -1)
    assert inside.sum() >= 8  # every episode is kicked inside the 24 steps: some forks see it
    with pytest.raises(ValueError, match="fork_disturb must be one of"):
        data.DataConfig(task="push", episodes=1, out=str(tmp_path), fork_disturb="never")


def test_fork_kicks_fire_in_the_first_steps_of_a_fork_and_leave_the_rest_unchanged(tmp_path):
    """fork_kick_prob: with the episode's own disturbances off, a fork with a kick of its own departs from the
    kick-free fork (same key) first at observation k + 1 for its kick step k < fork_kick_within; forks without
    one, the main trajectory and every fork's start are bitwise unchanged; about fork_kick_prob of the forks
    are kicked."""
    short = {"episode_length": 24, "disturb_window": (5, 20)}

    def make(p, name):
        cfg = data.DataConfig(task="push", episodes=8, out=str(tmp_path / name), shard_size=8, seed=1,
                              task_overrides=short, disturb=False, fork_horizon=16, fork_kick_prob=p,
                              fork_kick_within=5, stale_fraction=0.0)
        data.generate(cfg, progress=False)
        return data.load(cfg.out)

    calm, half = make(0.0, "calm"), make(0.5, "half")
    for key in data.ARRAY_KEYS:
        np.testing.assert_array_equal(calm[key], half[key])
    np.testing.assert_array_equal(calm["fork_obs"][:, :, 0], half["fork_obs"][:, :, 0])
    # The first observation index where a fork departs from its calm twin (H + 1: never).
    differs = np.any(calm["fork_obs"] != half["fork_obs"], axis=-1)
    first = np.where(differs.any(-1), differs.argmax(-1), calm["fork_obs"].shape[2])
    own = first <= calm["fork_obs"].shape[2] - 1
    assert np.all((first[own] >= 1) & (first[own] <= 5)), first
    assert len(set(np.unique(first[own]))) >= 3  # kick steps spread over 0..4
    assert 0.25 < own.mean() < 0.75  # fork_kick_prob 0.5 of 48 forks
    np.testing.assert_array_equal(half["fork_kick"], np.where(own, first - 1, -1))
    with pytest.raises(ValueError, match=r"fork_kick_within must lie in \[1, fork_horizon\] = \[1, 24\]"):
        data.DataConfig(task="push", episodes=1, out=str(tmp_path), fork_kick_within=25)
    with pytest.raises(ValueError, match="fork_kick_prob"):
        data.DataConfig(task="push", episodes=1, out=str(tmp_path), fork_kick_prob=1.5)


def test_observed_windows_commit_the_earlier_plan_and_reveal_their_kick():
    """observe_fraction 1: every fork after the first commits o ~ U{1..stale_max} actions of the earlier plan
    (recorded as fork_observed and fork_prefix); with observe_kick_prob 1 a fork with an observed slot
    (o >= observe_stride) departs from its kick-free twin (same key, same plan) first at an observation
    j <= observe_stride * floor(o / observe_stride), the last observed slot, and a fork with o < observe_stride
    is its twin (to float rounding)."""
    import jax
    import jax.numpy as jnp

    def forks(p):
        cfg = data.DataConfig(task="push", episodes=1, out="unused", disturb=False, fork_horizon=16, fork_every=4,
                              stale_fraction=0.0, stale_max=8, stale_noise=0.0, observe_fraction=1.0,
                              observe_kick_prob=p, task_overrides={"episode_length": 24, "disturb_window": (5, 20)})
        env = data.make_env(cfg)
        return env, data.make_forks(env, registry.get_expert(env), cfg)

    (env, calm), (_, kicked) = forks(0.0), forks(1.0)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)  # one program for the three steps (eager, each step compiled its physics again)
    for _ in range(3):  # a fork at step > 0 has an earlier plan to commit
        state = step(state, jnp.zeros(env.action_size))
    plan = jax.random.uniform(jax.random.PRNGKey(1), calm.init.shape, minval=-0.5, maxval=0.5)
    keys = jax.random.split(jax.random.PRNGKey(2), 48)
    run = lambda f: jax.jit(jax.vmap(lambda k: f.run(state, plan, k)))(keys)  # noqa: E731
    (a0, r0), (a1, r1) = run(calm), run(kicked)
    o = np.asarray(r0["fork_observed"])
    np.testing.assert_array_equal(o, r1["fork_observed"])
    np.testing.assert_array_equal(o, r0["fork_prefix"])
    assert o.min() >= 1 and o.max() <= 8 and len(set(o.tolist())) == 8
    earlier = np.roll(np.asarray(plan), -4, axis=0)
    for i, n in enumerate(o):
        np.testing.assert_array_equal(np.asarray(a0[i, :n]), earlier[:n])
        np.testing.assert_array_equal(np.asarray(a1[i, :n]), earlier[:n])  # the kick never changes the prefix
    # a kick moves the state by far more than the two programs' float rounding (fast-compile flags in tests)
    differs = np.abs(np.asarray(r0["fork_obs"]) - np.asarray(r1["fork_obs"])).max(-1) > 1e-3  # [keys, H + 1]
    revealed = 4 * (o // 4)
    np.testing.assert_array_equal(differs.any(-1), revealed > 0)
    first = differs.argmax(-1)
    assert np.all((first[revealed > 0] >= 1) & (first[revealed > 0] <= revealed[revealed > 0]))
    np.testing.assert_array_equal(r1["fork_kick"][revealed > 0], first[revealed > 0] - 1)
    np.testing.assert_array_equal(r1["fork_kick"][revealed == 0], -1)
    with pytest.raises(ValueError, match="stale_fraction \\+ observe_fraction must be at most 1"):
        data.DataConfig(task="push", episodes=1, out="x", stale_fraction=0.6, observe_fraction=0.5)


def test_calm_prefix_is_the_kick_free_expert_plan():
    """observe_prefix "calm": an observed window commits the expert's plan from the fork's start made without
    the kick. Without kicks the window is then the plain expert fork (the same actions and states as a fork
    that is no observed window, to float rounding); with a kick that a slot reveals, the prefix is unchanged by
    it, the fork departs from its kick-free twin first at observation fork_kick + 1, and fork_kick < the last
    observed slot's offset."""
    import jax
    import jax.numpy as jnp

    def forks(fraction, p, prefix="calm"):
        cfg = data.DataConfig(task="push", episodes=1, out="unused", disturb=False, fork_horizon=16, fork_every=4,
                              stale_fraction=0.0, stale_max=8, stale_noise=0.0, observe_fraction=fraction,
                              observe_kick_prob=p, observe_prefix=prefix,
                              task_overrides={"episode_length": 24, "disturb_window": (5, 20)})
        env = data.make_env(cfg)
        return env, data.make_forks(env, registry.get_expert(env), cfg)

    (env, plain), (_, calm), (_, kicked) = forks(0.0, 0.0, "stale"), forks(1.0, 0.0), forks(1.0, 1.0)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(3):
        state = step(state, jnp.zeros(env.action_size))
    plan = jax.random.uniform(jax.random.PRNGKey(1), plain.init.shape, minval=-0.5, maxval=0.5)
    keys = jax.random.split(jax.random.PRNGKey(2), 32)
    run = lambda f: jax.jit(jax.vmap(lambda k: f.run(state, plan, k)))(keys)  # noqa: E731
    (a_plain, r_plain), (a_calm, r_calm), (a_kick, r_kick) = run(plain), run(calm), run(kicked)
    o = np.asarray(r_calm["fork_observed"])
    assert o.min() >= 1 and len(set(o.tolist())) >= 6
    np.testing.assert_array_equal(r_plain["fork_observed"], 0)
    np.testing.assert_allclose(a_calm, a_plain, atol=1e-6)
    np.testing.assert_allclose(r_calm["fork_obs"], r_plain["fork_obs"], atol=1e-5)
    assert np.abs(np.asarray(a_calm)[:, :8] - np.roll(np.asarray(plan), -4, axis=0)[None, :8]).max() > 0.1
    for i, n in enumerate(o):
        np.testing.assert_allclose(a_kick[i, :n], a_calm[i, :n], atol=1e-6)  # the kick never changes the prefix
    revealed = 4 * (o // 4)
    k = np.asarray(r_kick["fork_kick"])
    np.testing.assert_array_equal(k[revealed == 0], -1)
    assert np.all((k[revealed > 0] >= 0) & (k[revealed > 0] < revealed[revealed > 0]))
    differs = np.abs(np.asarray(r_calm["fork_obs"]) - np.asarray(r_kick["fork_obs"])).max(-1) > 1e-3
    np.testing.assert_array_equal(differs.argmax(-1)[revealed > 0], k[revealed > 0] + 1)
    # stale-prefix forks keep the earlier plan beside calm-prefix observed windows
    cfg = data.DataConfig(task="push", episodes=1, out="unused", disturb=False, fork_horizon=16, fork_every=4,
                          stale_fraction=0.5, stale_max=8, stale_noise=0.0, observe_fraction=0.5,
                          observe_kick_prob=0.0, observe_prefix="calm",
                          task_overrides={"episode_length": 24, "disturb_window": (5, 20)})
    mixed = data.make_forks(env, registry.get_expert(env), cfg)
    a_mixed, r_mixed = run(mixed)
    n, o = np.asarray(r_mixed["fork_prefix"]), np.asarray(r_mixed["fork_observed"])
    stale = (n > 0) & (o == 0)
    assert stale.sum() >= 5 and (o > 0).sum() >= 5
    earlier = np.roll(np.asarray(plan), -4, axis=0)
    for i in np.flatnonzero(stale):
        np.testing.assert_array_equal(np.asarray(a_mixed[i, : n[i]]), earlier[: n[i]])
    for i in np.flatnonzero(o > 0):
        np.testing.assert_allclose(a_mixed[i], a_plain[i], atol=1e-6)
    with pytest.raises(ValueError, match="observe_prefix must be one of"):
        data.DataConfig(task="push", episodes=1, out="x", observe_prefix="fresh")
    with pytest.raises(ValueError, match="'stale' unless observe_fraction > 0"):
        data.DataConfig(task="push", episodes=1, out="x", observe_prefix="calm")
