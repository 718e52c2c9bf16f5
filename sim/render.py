"""Render batches of rollouts as tiled, annotated GIFs (top-down view).

Two backends draw the same frames: "mujoco" renders the task's MJCF with
``mujoco.Renderer`` (offscreen, ``MUJOCO_GL=egl``) from the XML's ``top``
camera after setting qpos (= ``obs[:nq]``) and the goal markers (mocap bodies,
= ``condition``); "matplotlib" draws the planar state (table, rim, goal
regions, bodies and their trails) from the same model description. "auto"
tries MuJoCo and falls back to matplotlib. Every tile is captioned with the
episode, step, time, task flags and success; frames around a disturbance get a
red border, a ring around the kicked object and a "KICK" label.

CLI: ``python -m sim.render --task all --out results/sim`` renders the
expert on every task (one GIF per task).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from typing import Any

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np

from sim import registry
from sim.env import MjxTask
from sim.render_draw import MatplotlibDrawer, MujocoDrawer, SceneSpec, annotate, tile_frames

BACKENDS = ("auto", "mujoco", "matplotlib")
MAX_FRAMES = 80  # default frame stride keeps GIFs at about this many frames
FLASH_STEPS = 6  # control steps the disturbance marker stays on


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Which expert rollouts to render and how."""

    task: str  # a sim.registry task
    out: str  # GIF path (or a directory: then <out>/<task>.gif)
    episodes: int = 4  # episodes, one tile each
    seed: int = 0  # seed of the episodes
    fps: float | None = None  # default 10
    frame_stride: int | None = None  # control steps per frame; default keeps <= ~80 frames
    backend: str = "auto"  # auto (MuJoCo where it can render here) | mujoco | matplotlib
    tile_size: int = 160  # pixels per episode tile
    disturb_prob: float = 1.0  # show the disturbance in every episode
    task_overrides: dict = dataclasses.field(default_factory=dict)  # task-config fields to override: KEY VALUE ...

    def __post_init__(self):
        if self.task not in registry.ALL:
            raise ValueError(f"unknown task {self.task!r}; valid tasks: {list(registry.ALL)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}; got {self.backend!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1; got {self.episodes}")


def frame_steps(num_steps: int, frame_stride: int | None) -> np.ndarray:
    """Control steps shown as frames: 0, stride, 2 stride, ... <= num_steps.

    Args:
      num_steps: T, the number of control steps (obs has T + 1 entries).
      frame_stride: steps per frame; None picks ceil(T / MAX_FRAMES).
    Returns:
      [F] int array with F = len(range(0, T + 1, stride)).
    """
    stride = frame_stride or max(1, math.ceil(num_steps / MAX_FRAMES))
    return np.arange(0, num_steps + 1, stride)


def latched_success(env: MjxTask, obs: np.ndarray, condition: np.ndarray) -> np.ndarray:
    """Success per step from observations alone: the task predicate, latched over time.

    Exact for the agent tasks; for ball_collision it sees contacts only at
    control steps (the environment's metric also sees every physics substep).

    Args:
      obs: [E, T+1, d_obs]. condition: [E, d_c].
    Returns:
      [E, T+1] bool.
    """
    cond = jnp.broadcast_to(
        jnp.asarray(condition)[:, None, :], (*obs.shape[:2], condition.shape[-1])
    )
    now = jax.vmap(jax.vmap(env.success_now))(jnp.asarray(obs), cond)
    return np.maximum.accumulate(np.asarray(now), axis=1)


def _make_drawer(spec: SceneSpec, backend: str, tile_size: int):
    """Instantiate the requested drawing backend ("auto": MuJoCo if it can render here)."""
    if backend in ("auto", "mujoco"):
        try:
            return MujocoDrawer(spec, tile_size), "mujoco"
        except Exception as error:  # noqa: BLE001 - no GL context on this machine
            if backend == "mujoco":
                raise RuntimeError(
                    f"MuJoCo rendering is unavailable here ({error}); use backend='matplotlib'"
                ) from error
    return MatplotlibDrawer(spec, tile_size), "matplotlib"


def _write_video(out_path: pathlib.Path, frames: np.ndarray, fps: float) -> None:
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if out_path.suffix.lower() == ".mp4":
        try:
            iio.imwrite(out_path, frames, fps=fps, codec="libx264", plugin="pyav")
        except ImportError as error:  # pyav is not a dependency of this project
            raise RuntimeError("MP4 output needs the 'av' package; write a .gif instead") from error
    else:
        iio.imwrite(out_path, frames, duration=1000.0 / fps, loop=0)


def render_episodes(
    task_name_or_env: str | MjxTask,
    obs: np.ndarray,
    out_path: str | os.PathLike,
    condition: np.ndarray | None = None,
    disturb_time: np.ndarray | None = None,
    fps: float | None = None,
    backend: str = "auto",
    success: np.ndarray | None = None,
    frame_stride: int | None = None,
    tile_size: int = 160,
) -> dict[str, Any]:
    """Render a batch of rollouts into one tiled, animated GIF (or MP4).

    Args:
      task_name_or_env: task name (default config) or environment.
      obs: [E, T+1, d_obs] observations.
      out_path: output file (.gif, or .mp4 if the 'av' package is installed).
      condition: [E, d_c] goal positions (None: no goal markers).
      disturb_time: [E] int disturbance steps, -1 for none (None: no markers).
      fps: frames per second (default 10).
      backend: "auto", "mujoco" or "matplotlib".
      success: [E, T+1] or [E] success flags (None: computed from obs; see ``latched_success``).
      frame_stride: control steps per frame (default: about 80 frames in all).
      tile_size: pixels per episode tile.
    Returns:
      dict with path, frames, backend, fps, frame_stride, shape [F, H, W, 3].
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    env = registry.load(task_name_or_env) if isinstance(task_name_or_env, str) else task_name_or_env
    obs, condition, disturb_time, success = _prepare(env, obs, condition, disturb_time, success)
    steps = frame_steps(obs.shape[1] - 1, frame_stride)
    drawer, used = _make_drawer(SceneSpec.from_env(env), backend, tile_size)
    try:
        frames = np.stack(
            [_frame(env, drawer, obs, condition, disturb_time, success, t) for t in steps]
        )
    finally:
        drawer.close()
    fps = fps or 10.0
    _write_video(pathlib.Path(out_path), frames, fps)
    return {
        "path": str(out_path),
        "frames": len(steps),
        "backend": used,
        "fps": fps,
        "frame_stride": int(steps[1] - steps[0]) if len(steps) > 1 else 1,
        "shape": frames.shape,
    }


def _prepare(env: MjxTask, obs, condition, disturb_time, success) -> tuple[np.ndarray, ...]:
    """Validate the inputs and fill in defaults (no markers, no kicks, success from obs).

    Returns:
      obs [E, T+1, d_obs], condition [E, d_c] (NaN: no markers), disturb_time [E],
      success [E, T+1] bool.
    """
    obs = np.asarray(obs, np.float32)
    if obs.ndim != 3 or obs.shape[-1] != env.observation_size:
        raise ValueError(f"obs must be [E, T+1, {env.observation_size}]; got {obs.shape}")
    episodes, horizon = obs.shape[0], obs.shape[1] - 1
    if condition is None:
        condition = np.full((episodes, env.condition_size), np.nan, np.float32)
    condition = np.asarray(condition, np.float32)
    disturb_time = np.full(episodes, -1) if disturb_time is None else np.asarray(disturb_time)
    if success is None:
        # Far-away goals stand in for missing ones: never reached.
        success = latched_success(env, obs, np.nan_to_num(condition, nan=1e3))
    success = np.asarray(success, bool)
    if success.ndim == 1:  # final outcome only: show it on the last frame
        success = (np.arange(horizon + 1) == horizon)[None, :] & success[:, None]
    return obs, condition, disturb_time, success


def _frame(env, drawer, obs, condition, disturb_time, success, t: int) -> np.ndarray:
    """One animation frame: every episode's tile at control step ``t``, tiled in a grid."""
    tiles = []
    for e in range(obs.shape[0]):
        kicked = 0 <= disturb_time[e] <= t < disturb_time[e] + FLASH_STEPS
        tile = drawer.draw(obs[e, : t + 1], condition[e], highlight=kicked)
        caption = _caption(env, e, int(t), obs[e, t], bool(success[e, t]), int(disturb_time[e]))
        tiles.append(annotate(tile, caption, kicked))
    return tile_frames(tiles)


def _caption(
    env: MjxTask, episode: int, step: int, obs_t: np.ndarray, success: bool, kick: int
) -> list[str]:
    """Two caption lines: episode/step/time, then flags, kick step and success."""
    flags = [
        f"{name}={obs_t[env.observation_size - len(env.obs_extra_names) + i]:g}"
        for i, name in enumerate(env.obs_extra_names)
    ]
    second = flags + ([f"kick@{kick}"] if kick >= 0 else []) + (["SUCCESS"] if success else [])
    return [f"ep{episode} t={step} ({step * env.dt:.2f}s)", " ".join(second)]


def render(cfg: RenderConfig) -> str:
    """Roll out the task's expert for ``cfg.episodes`` seeded episodes and render them.

    Returns:
      The path of the written file (``render_expert`` returns the full summary).
    """
    return render_expert(cfg)["path"]


def render_expert(cfg: RenderConfig) -> dict[str, Any]:
    """Like ``render``; returns ``render_episodes``'s summary plus each episode's final success."""
    from sim.rollout import rollout  # local: keeps `import sim.render` light

    env = registry.load(cfg.task, {**cfg.task_overrides, "disturb_prob": cfg.disturb_prob})
    expert = registry.get_expert(env)

    def episode(key):
        state = env.reset(key)
        records = rollout(env, expert, state)
        return records["obs"], env.condition(state), state.info["disturb_time"], records["success"]

    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.episodes)
    obs, condition, disturb_time, success = map(np.asarray, jax.jit(jax.vmap(episode))(keys))
    out = pathlib.Path(cfg.out)
    out_path = out / f"{cfg.task}.gif" if out.suffix == "" else out
    summary = render_episodes(
        env,
        obs,
        out_path,
        condition,
        disturb_time,
        cfg.fps,
        cfg.backend,
        success > 0.5,
        cfg.frame_stride,
        cfg.tile_size,
    )
    summary["success"] = (success[:, -1] > 0.5).tolist()
    return summary


def main() -> None:
    """CLI: ``python -m sim.render --task all --out results/sim [--backend auto]``."""
    import argparse

    parser = argparse.ArgumentParser(description="Render expert rollouts of sim tasks as GIFs.")
    parser.add_argument("--task", default="all", help=f"one of {list(registry.ALL)} or 'all'")
    parser.add_argument("--out", default="results/sim", help="output directory")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="auto", choices=BACKENDS)
    parser.add_argument("--frame-stride", type=int, default=None)
    args = parser.parse_args()
    tasks = registry.ALL if args.task == "all" else (args.task,)
    for task in tasks:
        cfg = RenderConfig(
            task=task,
            out=args.out,
            episodes=args.episodes,
            seed=args.seed,
            backend=args.backend,
            frame_stride=args.frame_stride,
        )
        summary = render_expert(cfg)
        size_kb = os.path.getsize(summary["path"]) / 1024
        print(
            f"{task}: {summary['path']} ({summary['frames']} frames, {summary['backend']}, "
            f"{size_kb:.0f} KiB, success {summary['success']})"
        )


if __name__ == "__main__":
    main()
