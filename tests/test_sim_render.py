"""Rendering: tiled GIFs with the expected frame count, on both backends."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from sim import registry, render
from sim.render_draw import CAPTION_HEIGHT

TILE = 96


def _straight_push_rollout(steps: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Two synthetic push episodes: pusher and puck sliding along x."""
    t = np.linspace(0.0, 1.0, steps + 1, dtype=np.float32)
    obs = np.zeros((2, steps + 1, 8), np.float32)
    obs[:, :, 0] = -0.3 + 0.2 * t  # pusher x
    obs[:, :, 2] = -0.2 + 0.3 * t  # puck x
    obs[1, :, 3] = 0.1
    condition = np.array([[0.1, 0.0], [0.25, 0.25]], np.float32)
    return obs, condition


def _mujoco_available() -> bool:
    """Whether MuJoCo can render offscreen here: probed on an empty model, so that an error of our own
    drawer (SceneSpec, MujocoDrawer) fails the test instead of skipping it."""
    import mujoco

    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 32, 32).close()
        return True
    except Exception:  # noqa: BLE001 - no EGL / OpenGL context on this machine
        return False


def test_frame_steps():
    assert list(render.frame_steps(20, 2)) == list(range(0, 21, 2))
    assert len(render.frame_steps(400, None)) <= render.MAX_FRAMES + 1


@pytest.mark.parametrize("backend", ["matplotlib", "mujoco"])
def test_render_episodes_writes_gif_with_expected_frames(tmp_path, backend):
    if backend == "mujoco" and not _mujoco_available():
        pytest.skip("MuJoCo offscreen rendering (EGL) is unavailable")
    obs, condition = _straight_push_rollout()
    out = tmp_path / f"push_{backend}.gif"
    summary = render.render_episodes(
        "push",
        obs,
        out,
        condition=condition,
        disturb_time=np.array([4, -1]),
        backend=backend,
        frame_stride=2,
        tile_size=TILE,
    )
    assert summary["backend"] == backend and summary["frames"] == 11
    frames = iio.imread(out, index=None)
    assert frames.shape == (11, TILE + CAPTION_HEIGHT, 2 * TILE, 3)
    # Frame of step 4 (index 2) flashes the disturbance: a red border round tile 0 only.
    red = lambda px: px[0] > 180 and px[1] < 90 and px[2] < 90  # noqa: E731
    assert red(frames[2, 1, 1]) and not red(frames[2, 1, TILE + 1])
    assert not red(frames[0, 1, 1])
    # The puck (orange) moves between the first and the last frame.
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0


def test_render_episodes_rejects_bad_input(tmp_path):
    obs, condition = _straight_push_rollout()
    with pytest.raises(ValueError, match="obs must be"):
        render.render_episodes("push", obs[..., :5], tmp_path / "x.gif")
    with pytest.raises(ValueError, match="backend"):
        render.render_episodes("push", obs, tmp_path / "x.gif", backend="opengl")


def test_latched_success_from_observations():
    env = registry.load("push")
    obs, condition = _straight_push_rollout()
    success = render.latched_success(env, obs, condition)
    # Episode 0 reaches its goal at x = 0.1 - 0.06 (puck x = -0.2 + 0.3 t), episode 1 never does.
    first = int(np.argmax(success[0]))
    assert success[0, -1] and not success[1].any()
    assert obs[0, first, 2] >= 0.1 - env.config.goal_radius - 1e-6 and np.all(success[0, first:])
