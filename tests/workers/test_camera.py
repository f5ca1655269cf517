"""The shoulder camera: frames at any size, the door's handle and the whole bottle in view
at every pose of the range, and a projection that agrees with the rendered pixels."""

import mujoco
import numpy as np
import pytest

from workers.bottle import BottleTask
from workers.camera import Camera, geom_corners
from workers.door import DoorTask


def _posed(task, pose):
    task.apply_instance(pose)
    data = task.new_data(pose)
    mujoco.mj_forward(task.model, data)  # a freshly posed MjData renders garbage without
    return data


def _poses(task, n: int = 60) -> list[np.ndarray]:
    space = task.spec.instances
    corners = [
        np.array([x, y, yaw])
        for x in (space.low[0], space.high[0])
        for y in (space.low[1], space.high[1])
        for yaw in (space.low[2], space.high[2])
    ]
    return corners + list(space.sample(np.random.default_rng(7), n))


@pytest.mark.parametrize(
    ("make", "body"),
    [
        (DoorTask, "handle"),
        (BottleTask, "bottle"),
        (lambda: BottleTask(camera_view="table"), "bottle"),
    ],
)
def test_the_object_is_in_view_at_every_pose_of_the_range(make, body):
    task = make()
    with Camera(task.model) as camera:
        for pose in _poses(task):
            data = _posed(task, pose)
            assert camera.in_view(data, geom_corners(task.model, data, body), margin=1), pose


def test_an_aimed_camera_sees_its_target_at_the_image_centre():
    from workers.mjcf import aimed_camera, scene_xml

    target = np.array([0.43, -0.03, 0.35])
    xml = scene_xml(
        "", shoulder=aimed_camera("shoulder", np.array([-0.35, -0.55, 1.35]), target, 30)
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with Camera(model, 64, 80) as camera:
        pixels, front = camera.project(data, target[None])
    assert front.all()
    np.testing.assert_allclose(pixels[0], [40.0, 32.0], atol=1e-3)
    assert model.cam_fovy[model.camera("shoulder").id] == 30


def test_the_table_view_shows_the_bottle_larger_than_the_shoulder_view():
    """camera_view="table" zooms onto the bottle's table: the bottle spans more pixels."""
    spans = []
    for view in ("table", "shoulder"):
        task = BottleTask(camera_view=view)
        data = _posed(task, task.nominal)
        with Camera(task.model) as camera:
            pixels, front = camera.project(data, geom_corners(task.model, data, "bottle"))
        assert front.all()
        spans.append(np.ptp(pixels, axis=0).prod())
    assert spans[0] > 2.5 * spans[1]
    with pytest.raises(ValueError, match="camera_view 'top'"):
        BottleTask(camera_view="top")


@pytest.mark.parametrize(("height", "width"), [(64, 80), (96, 128)])
def test_frames_have_the_asked_size_and_show_where_the_bottle_is(height, width):
    task = BottleTask()
    with Camera(task.model, height, width) as camera:
        a, b = (_posed(task, p) for p in _poses(task, 0)[:2])
        frame_a, frame_b = camera.frames([a, b])[0], camera.frame(b)
        assert frame_a.shape == (height, width, 3) and frame_a.dtype == np.uint8
        assert not np.array_equal(frame_a, frame_b)  # the bottle moved
        # The bottle's centre projects onto a pixel of its own blue.
        centre = a.xpos[task.model.body("bottle").id]
        pixels, front = camera.project(a, centre[None])
        col, row = pixels[0]
        assert front.all()
        r, g, blue = frame_a[int(row), int(col)].astype(int)
        assert blue > r + 30 and blue > g


def test_the_model_s_own_render_settings_are_put_back_for_other_renderers():
    from workers.render import FrameRenderer

    task = DoorTask()
    before = task.model.vis.global_.offwidth, task.model.vis.quality.numslices
    with Camera(task.model):
        assert (task.model.vis.global_.offwidth, task.model.vis.quality.numslices) == before
        overview = FrameRenderer(task)  # 480x360 needs the model's own 640x480 buffer
        assert overview.frame(_posed(task, task.nominal)).shape == (360, 480, 3)
        overview.close()


def test_the_camera_refuses_an_absurd_size():
    with pytest.raises(ValueError, match="16-2048"):
        Camera(DoorTask().model, 8, 80)
    with pytest.raises(ValueError, match="0-16"):
        Camera(DoorTask().model, samples=32)


def test_multisampling_shades_the_edges_only_and_repeats_exactly():
    task = BottleTask()
    data = _posed(task, _poses(task, 0)[0])
    with Camera(task.model) as plain, Camera(task.model, samples=4) as smooth:
        a, b, again = plain.frame(data), smooth.frame(data), smooth.frame(data)
    np.testing.assert_array_equal(b, again)
    changed = np.any(a != b, axis=-1)
    assert 0 < changed.mean() < 0.2  # the outlines, not the surfaces
    # An edge pixel takes a value between the two sides' (more levels than without).
    assert len(np.unique(b.reshape(-1, 3), axis=0)) > len(np.unique(a.reshape(-1, 3), axis=0))


def test_the_rasterizer_s_thread_count_changes_no_pixel(tmp_path):
    """workers/ has Mesa rasterize in the worker's thread (LP_NUM_THREADS=0): the frames
    are those of its default raster threads, bit for bit."""
    import os
    import subprocess
    import sys

    script = (
        "import hashlib, mujoco, numpy as np, workers\n"
        "from workers.door import DoorTask\n"
        "from workers.camera import Camera\n"
        "task = DoorTask(); task.apply_instance(task.nominal)\n"
        "cam, h = Camera(task.model), hashlib.sha256()\n"
        "for i in range(8):\n"
        "    d = task.new_data(task.nominal)\n"
        "    d.qpos[:7] += np.random.default_rng(i).normal(0, 0.3, 7)\n"
        "    mujoco.mj_forward(task.model, d)\n"
        "    h.update(cam.frame(d).tobytes())\n"
        "print(h.hexdigest())\n"
    )
    digests = {
        threads: subprocess.run(
            [sys.executable, "-c", script],
            env={**os.environ, "LP_NUM_THREADS": threads},
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        for threads in ("0", "2")
    }
    assert len(digests["0"]) == 64 and digests["0"] == digests["2"]


def _randomised_table_view():
    task = BottleTask(camera_view="table")
    task.visual_randomisation = True
    return task


@pytest.mark.parametrize("make", [DoorTask, BottleTask, _randomised_table_view])
def test_planes_drawn_as_few_quads_change_no_pixel(make):
    """The camera draws the floor as 2 x 2 quads, not its grid of 32 x 32: the plain
    scene's floor is lit to saturation, so the same frames, bit for bit, of the object at
    random poses with the arm posed at random and of the task's rollouts; randomised
    scenes (other lights and colours) are drawn with the model's grid."""
    from workers.pose_data import render_batch

    task = make()
    frames, gridded = {}, {}
    for flat in (True, False):
        with Camera(task.model, flat_planes=flat) as camera:
            frames[flat] = np.concatenate(
                [render_batch(task, camera, kind, 5, 40)[0] for kind in ("objects", "task")]
            )
            gridded[flat] = camera._gridded is not None
    assert frames[True].shape == (80, 64, 80, 3)
    assert np.array_equal(frames[True], frames[False])
    assert gridded[True] == task.visual_randomisation  # the quads draw every plain scene
