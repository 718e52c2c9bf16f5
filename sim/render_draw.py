"""Drawing backends for ``sim.render``: one top-down tile per (episode, frame).

Both backends read the scene from the task's MuJoCo model, so they stay in
sync with the XML: static boxes of the world body (table, rim), mocap markers
(goal regions, positioned by the condition) and the moving spheres (positioned
by ``obs[:nq]``, which equals qpos in every task).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

CAPTION_HEIGHT = 26  # pixels above each tile
BORDER = 4  # pixels of the disturbance border
KICK_RED = (230, 30, 30)


@dataclasses.dataclass(frozen=True)
class Body:
    """A moving sphere: its qpos x index, radius (m) and colour."""

    qpos_index: int
    radius: float
    rgba: tuple[float, float, float, float]


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What to draw, extracted from a task's model."""

    mj_model: mujoco.MjModel
    boxes: tuple[tuple[tuple[float, float], tuple[float, float], tuple[float, ...]], ...]
    markers: tuple[tuple[float, tuple[float, ...]], ...]  # (radius, rgba) per mocap body
    bodies: tuple[Body, ...]
    highlight_body: int  # index into bodies of the disturbed object
    half_view: float  # half side of the square view, m (matches the "top" camera)

    @staticmethod
    def from_env(env) -> SceneSpec:
        model = env.mj_model
        boxes, markers, bodies = [], [None] * model.nmocap, []
        for g in range(model.ngeom):
            body = model.geom_bodyid[g]
            rgba = tuple(float(c) for c in model.geom_rgba[g])
            if body == 0 and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                boxes.append((tuple(model.geom_pos[g][:2]), tuple(model.geom_size[g][:2]), rgba))
            elif model.body_mocapid[body] >= 0:
                markers[model.body_mocapid[body]] = (float(model.geom_size[g][0]), rgba)
            elif model.body_jntnum[body] == 2:
                qpos_index = int(model.jnt_qposadr[model.body_jntadr[body]])
                bodies.append(Body(qpos_index, float(model.geom_size[g][0]), rgba))
        kicked_body = model.dof_bodyid[env.kick_dofs[0]]
        kicked_qpos = int(model.jnt_qposadr[model.body_jntadr[kicked_body]])
        highlight = [b.qpos_index for b in bodies].index(kicked_qpos)
        camera = model.camera("top")
        half_view = float(camera.pos[2] * math.tan(math.radians(model.cam_fovy[camera.id] / 2)))
        return SceneSpec(model, tuple(boxes), tuple(markers), tuple(bodies), highlight, half_view)

    def to_pixels(self, xy: np.ndarray, size: int) -> np.ndarray:
        """World xy [..., 2] (m) -> pixel coordinates [..., 2] in a ``size`` square image."""
        u = (xy[..., 0] / self.half_view + 1.0) * 0.5 * size
        v = (1.0 - xy[..., 1] / self.half_view) * 0.5 * size
        return np.stack([u, v], axis=-1)


def _rgb(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    return tuple(int(255 * c) for c in rgba[:3])


def _draw_trails_and_ring(
    image: np.ndarray, spec: SceneSpec, history: np.ndarray, highlight: bool
) -> np.ndarray:
    """Overlay each body's trail and, during a disturbance, a ring round the kicked body."""
    canvas = Image.fromarray(image)
    pen = ImageDraw.Draw(canvas)
    size = image.shape[0]
    for i, body in enumerate(spec.bodies):
        points = spec.to_pixels(history[:, body.qpos_index : body.qpos_index + 2], size)
        if len(points) > 1:
            pen.line([tuple(p) for p in points], fill=_rgb(body.rgba), width=1)
        if highlight and i == spec.highlight_body:
            centre = points[-1]
            radius = body.radius / spec.half_view * 0.5 * size + 4
            pen.ellipse([*(centre - radius), *(centre + radius)], outline=KICK_RED, width=2)
    return np.asarray(canvas)


class MujocoDrawer:
    """Tiles rendered by MuJoCo's offscreen renderer from the XML's ``top`` camera."""

    def __init__(self, spec: SceneSpec, size: int):
        self._spec = spec
        self._size = size
        self._data = mujoco.MjData(spec.mj_model)
        self._renderer = mujoco.Renderer(spec.mj_model, size, size)

    def draw(
        self, history: np.ndarray, condition: np.ndarray, highlight: bool = False
    ) -> np.ndarray:
        """Render one tile.

        Args:
          history: [t+1, d_obs] observations up to the frame (the last one is drawn).
          condition: [d_c] goal xy positions (NaN: hide the markers).
          highlight: mark the disturbed object.
        Returns:
          [size, size, 3] uint8 image.
        """
        model = self._spec.mj_model
        self._data.qpos[:] = history[-1, : model.nq]
        for m in range(model.nmocap):
            xy = condition[2 * m : 2 * m + 2]
            self._data.mocap_pos[m] = [*xy, 0.0] if np.all(np.isfinite(xy)) else [0.0, 0.0, -10.0]
        mujoco.mj_forward(model, self._data)
        self._renderer.update_scene(self._data, camera="top")
        image = self._renderer.render()
        return _draw_trails_and_ring(image, self._spec, history, highlight)

    def close(self) -> None:
        # Explicit close: letting the GL context be collected at interpreter
        # exit raises EGL errors.
        self._renderer.close()


class MatplotlibDrawer:
    """Tiles drawn with matplotlib patches (no GL needed)."""

    def __init__(self, spec: SceneSpec, size: int):
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.patches import Circle, Rectangle

        self._plt, self._spec, self._size = plt, spec, size
        self._fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
        ax = self._fig.add_axes((0, 0, 1, 1))
        ax.set_xlim(-spec.half_view, spec.half_view)
        ax.set_ylim(-spec.half_view, spec.half_view)
        ax.set_aspect("equal")
        ax.axis("off")
        self._fig.patch.set_facecolor("white")
        for (cx, cy), (hx, hy), rgba in spec.boxes:
            ax.add_patch(
                Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color=rgba[:3], alpha=rgba[3])
            )
        self._markers = [
            ax.add_patch(Circle((0, 0), r, color=rgba[:3], alpha=rgba[3]))
            for r, rgba in spec.markers
        ]
        self._trails = [ax.plot([], [], color=b.rgba[:3], lw=0.8)[0] for b in spec.bodies]
        self._bodies = [
            ax.add_patch(Circle((0, 0), b.radius, color=b.rgba[:3], ec="black", lw=0.5))
            for b in spec.bodies
        ]
        self._ring = ax.add_patch(
            Circle((0, 0), 0.0, fill=False, ec=np.array(KICK_RED) / 255, lw=2)
        )

    def draw(
        self, history: np.ndarray, condition: np.ndarray, highlight: bool = False
    ) -> np.ndarray:
        """Same contract as ``MujocoDrawer.draw``."""
        for m, marker in enumerate(self._markers):
            xy = condition[2 * m : 2 * m + 2]
            marker.set_visible(bool(np.all(np.isfinite(xy))))
            marker.center = tuple(np.nan_to_num(xy))
        for body, circle, trail in zip(self._spec.bodies, self._bodies, self._trails, strict=True):
            path = history[:, body.qpos_index : body.qpos_index + 2]
            circle.center = tuple(path[-1])
            trail.set_data(path[:, 0], path[:, 1])
        kicked = self._spec.bodies[self._spec.highlight_body]
        self._ring.set_visible(highlight)
        self._ring.center = tuple(history[-1, kicked.qpos_index : kicked.qpos_index + 2])
        self._ring.set_radius(kicked.radius + 0.02)
        self._fig.canvas.draw()
        image = np.asarray(self._fig.canvas.buffer_rgba())[..., :3]
        return np.ascontiguousarray(image[: self._size, : self._size])

    def close(self) -> None:
        self._plt.close(self._fig)


def _font() -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=11)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return ImageFont.load_default()


def annotate(tile: np.ndarray, lines: list[str], kicked: bool) -> np.ndarray:
    """Add a caption bar above ``tile`` and, during a disturbance, a red border and 'KICK'.

    Args:
      tile: [S, S, 3] uint8. lines: caption lines (two fit). kicked: disturbance on.
    Returns:
      [S + CAPTION_HEIGHT, S, 3] uint8.
    """
    size = tile.shape[1]
    canvas = Image.new("RGB", (size, tile.shape[0] + CAPTION_HEIGHT), "white")
    canvas.paste(Image.fromarray(tile), (0, CAPTION_HEIGHT))
    pen = ImageDraw.Draw(canvas)
    font = _font()
    for i, line in enumerate(lines[:2]):
        pen.text((3, 1 + 12 * i), line, fill=(0, 0, 0), font=font)
    if kicked:
        pen.rectangle([0, 0, size - 1, canvas.height - 1], outline=KICK_RED, width=BORDER)
        pen.text((size - 36, CAPTION_HEIGHT + 4), "KICK", fill=KICK_RED, font=font)
    return np.asarray(canvas)


def tile_frames(tiles: list[np.ndarray]) -> np.ndarray:
    """Arrange equally sized tiles in a near-square grid (row-major, white padding).

    Returns:
      [rows * H, cols * W, 3] uint8.
    """
    cols = math.ceil(math.sqrt(len(tiles)))
    rows = math.ceil(len(tiles) / cols)
    height, width = tiles[0].shape[:2]
    grid = np.full((rows * height, cols * width, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        grid[r * height : (r + 1) * height, c * width : (c + 1) * width] = tile
    return grid
