"""ball_stop: catch a rolling ball with a paddle and bring it to rest inside a zone.

A planar analogue of a robot-arm ball-stopping trial (``assets/ball_stop.xml``):
a ball (radius 3 cm, Coulomb rolling resistance: a constant 0.2 m/s^2
deceleration, so it rolls v^2 / 0.4 m before stopping) is launched across a
0.76 m x 0.76 m rimmed arena; a velocity-servoed
spherical paddle (radius 5 cm, top speed 1 m/s) must get in front of it, brake
it and leave it at rest in a circular zone. Left alone the ball crosses the
table and stops against the far rim, outside the zone.

Timing: physics timestep 0.01 s, 5 substeps -> 20 Hz control (dt = 0.05 s),
120 control steps (6 s). During an 8-action inference delay (0.4 s) the ball
travels 0.2-0.3 m, a third of the arena: reacting late means missing it.

Episode: launch direction phi uniform on the circle; the ball starts 0.3 m
behind the centre along phi (plus up to 0.15 m sideways) moving along
phi +- 0.3 rad at 0.55-0.8 m/s; the paddle starts 0.3 m ahead of the centre
(plus up to 0.2 m sideways); the zone centre is uniform in [-0.15, 0.15]^2.
Disturbance (default probability 0.5): a 0.35 m/s velocity change in a random
direction of the rolling ball at a step drawn from [5, 25) (0.25-1.25 s, while
it is rolling towards or being caught by the paddle). Success: ball speed below
``stop_speed`` (5 cm/s) while its centre is inside the zone (latched).

Observation [8]: paddle xy, ball xy, paddle velocity, ball velocity (m, m/s).
Action [2]: paddle target velocity / max_speed. Condition [2]: zone centre xy.
Latent: positions / 0.5 m, velocities / 1 m/s.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sim import sampling, validation
from sim.encoder import AffineEncoder
from sim.env import MjxTask, set_marker_radius

POSITION_SCALE = 0.5  # table half-width, m
VELOCITY_SCALE = 1.0  # paddle top speed and fastest launch, m/s


@dataclasses.dataclass(frozen=True)
class BallStopConfig:
    """Configuration of ball_stop (units: m, m/s, s, control steps)."""

    episode_length: int = 120
    physics_dt: float = 0.01
    substeps: int = 5
    max_speed: float = 1.0  # paddle speed at |action| = 1
    # 15 cm (first 10 cm): success only; the expert brakes the ball onto the zone centre.
    zone_radius: float = 0.15
    stop_speed: float = 0.05  # "at rest" threshold
    launch_speed: tuple[float, float] = (0.55, 0.8)
    rolling_decel: float = 0.2  # ball rolling resistance, m/s^2
    disturb_prob: float = 0.5
    disturb_magnitude: float = 0.35
    disturb_window: tuple[int, int] = (5, 25)


def _rotate(vector: jax.Array, angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


class BallStop(MjxTask):
    """Intercept a launched ball and stop it inside a zone."""

    name = "ball_stop"
    xml_file = "ball_stop.xml"
    kick_dofs = (2, 3)  # ball x, y velocity
    rolling_dofs = ((2, 3),)

    @staticmethod
    def default_config() -> BallStopConfig:
        return BallStopConfig()

    def _validate(self, config) -> None:
        validation.check_positive("max_speed", config.max_speed)
        validation.check_positive("zone_radius", config.zone_radius)
        validation.check_positive("stop_speed", config.stop_speed)
        validation.check_nonnegative("rolling_decel", config.rolling_decel)
        low, high = config.launch_speed
        if not 0 < low <= high:
            raise ValueError(
                "launch_speed must be (low, high) with 0 < low <= high; "
                f"got {config.launch_speed!r}"
            )

    def _configure_model(self, mj_model) -> None:
        set_marker_radius(mj_model, self._config.zone_radius)

    def _default_encoder(self) -> AffineEncoder:
        scale = [POSITION_SCALE] * 4 + [VELOCITY_SCALE] * 4
        return AffineEncoder([0.0] * 8, scale, self.observation_names)

    def _ctrl(self, action: jax.Array) -> jax.Array:
        return action * self._config.max_speed

    def _sample_initial(self, key):
        phi_key, side_key, turn_key, speed_key, paddle_key, zone_key = jax.random.split(key, 6)
        phi = jax.random.uniform(phi_key, (), minval=-jnp.pi, maxval=jnp.pi)
        along = jnp.stack([jnp.cos(phi), jnp.sin(phi)])
        across = jnp.stack([-along[1], along[0]])
        ball = -0.3 * along + jax.random.uniform(side_key, (), minval=-0.15, maxval=0.15) * across
        turn = jax.random.uniform(turn_key, (), minval=-0.3, maxval=0.3)
        low, high = self._config.launch_speed
        speed = jax.random.uniform(speed_key, (), minval=low, maxval=high)
        ball_vel = speed * _rotate(along, turn)
        paddle = 0.3 * along + jax.random.uniform(paddle_key, (), minval=-0.2, maxval=0.2) * across
        zone = sampling.uniform_box(zone_key, 0.15)
        qpos = jnp.concatenate([jnp.clip(paddle, -0.42, 0.42), jnp.clip(ball, -0.33, 0.33)])
        qvel = jnp.concatenate([jnp.zeros(2), ball_vel])
        return qpos, qvel, {"zone": zone}

    def _condition_from_info(self, info: dict) -> jax.Array:
        return info["zone"]

    @staticmethod
    def ball_position(obs: jax.Array) -> jax.Array:
        return obs[..., 2:4]

    @staticmethod
    def ball_speed(obs: jax.Array) -> jax.Array:
        return jnp.linalg.norm(obs[..., 6:8], axis=-1)

    def success_now(self, obs, condition):
        inside = (
            jnp.linalg.norm(self.ball_position(obs) - condition[..., 0:2], axis=-1)
            <= self._config.zone_radius
        )
        return inside & (self.ball_speed(obs) < self._config.stop_speed)

    def _reward(self, obs, condition):
        return -jnp.linalg.norm(self.ball_position(obs) - condition[0:2]) - 0.5 * self.ball_speed(
            obs
        )

    def _task_metrics(self, obs, info):
        return {
            "distance": jnp.linalg.norm(self.ball_position(obs) - info["zone"]),
            "ball_speed": self.ball_speed(obs),
        }
