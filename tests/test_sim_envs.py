"""Behaviour of every sim task under jit(vmap): shapes, numerics, experts, disturbances, contacts.

Each task compiles three programs once (module-scoped fixtures): the batched
reset, a 500-step open-loop scan of the batched step, and a batched expert
episode; every test below reuses them. Those MJX compiles are most of the
suite's sim time, so the per-task tests are in the slow tier; the fast tier
keeps the tasks' configs, encoders and data (tests/test_sim_config.py,
tests/test_sim_data.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim import registry
from sim.disturbance import NO_DISTURBANCE
from sim.rollout import rollout

BATCH = 64
OPEN_LOOP_STEPS = 500
UNDISTURBED_BAR = 0.95
DISTURBED_BAR = 0.90  # measured 100 % on 256 episodes (results/sim/experts.json)


class Compiled:
    """One task with disturbances in every episode, and its compiled programs."""

    def __init__(self, name: str):
        self.env = registry.load(name, {"disturb_prob": 1.0})
        env = self.env
        self.reset = jax.jit(jax.vmap(env.reset))
        batched_step = jax.vmap(env.step)

        def open_loop(states, actions):
            def body(states, action):
                states = batched_step(states, action)
                return states, (states.obs, states.done, states.metrics["success"])

            return jax.lax.scan(body, states, actions)

        self.open_loop = jax.jit(open_loop)
        expert = registry.get_expert(env)

        def episode(key, disturbed):
            state = env.reset(key)
            kick = jnp.where(disturbed, state.info["disturb_time"], NO_DISTURBANCE)
            state = state.replace(info={**state.info, "disturb_time": kick})
            records = rollout(env, expert, state)
            return records["obs"], records["success"], kick

        self.episode = jax.jit(jax.vmap(episode))
        self._expert_runs = None
        self._random_run = None

    def keys(self, seed: int = 0) -> jax.Array:
        return jax.random.split(jax.random.PRNGKey(seed), BATCH)

    def run_expert(self, disturbed: bool):
        """Expert on the 64 seeded episodes, with or without their disturbances."""
        return tuple(map(np.asarray, self.episode(self.keys(), jnp.full((BATCH,), disturbed))))

    def random_run(self):
        """(reset states, actions, open-loop output) of the 64 seeded resets under random actions beyond [-1, 1]
        (the step must clip them), computed once for the tests that read it."""
        if self._random_run is None:
            states = self.reset(self.keys())
            shape = (OPEN_LOOP_STEPS, BATCH, self.env.action_size)
            actions = jax.random.uniform(jax.random.PRNGKey(2), shape, minval=-1.5, maxval=1.5)
            self._random_run = states, actions, self.open_loop(states, actions)
        return self._random_run

    def expert_runs(self):
        """(obs, success, kick): undisturbed runs followed by the disturbed ones, [2 * 64, ...].

        The two halves are separate calls, so each episode sits at the same
        batch position in both: XLA's CPU vectorisation may round differently
        at different positions, and the comparison must be bitwise.
        """
        if self._expert_runs is None:
            clean, kicked = self.run_expert(False), self.run_expert(True)
            self._expert_runs = tuple(
                np.concatenate(pair) for pair in zip(clean, kicked, strict=True)
            )
        return self._expert_runs


@pytest.fixture(scope="module", params=registry.ALL)
def task(request) -> Compiled:
    return Compiled(request.param)


def _states_with(task: Compiled, qpos: np.ndarray, qvel: np.ndarray):
    """Batched reset states with positions/velocities replaced and no disturbance."""
    states = task.reset(task.keys(1))
    data = states.data.replace(
        qpos=jnp.broadcast_to(jnp.asarray(qpos, jnp.float32), states.data.qpos.shape),
        qvel=jnp.broadcast_to(jnp.asarray(qvel, jnp.float32), states.data.qvel.shape),
    )
    info = {**states.info, "disturb_time": jnp.full((BATCH,), NO_DISTURBANCE, jnp.int32)}
    return states.replace(data=data, info=info)


@pytest.mark.slow
def test_reset_and_step_shapes_and_no_nan(task: Compiled):
    env = task.env
    states, actions, (final, (obs, done, success)) = task.random_run()
    assert states.obs.shape == (BATCH, env.observation_size) and states.obs.dtype == jnp.float32
    assert jax.vmap(env.condition)(states).shape == (BATCH, env.condition_size)
    assert states.reward.shape == (BATCH,) and states.done.shape == (BATCH,)
    assert states.info["step"].dtype == jnp.int32 and np.all(np.asarray(states.info["step"]) == 0)
    assert set(states.info) >= {"step", "rng", "disturb_time", "disturb_velocity"}
    assert states.info["disturb_time"].dtype == jnp.int32
    assert "success" in states.metrics and np.all(np.asarray(states.metrics["success"]) == 0.0)
    assert actions.shape == (OPEN_LOOP_STEPS, BATCH, env.action_size)  # in [-1.5, 1.5]: the step must clip
    obs = np.asarray(obs)
    assert obs.shape == (OPEN_LOOP_STEPS, BATCH, env.observation_size)
    assert np.all(np.isfinite(obs)), "NaN/inf in observations"
    assert np.all(np.isfinite(np.asarray(final.reward)))
    assert np.all(np.abs(obs[..., : env.mj_model.nq]) <= 0.5), "bodies left the table"
    assert np.all(np.asarray(final.info["step"]) == OPEN_LOOP_STEPS)
    done = np.asarray(done)
    assert np.all(done[: env.episode_length - 1] == 0) and np.all(
        done[env.episode_length - 1 :] == 1
    )
    success = np.asarray(success)
    assert np.all(np.diff(success, axis=0) >= 0), "success must be latched"
    assert np.allclose(np.asarray(env.decode(env.encode(obs))), obs, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_reset_without_forward_changes_no_trajectory(task: Compiled):
    """`reset` skips `mjx.forward` (sim/env.py): the first step recomputes what it would derive, so
    a trajectory from the reset state equals, bitwise, one from the state forwarded first."""
    from mujoco import mjx

    # The random open loop of the seeded resets (computed once: test_reset_and_step_shapes_and_no_nan reads it
    # too), and the same actions from those states forwarded first, at the same batch positions.
    states, actions, (end_a, (obs_a, _, succ_a)) = task.random_run()
    forwarded = states.replace(data=jax.jit(jax.vmap(lambda d: mjx.forward(task.env.mjx_model, d)))(states.data))
    assert not np.array_equal(np.asarray(forwarded.data.xpos), np.asarray(states.data.xpos))  # forward did work
    end_b, (obs_b, _, succ_b) = task.open_loop(forwarded, actions)
    np.testing.assert_array_equal(np.asarray(obs_a), np.asarray(obs_b))
    np.testing.assert_array_equal(np.asarray(succ_a), np.asarray(succ_b))
    for field in ("qpos", "qvel", "qacc", "xpos", "efc_force", "qacc_warmstart"):
        np.testing.assert_array_equal(np.asarray(getattr(end_a.data, field)), np.asarray(getattr(end_b.data, field)))


@pytest.mark.slow
def test_expert_meets_bar(task: Compiled):
    obs, success, kick = task.expert_runs()
    final = success[:, -1] > 0.5
    undisturbed, disturbed = final[:BATCH].mean(), final[BATCH:].mean()
    assert undisturbed >= UNDISTURBED_BAR, f"{task.env.name}: undisturbed success {undisturbed:.3f}"
    if task.env.action_size > 0:  # ball_collision: a kick may legitimately prevent the collision
        assert disturbed >= DISTURBED_BAR, f"{task.env.name}: disturbed success {disturbed:.3f}"
    assert np.all(kick[:BATCH] == NO_DISTURBANCE) and np.all(kick[BATCH:] >= 0)


@pytest.mark.slow
def test_disturbance_changes_trajectory_exactly_at_its_time(task: Compiled):
    obs, _, kick = task.expert_runs()
    clean, kicked = obs[:BATCH], obs[BATCH:]
    start, end = task.env.config.disturb_window
    for e in range(BATCH):
        t = int(kick[BATCH + e])
        assert start <= t < end
        # obs[t] is observed before the kick; obs[t + 1] after the step that applies it.
        np.testing.assert_array_equal(clean[e, : t + 1], kicked[e, : t + 1])
        jump = np.abs(clean[e, t + 1] - kicked[e, t + 1]).max()
        assert jump > 1e-3, f"episode {e}: kick at {t} did not change obs[{t + 1}] ({jump})"


@pytest.mark.slow
def test_same_key_same_trajectory_bitwise(task: Compiled):
    obs, success, _ = task.expert_runs()
    again_obs, again_success, _ = task.run_expert(True)
    np.testing.assert_array_equal(again_obs, obs[BATCH:])
    np.testing.assert_array_equal(again_success, success[BATCH:])
    first, second = task.reset(task.keys(3)), task.reset(task.keys(3))
    np.testing.assert_array_equal(np.asarray(first.obs), np.asarray(second.obs))
    different = task.reset(task.keys(4))
    assert not np.array_equal(np.asarray(first.obs), np.asarray(different.obs))


@pytest.mark.slow
def test_agent_contact_moves_object(task: Compiled):
    """The tool driven into a resting object (contact at ~x = -0.1) pushes it along +x."""
    env = task.env
    if env.action_size == 0:
        pytest.skip("no agent")
    states = _states_with(task, [-0.25, 0.0, 0.0, 0.0], np.zeros(4))
    # Every episode starts from this state, so the four action sequences take two calls of the compiled program:
    # the first half of the batch pushes along +x at 0.6 (call a) or stays idle (call b); the second half pushes
    # at 1 (a) or at 6 (b), the same episodes at the same batch positions in both calls.
    half = BATCH // 2
    actions_a, actions_b = np.zeros((2, OPEN_LOOP_STEPS, BATCH, 2), np.float32)
    actions_a[:40, :half, 0], actions_a[:40, half:, 0], actions_b[:40, half:, 0] = 0.6, 1.0, 6.0
    (_, (obs_a, _, _)), (_, (obs_b, _, _)) = (task.open_loop(states, jnp.asarray(x)) for x in (actions_a, actions_b))
    obs, idle = np.asarray(obs_a)[:, :half], np.asarray(obs_b)[:, :half]
    assert obs[39, 0, 2] > 0.05, f"object did not move: x = {obs[39, 0, 2]:.4f}"
    assert abs(obs[39, 0, 3]) < 1e-3, "head-on push must not move the object sideways"
    assert np.abs(idle[:, 0, 2:4]).max() < 1e-6, "object moved without contact"
    # Clipping: an action of 6 is executed as 1, so it matches an action of 1.
    big, one = np.asarray(obs_b)[:, half:], np.asarray(obs_a)[:, half:]
    np.testing.assert_array_equal(big, one)


@pytest.mark.slow
def test_ball_collision_changes_velocities(task: Compiled):
    """At the first ball-ball contact both velocities jump and momentum is (nearly) conserved."""
    if task.env.name != "ball_collision":
        pytest.skip("ball-ball contacts exist only in ball_collision")
    obs, success, _ = task.expert_runs()
    checked = 0
    for e in range(BATCH):
        contact = int(np.argmax(success[e] > 0.5))  # obs index right after the first contact
        if success[e, -1] < 0.5:
            continue
        # Compare two steps before with two steps after: the contact lasts ~0.06 s.
        before, after = obs[e, contact - 2], obs[e, min(contact + 2, obs.shape[1] - 1)]
        dv1, dv2 = after[4:6] - before[4:6], after[6:8] - before[6:8]
        assert np.linalg.norm(dv1) > 0.02 and np.linalg.norm(dv2) > 0.02, (
            f"episode {e}: no velocity change"
        )
        assert np.linalg.norm(dv1 + dv2) < 0.25 * max(np.linalg.norm(dv1), np.linalg.norm(dv2)), (
            f"episode {e}: momentum not conserved in the collision"
        )
        checked += 1
    assert checked >= 0.95 * BATCH


def test_importing_the_tasks_prints_nothing():
    # MJX prints "Failed to import warp" when its optional Warp backend is absent (sim.mjx_import drops
    # that notice); a fresh interpreter importing every task, as `fbfm eval` does, writes no stdout.
    import os
    import subprocess
    import sys

    code = "from sim import registry\nfor name in registry.ALL: registry.load(name)\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.stdout == "", out.stdout


def test_rescheduled_kick_fires_within_its_window_at_the_given_magnitude():
    """disturbance.rescheduled: at prob 1 every kick lands in [step, step + within) with |v| = magnitude and the
    direction kick_velocity draws from the same key's third part; at prob 0 the info is bitwise unchanged."""
    from sim import disturbance

    info = {"step": jnp.int32(17), "disturb_time": jnp.int32(NO_DISTURBANCE),
            "disturb_velocity": jnp.zeros(2, jnp.float32)}
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    kicked = jax.vmap(lambda k: disturbance.rescheduled(info, k, 5, 0.35))(keys)
    times = np.asarray(kicked["disturb_time"])
    assert times.dtype == np.int32 and set(np.unique(times)) == set(range(17, 22))
    np.testing.assert_allclose(np.linalg.norm(kicked["disturb_velocity"], axis=-1), 0.35, rtol=1e-6)
    third = jax.vmap(lambda k: jax.random.split(k, 3)[2])(keys)
    drawn = jax.vmap(lambda k: disturbance.kick_velocity(k, 0.35))(third)
    np.testing.assert_array_equal(kicked["disturb_velocity"], drawn)
    calm = jax.vmap(lambda k: disturbance.rescheduled(info, k, 5, 0.35, prob=0.0))(keys)
    assert np.all(np.asarray(calm["disturb_time"]) == NO_DISTURBANCE)
    assert not np.any(np.asarray(calm["disturb_velocity"]))


def test_chunked_planner_of_one_action_is_the_expert():
    """benchmarks.measure_experts' chunked planner: with one action per chunk and no delay it executes the
    expert's closed loop exactly (its kick-blind copy only simulates, it never acts), so the latched success
    equals the expert rollout's bitwise, kicked episodes included."""
    from benchmarks.measure_experts import make_chunked_evaluator, make_evaluator

    env = registry.load("ball_stop", {"episode_length": 30, "disturb_prob": 1.0, "disturb_window": (3, 10)})
    keys = jax.random.split(jax.random.PRNGKey(4), 6)
    disturbed = jnp.array([False, True] * 3)
    expert, _ = make_evaluator(env)(keys, disturbed, jnp.zeros(6, bool))
    planned = make_chunked_evaluator(env, 1, 0)(keys, disturbed)
    np.testing.assert_array_equal(np.asarray(planned), np.asarray(expert))
