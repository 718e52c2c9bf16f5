"""push_sequence: push the puck to goal A, then to goal B (long horizon, 400 steps).

Same scene, physics and timing as ``push`` (20 Hz control, 0.05 s per step;
see ``sim.push``) with two goal markers (``assets/push_sequence.xml``). A stage
machine lives in the state: ``stage`` (0/1) becomes 1 the first time the puck
centre is within ``goal_radius`` of goal A and then stays 1; success is latched
the first time the puck is within ``goal_radius`` of goal B while in stage 1,
so both goals must be reached in order. The stage is the last observation
coordinate and a metric, so a Markov policy knows which goal is active.

Episode: puck, goal A and goal B uniform in [-0.3, 0.3]^2 with A at least
0.3 m from the puck and B at least 0.3 m from A. 400 control steps (20 s): the
expert needs ~100, so open-loop drift over the long horizon, not time, is what
makes the task hard. Disturbance (default probability 0.5): a 0.5 m/s kick on
the puck at a step drawn from [15, 80): the expert reaches B at step ~85
(median), so most kicks land mid-task, on either leg.

Observation [9]: pusher xy, puck xy, pusher velocity, puck velocity, stage.
Action [2]: pusher target velocity / max_speed. Condition [4]: goal A xy, goal B xy.
Latent: positions / 0.5 m, velocities / 0.5 m/s, stage -> 2 * stage - 1.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sim import sampling
from sim.push import Push


@dataclasses.dataclass(frozen=True)
class PushSequenceConfig:
    """Configuration of push_sequence (units: m, m/s, s, control steps)."""

    episode_length: int = 400
    physics_dt: float = 0.01
    substeps: int = 5
    max_speed: float = 0.5
    goal_radius: float = 0.06
    spawn_half_width: float = 0.3
    min_goal_distance: float = 0.3  # puck-A and A-B initial distances
    disturb_prob: float = 0.5
    disturb_magnitude: float = 0.5
    disturb_window: tuple[int, int] = (15, 80)


class PushSequence(Push):
    """Push the puck through goal A, then into goal B."""

    name = "push_sequence"
    xml_file = "push_sequence.xml"
    obs_extra_names = ("stage",)

    @staticmethod
    def default_config() -> PushSequenceConfig:
        return PushSequenceConfig()

    def _sample_initial(self, key):
        objects_key, a_key, b_key = jax.random.split(key, 3)
        pusher, puck = self._sample_objects(objects_key)
        cfg = self._config
        goal_a = sampling.sample_away_from(
            a_key, cfg.spawn_half_width, [puck], [cfg.min_goal_distance]
        )
        goal_b = sampling.sample_away_from(
            b_key, cfg.spawn_half_width, [goal_a], [cfg.min_goal_distance]
        )
        task_info = {"goal_a": goal_a, "goal_b": goal_b, "stage": jnp.zeros((), jnp.float32)}
        return jnp.concatenate([pusher, puck]), jnp.zeros(4), task_info

    def _condition_from_info(self, info: dict) -> jax.Array:
        return jnp.concatenate([info["goal_a"], info["goal_b"]])

    def _obs_extras(self, info: dict) -> jax.Array:
        return info["stage"][None]

    def _advance_info(self, info: dict, qpos: jax.Array, substep_signals: jax.Array) -> dict:
        reached_a = jnp.linalg.norm(qpos[2:4] - info["goal_a"]) <= self._config.goal_radius
        return {**info, "stage": jnp.maximum(info["stage"], reached_a.astype(jnp.float32))}

    @staticmethod
    def stage(obs: jax.Array) -> jax.Array:
        return obs[..., 8]

    def success_now(self, obs, condition):
        return (self.stage(obs) > 0.5) & self._in_goal(obs, condition[..., 2:4])

    def _active_goal(self, obs: jax.Array, condition: jax.Array) -> jax.Array:
        return jnp.where(self.stage(obs) > 0.5, condition[2:4], condition[0:2])

    def _reward(self, obs, condition):
        distance = jnp.linalg.norm(self.puck_position(obs) - self._active_goal(obs, condition))
        return self.stage(obs) - distance

    def _task_metrics(self, obs, info):
        goal = self._active_goal(obs, self._condition_from_info(info))
        return {"stage": info["stage"], "distance": jnp.linalg.norm(self.puck_position(obs) - goal)}
