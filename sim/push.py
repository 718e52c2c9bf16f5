"""push: a planar pusher pushes a puck into a goal region.

Scene (``assets/push.xml``): a 1 m x 1 m table; a velocity-servoed spherical
pusher tip (radius 3 cm) and a spherical puck (radius 4 cm) each move on two
slide joints. The puck's sliding friction is viscous damping with time
constant 0.5 s, so a puck moving at v coasts 0.5 s x v before it stops. The
only contact pair is pusher-puck (frictionless: the force acts along the line
of centres, so pushing is unstable without feedback). The puck is held by a low
rim at |x|, |y| <= 0.42 m that the overhead pusher reaches over (pusher centre
|x|, |y| <= 0.47 m), so the pusher can always get behind the puck.

Timing: physics timestep 0.01 s, 5 substeps -> 20 Hz control (dt = 0.05 s),
150 control steps (7.5 s). The pusher's top speed is 0.5 m/s, so during an
8-action inference delay (0.4 s) the pusher moves up to 0.2 m and a puck
kicked at 0.5 m/s drifts 0.14 m (0.25 m before it stops): a real handicap.

Episode: puck and goal uniform in [-0.3, 0.3]^2 at least 0.3 m apart; pusher
uniform in [-0.4, 0.4]^2 clear of the puck. Disturbance (default probability
0.5): a 0.5 m/s velocity kick in a uniformly random direction on the puck at a
step drawn from [15, 45) (0.75-2.25 s). The scripted expert first reaches the
goal at step ~45 (median), so ~85 % of kicks land while the puck is still in
transit; the remaining 105 steps leave slack for slower learned policies.
Success: puck centre within ``goal_radius`` (10 cm) of the goal centre at any
step (latched).

Observation [8]: pusher xy, puck xy, pusher velocity, puck velocity (m, m/s).
Action [2]: pusher target velocity / max_speed, clipped to [-1, 1].
Condition [2]: goal xy. Latent: positions / 0.5 m, velocities / 0.5 m/s.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sim import sampling, validation
from sim.encoder import AffineEncoder
from sim.env import MjxTask, set_marker_radius

POSITION_SCALE = 0.5  # table half-width, m
VELOCITY_SCALE = 0.5  # pusher top speed, m/s (kicked pucks reach ~1.5x)


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Configuration of the push task (units: m, m/s, s, control steps)."""

    episode_length: int = 150
    physics_dt: float = 0.01
    substeps: int = 5
    max_speed: float = 0.5  # pusher speed at |action| = 1
    # 10 cm (first 6 cm): learned chunked policies reached only 25% at 6 cm; the expert's
    # demonstrations aim at the goal centre and do not depend on this radius.
    goal_radius: float = 0.1
    spawn_half_width: float = 0.3  # puck and goal positions
    min_goal_distance: float = 0.3  # initial puck-goal distance
    disturb_prob: float = 0.5
    disturb_magnitude: float = 0.5  # kick speed added to the puck
    disturb_window: tuple[int, int] = (15, 45)


class Push(MjxTask):
    """Push a puck into a goal region with a velocity-controlled point pusher."""

    name = "push"
    xml_file = "push.xml"
    kick_dofs = (2, 3)  # puck x, y velocity

    @staticmethod
    def default_config() -> PushConfig:
        return PushConfig()

    def _validate(self, config) -> None:
        validation.check_positive("max_speed", config.max_speed)
        validation.check_positive("goal_radius", config.goal_radius)
        validation.check_range("spawn_half_width", config.spawn_half_width, 0.05, 0.36)
        validation.check_range("min_goal_distance", config.min_goal_distance, 0.0, 0.4)

    def _configure_model(self, mj_model) -> None:
        # Goal markers are drawn at the configured success radius.
        set_marker_radius(mj_model, self._config.goal_radius)

    def _default_encoder(self) -> AffineEncoder:
        n = self.observation_size
        scale = [POSITION_SCALE] * 4 + [VELOCITY_SCALE] * 4 + [0.5] * (n - 8)
        offset = [0.0] * 8 + [0.5] * (n - 8)  # flags 0/1 -> -1/+1
        return AffineEncoder(offset, scale, self.observation_names)

    @property
    def pusher_radius(self) -> float:
        return self.body_radius("pusher")

    @property
    def puck_radius(self) -> float:
        return self.body_radius("puck")

    def _ctrl(self, action: jax.Array) -> jax.Array:
        return action * self._config.max_speed

    def _sample_objects(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Initial pusher and puck positions, each [2]."""
        puck_key, pusher_key = jax.random.split(key)
        puck = sampling.uniform_box(puck_key, self._config.spawn_half_width)
        clearance = self.pusher_radius + self.puck_radius + 0.05
        pusher = sampling.sample_away_from(pusher_key, 0.4, [puck], [clearance])
        return pusher, puck

    def _sample_initial(self, key):
        objects_key, goal_key = jax.random.split(key)
        pusher, puck = self._sample_objects(objects_key)
        cfg = self._config
        goal = sampling.sample_away_from(
            goal_key, cfg.spawn_half_width, [puck], [cfg.min_goal_distance]
        )
        qpos = jnp.concatenate([pusher, puck])
        return qpos, jnp.zeros(4), {"goal": goal}

    def _condition_from_info(self, info: dict) -> jax.Array:
        return info["goal"]

    @staticmethod
    def puck_position(obs: jax.Array) -> jax.Array:
        return obs[..., 2:4]

    def _in_goal(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.linalg.norm(self.puck_position(obs) - goal, axis=-1) <= self._config.goal_radius

    def success_now(self, obs, condition):
        return self._in_goal(obs, condition[..., 0:2])

    def _reward(self, obs, condition):
        return -jnp.linalg.norm(self.puck_position(obs) - condition[0:2])

    def _task_metrics(self, obs, info):
        return {"distance": jnp.linalg.norm(self.puck_position(obs) - info["goal"])}
