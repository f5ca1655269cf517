"""Offscreen rendering through EGL (software Mesa): slow-ish, so only here."""

import numpy as np
from PIL import Image

from pigps.actors import controller_actor
from workers.door import DoorTask
from workers.render import render_rollout, render_scene


def test_scene_png_and_rollout_gif(tmp_path):
    task = DoorTask()
    png = render_scene(task, task.nominal, tmp_path / "door.png")
    image = np.asarray(Image.open(png))
    assert image.shape == (360, 480, 3) and image.std() > 10  # not a blank frame
    controller = task.demonstration(task.nominal, 1e-6)
    gif, success = render_rollout(
        task, task.nominal, controller_actor(controller), tmp_path / "door.gif", every=10
    )
    assert success
    with Image.open(gif) as animation:
        assert animation.n_frames == 11
