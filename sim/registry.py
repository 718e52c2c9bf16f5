"""Task registry: build tasks and their experts by name.

Example:
    env = registry.load("push", {"disturb_prob": 1.0})
    expert = registry.get_expert("push")          # or experts.make_expert(env)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, 64))
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sim import validation
from sim.ball_collision import BallCollision
from sim.ball_stop import BallStop
from sim.env import MjxTask
from sim.experts import Expert, make_expert
from sim.push import Push
from sim.push_sequence import PushSequence

_TASKS: dict[str, type[MjxTask]] = {
    "push": Push,
    "ball_stop": BallStop,
    "push_sequence": PushSequence,
    "ball_collision": BallCollision,
}

ALL: tuple[str, ...] = tuple(_TASKS)

# Tasks with an actuated agent (the others are prediction-only scenes).
AGENT_TASKS: tuple[str, ...] = tuple(name for name in ALL if name != "ball_collision")


def _task_class(name: str) -> type[MjxTask]:
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {list(ALL)}")
    return _TASKS[name]


def default_config(name: str) -> Any:
    """The default (frozen dataclass) config of task ``name``."""
    return _task_class(name).default_config()


def load(name: str, config_overrides: Mapping[str, Any] | None = None) -> MjxTask:
    """Build task ``name`` with its default config updated by ``config_overrides``.

    Args:
      name: one of ``ALL``.
      config_overrides: config field name -> value; unknown names raise ValueError.
    Returns:
      The task environment.
    """
    task_class = _task_class(name)
    config = validation.replace_config(task_class.default_config(), config_overrides)
    return task_class(config)


def get_expert(
    name_or_env: str | MjxTask, config_overrides: Mapping[str, Any] | None = None
) -> Expert:
    """The scripted expert ``state -> action`` of a task (built with ``load`` if given a name)."""
    env = load(name_or_env, config_overrides) if isinstance(name_or_env, str) else name_or_env
    return make_expert(env)
