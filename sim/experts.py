"""Scripted experts: jittable feedback controllers on the true state, one per agent task.

All three agent tasks are point pushing: a velocity-controlled spherical tool
moves an object (puck or ball) that only feels the tool along the line of
centres and otherwise coasts, slowed by drag or rolling resistance. The
controller therefore reasons about the object's *rest point*
``r = p + tau * v`` (where it would stop if left alone) and pushes along
``u = unit(target - r)``:

* approach: circle the object at a safe radius until the tool is behind it
  with respect to ``u`` (on the far side from ``u``);
* push: aim slightly inside the object, the push depth proportional to the
  rest-point error, so the object is accelerated (or braked, when ``u``
  points against its motion) until it will come to rest on the target.

The same controller catches the rolling ball in ball_stop (its rest point lies
past the zone, so ``u`` points back against its motion and the tool gets in
front of it and brakes it). Every expert is deterministic in the state and
uses only ``state.obs`` and ``env.condition(state)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from sim.env import MjxTask, State

Expert = Callable[[State], jax.Array]


@dataclasses.dataclass(frozen=True)
class PushGeometry:
    """Physical constants the controller needs (read from the task's model)."""

    contact_distance: float  # tool radius + object radius, m
    tau: float  # object viscous coast time constant mass / damping (0: none), s
    decel: float  # object Coulomb rolling deceleration (0: none), m/s^2
    object_limit: float  # largest |x|, |y| of the object centre, m
    max_speed: float  # tool speed at |action| = 1, m/s


@dataclasses.dataclass(frozen=True)
class PushGains:
    """Controller gains and distances (SI units)."""

    standoff: float = 0.012  # approach point distance beyond contact
    orbit_margin: float = 0.045  # orbit radius beyond contact
    orbit_step: float = 1.0  # radians the orbit target leads the tool
    align_cos: float = 0.94  # cos of the largest angle to push from (~20 deg)
    push_zone: float = 0.03  # enter push mode within contact + this
    push_depth_gain: float = 0.15  # push depth per metre of rest-point error
    max_push_depth: float = 0.02  # m
    max_push_speed: float = 0.25  # no further acceleration above this object speed
    position_gain: float = 10.0  # 1/s
    settle_bias: float = 0.03  # pull of u towards the target when the error is small, m
    deadband: float = 0.02  # rest-point error below which the tool only keeps its distance, m
    urgency_distance: float = 0.0  # error at which the tool moves at full relative speed, m
    min_relative_speed: float = 0.15  # relative speed cap at zero urgency, m/s


def _unit(vector: jax.Array, eps: float = 1e-6) -> jax.Array:
    return vector / jnp.maximum(jnp.linalg.norm(vector), eps)


def _rotate(vector: jax.Array, angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[0] * b[1] - a[1] * b[0]


def push_direction(
    obj: jax.Array, obj_vel: jax.Array, target: jax.Array, geo: PushGeometry, gains: PushGains
) -> tuple[jax.Array, jax.Array]:
    """Direction to push the object in, from its rest-point error.

    Args:
      obj, obj_vel, target: [2] object position, velocity, target position.
    Returns:
      (u [2] unit push direction, rest-point error distance []).
    """
    coast = geo.tau * obj_vel
    if geo.decel > 0:  # static: v |v| / 2a is the Coulomb stopping distance
        coast = coast + obj_vel * jnp.linalg.norm(obj_vel) / (2.0 * geo.decel)
    rest = jnp.clip(obj + coast, -geo.object_limit, geo.object_limit)
    error = target - rest
    # Near zero error the direction of `error` is noise; biasing it towards
    # the target keeps the tool parked behind the object instead of circling.
    u = _unit(error + gains.settle_bias * _unit(target - obj))
    return u, jnp.linalg.norm(error)


def push_velocity(
    tool: jax.Array,
    obj: jax.Array,
    obj_vel: jax.Array,
    target: jax.Array,
    geo: PushGeometry,
    gains: PushGains = PushGains(),
) -> jax.Array:
    """Tool velocity command that pushes the object so it comes to rest on ``target``.

    Args:
      tool: [2] tool position. obj, obj_vel: [2] object position, velocity.
      target: [2] where the object should stop.
    Returns:
      [2] tool velocity, m/s, norm <= geo.max_speed.
    """
    u, error = push_direction(obj, obj_vel, target, geo, gains)
    offset = tool - obj
    bearing = _unit(offset)
    aligned = (bearing @ -u > gains.align_cos) & (
        jnp.linalg.norm(offset) < geo.contact_distance + gains.push_zone
    )
    # Settled: the object will stop on target; only keep clear of it (no circling).
    park_point = obj + (geo.contact_distance + gains.orbit_margin) * bearing
    goal_point = jnp.where(
        aligned,
        _push_point(obj, obj_vel, u, error, geo, gains),
        _approach_point(obj, bearing, u, geo, gains),
    )
    goal_point = jnp.where(error < gains.deadband, park_point, goal_point)
    # Track the goal point relative to the moving object, slower when little is left to do.
    urgency = jnp.clip(error / jnp.maximum(gains.urgency_distance, 1e-6), 0.0, 1.0)
    relative_cap = jnp.maximum(gains.min_relative_speed, urgency * geo.max_speed)
    relative = _clip_norm(gains.position_gain * (goal_point - tool), relative_cap)
    return _clip_norm(obj_vel + relative, geo.max_speed)


def _push_point(obj, obj_vel, u, error, geo: PushGeometry, gains: PushGains) -> jax.Array:
    """Aim point inside the object along ``u``: deeper (harder push) for a larger error.

    Pushing stops accelerating once the object moves along ``u`` faster than
    ``max_push_speed``; braking (``u`` against the motion) is never limited.
    """
    accelerating = obj_vel @ u < gains.max_push_speed
    depth = jnp.clip(gains.push_depth_gain * error, 0.0, gains.max_push_depth) * accelerating
    return obj - (geo.contact_distance - depth) * u


def _approach_point(obj, bearing, u, geo: PushGeometry, gains: PushGains) -> jax.Array:
    """Where to move to get behind the object (opposite ``u``) without hitting it.

    Within ``orbit_step`` radians of the push side go straight to the standoff
    point; otherwise lead along a circle of safe radius by ``orbit_step``
    (chords of that circle clear the object, so the tool never cuts across it).
    """
    behind = -u
    angle = jnp.arctan2(_cross(bearing, behind), bearing @ behind)
    lead = jnp.clip(angle, -gains.orbit_step, gains.orbit_step)
    far_side = jnp.abs(angle) > gains.orbit_step
    margin = jnp.where(far_side, gains.orbit_margin, gains.standoff)
    return obj + (geo.contact_distance + margin) * _rotate(bearing, lead)


def _clip_norm(vector: jax.Array, max_norm: jax.Array) -> jax.Array:
    """Scale ``vector`` down to norm ``max_norm`` if it is longer."""
    norm = jnp.linalg.norm(vector)
    return vector * jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-6))


def _geometry(env: MjxTask, tool: str, obj: str) -> PushGeometry:
    """Read the controller constants from the task's MuJoCo model."""
    model = env.mj_model
    joint = model.joint(f"{obj}_x")
    damping = float(model.dof_damping[joint.dofadr[0]])
    return PushGeometry(
        contact_distance=env.body_radius(tool) + env.body_radius(obj),
        tau=float(model.body(obj).mass[0]) / damping if damping > 0 else 0.0,
        decel=float(getattr(env.config, "rolling_decel", 0.0)),
        object_limit=float(joint.range[1]),
        max_speed=float(env.config.max_speed),
    )


def make_push_expert(env: MjxTask, gains: PushGains = PushGains()) -> Expert:
    """Expert for push and push_sequence (goal A until stage 1, then goal B)."""
    geo = _geometry(env, "pusher", "puck")
    two_goals = env.condition_size == 4

    def expert(state: State) -> jax.Array:
        obs, condition = state.obs, env.condition(state)
        target = condition[0:2]
        if two_goals:  # static: the task type, not a traced value
            target = jnp.where(obs[8] > 0.5, condition[2:4], condition[0:2])
        velocity = push_velocity(obs[0:2], obs[2:4], obs[6:8], target, geo, gains)
        return velocity / geo.max_speed

    return expert


BALL_STOP_GAINS = PushGains(deadband=0.03, urgency_distance=0.08)


def make_ball_stop_expert(env: MjxTask, gains: PushGains = BALL_STOP_GAINS) -> Expert:
    """Expert for ball_stop: get in front of the ball and brake it onto the zone centre."""
    geo = _geometry(env, "paddle", "ball")

    def expert(state: State) -> jax.Array:
        obs, condition = state.obs, env.condition(state)
        velocity = push_velocity(obs[0:2], obs[2:4], obs[6:8], condition[0:2], geo, gains)
        return velocity / geo.max_speed

    return expert


def make_passive_expert(env: MjxTask) -> Expert:
    """'Expert' of an agent-free task: the empty action."""
    del env
    return lambda state: jnp.zeros((0,), jnp.float32)


_FACTORIES: dict[str, Callable[[MjxTask], Expert]] = {
    "push": make_push_expert,
    "push_sequence": make_push_expert,
    "ball_stop": make_ball_stop_expert,
    "ball_collision": make_passive_expert,
}


def make_expert(env: MjxTask) -> Expert:
    """The scripted expert of ``env``'s task: a jittable ``state -> action [d_a]``."""
    if env.name not in _FACTORIES:
        raise ValueError(f"no expert for task {env.name!r}; experts exist for {sorted(_FACTORIES)}")
    return _FACTORIES[env.name](env)


def expert_action(env: MjxTask, state: State) -> jax.Array:
    """The expert's action [d_a] for ``state`` (same as ``make_expert(env)(state)``)."""
    return make_expert(env)(state)
