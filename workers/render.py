"""Offscreen rendering (EGL) of a scene to PNG and of a rollout to an animated GIF."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from PIL import Image, ImageDraw

from pigps.interfaces import Actor
from workers.arm_env import ArmTask


class FrameRenderer:
    """Renders MjData of one task from a named camera."""

    def __init__(
        self, task: ArmTask, width: int = 480, height: int = 360, camera: str = "overview"
    ):
        self.task = task
        self.camera = camera
        self.renderer = mujoco.Renderer(task.model, height=height, width=width)

    def frame(self, data: mujoco.MjData) -> np.ndarray:
        """-> [height, width, 3] uint8"""
        self.renderer.update_scene(data, camera=self.camera)
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()


def draw_points(frame: Image.Image, feature_points: np.ndarray) -> Image.Image:
    """The vision layers' feature points [64] ((x, y) in [-1, 1] of the image) drawn on
    a frame of the same camera, as red dots."""
    draw = ImageDraw.Draw(frame)
    w, h = frame.size
    for x, y in np.asarray(feature_points).reshape(-1, 2):
        cx, cy = (x + 1) / 2 * w, (y + 1) / 2 * h
        draw.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=(230, 30, 30))
    return frame


def save_png(path: Path, frame: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(path)
    return path


def render_scene(task: ArmTask, params: np.ndarray, path: Path, camera: str = "overview") -> Path:
    """The task's initial scene on instance `params`, as a PNG."""
    task.apply_instance(params)
    data = task.new_data(params)
    renderer = FrameRenderer(task, camera=camera)
    try:
        return save_png(path, renderer.frame(data))
    finally:
        renderer.close()


def render_rollout(
    task: ArmTask,
    params: np.ndarray,
    actor: Actor,
    path: Path,
    noise: np.ndarray | None = None,
    camera: str = "overview",
    every: int = 2,
) -> tuple[Path, bool]:
    """One rollout (noise [T, dU], default none) as a GIF at 20/every frames per second.

    -> (path, whether the rollout succeeded)
    """
    params = np.asarray(params, dtype=np.float64)
    task.apply_instance(params)
    data = task.new_data(params)
    noise = np.zeros((task.T, task.spec.dU)) if noise is None else noise
    show_points = task.eyes is not None and camera == "shoulder"
    if show_points:  # the policy's camera at its aspect, so that its points fall in place
        eyes = task.eyes.camera
        renderer = FrameRenderer(task, round(320 * eyes.width / eyes.height), 320, camera)
    else:
        renderer = FrameRenderer(task, camera=camera)
    frames = []
    try:
        for t in range(task.T):
            x = task.state(data)
            if task.eyes is None:
                o = task.observe(x, params)
            else:
                o = task.eyes.observe(t, [data], x[None])[0]
            if t % every == 0:
                frame = Image.fromarray(renderer.frame(data))
                frames.append(draw_points(frame, o[:64]) if show_points else frame)
            u = actor(t, x[None], o[None], noise[t][None])[0]
            task.step(data, u)
        frames.append(Image.fromarray(renderer.frame(data)))
    finally:
        renderer.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=50 * every, loop=0)
    return path, task.success(data, params)
