"""Visual randomisation: a job's looks are drawn from the job and put back afterwards."""

import numpy as np

from pigps.actors import controller_actor
from pigps.vision import FeatureNet
from workers.bottle import BottleTask
from workers.camera import Camera
from workers.eyes import Eyes
from workers.pose_data import render_batch
from workers.tasks import make_simulator
from workers.visuals import randomised


def test_the_scene_is_put_back_after_its_looks_were_drawn():
    task = BottleTask()
    m = task.model
    before = m.geom_rgba.copy(), m.light_dir.copy(), m.cam_pos.copy()
    with randomised(m, np.random.default_rng(0)):
        assert not np.array_equal(m.geom_rgba, before[0])
        assert not np.array_equal(m.light_dir, before[1])
        moved = np.linalg.norm(m.cam_pos - before[2], axis=1).max()
        assert 0 < moved <= 0.02 * np.sqrt(3)
    for now, then in zip((m.geom_rgba, m.light_dir, m.cam_pos), before, strict=True):
        np.testing.assert_array_equal(now, then)


def _first_frames(randomise: bool, seeds: list[int]) -> list[np.ndarray]:
    task = make_simulator("bottle", {"visual_randomisation": randomise})
    task.use_vision(Eyes(task, FeatureNet(), 64, 80))
    pose = task.spec.instances.center
    controller = task.demonstration(pose, 1.0)
    firsts = []
    for seed in seeds:
        noise = np.random.default_rng(seed).standard_normal((1, task.T, task.spec.dU))
        firsts.append(task.rollout(pose, controller_actor(controller), noise).O[0, 0, :64])
    task.eyes.close()  # here, not in a finaliser on whatever thread collects it (EGL)
    return firsts


def test_each_job_sees_its_own_looks_and_the_same_job_the_same():
    a, b, a_again = _first_frames(True, [1, 2, 1])
    assert not np.array_equal(a, b) and np.array_equal(a, a_again)
    plain = _first_frames(False, [1, 2])
    np.testing.assert_array_equal(plain[0], plain[1])  # the scene at t = 0 is the same


def test_pretraining_images_are_randomised_with_the_option():
    task = make_simulator("bottle", {"visual_randomisation": True})
    with Camera(task.model) as camera:
        randomised_images, labels = render_batch(task, camera, "objects", 3, 4)
        task.visual_randomisation = False
        plain_images, plain_labels = render_batch(task, camera, "objects", 3, 4)
    np.testing.assert_array_equal(labels, plain_labels)  # the same poses, other looks
    assert not np.array_equal(randomised_images, plain_images)
