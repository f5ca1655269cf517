"""A worker's eyes: the observation is the camera's feature points (now and at the first
step) and the robot state, computed by the worker exactly as the learner would."""

import gc
import sys
import threading

import mujoco
import numpy as np
import pytest
import torch

from pigps.actors import controller_actor
from pigps.tasks.arm import DX, VISION_DO
from pigps.tasks.registry import read_options, task_plugin
from pigps.vision import FeatureNet, features
from workers.bottle import BottleTask
from workers.door import DoorTask
from workers.eyes import Eyes, load_vision
from workers.tasks import close_simulator, make_simulator


@pytest.mark.parametrize("task_type", [DoorTask, BottleTask])
def test_a_pose_is_recovered_from_its_object_points(task_type):
    task = task_type()
    for pose in task.spec.instances.sample(np.random.default_rng(3), 20):
        task.apply_instance(pose)
        data = task.new_data(pose)
        mujoco.mj_forward(task.model, data)
        np.testing.assert_allclose(task.pose_from_points(task.object_points(data)), pose, atol=1e-9)


def _vision_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    net = FeatureNet(seed=seed)
    arrays = {f"net/{k}": v for k, v in net.to_arrays().items()}
    head = torch.nn.Linear(64, 18)
    arrays["head/weight"] = head.weight.detach().numpy()
    arrays["head/bias"] = head.bias.detach().numpy()
    return arrays


def test_a_rollout_observes_feature_points_and_the_state_never_the_pose():
    task = DoorTask()
    net, head = load_vision(_vision_arrays())
    eyes = Eyes(task, net, 64, 80, head)
    task.use_vision(eyes)
    assert task.spec.dO == VISION_DO == 162
    pose = task.spec.instances.center
    controller = task.demonstration(pose, 1.0)
    noise = np.random.default_rng(0).standard_normal((3, task.T, task.spec.dU))
    batch = task.rollout(pose, controller_actor(controller), noise)
    assert batch.O.shape == (3, task.T, 162)
    np.testing.assert_array_equal(batch.O[:, :, 128:], batch.X)  # then the robot state
    first = batch.O[:, 0, :64]
    assert all(np.array_equal(batch.O[:, t, 64:128], first) for t in range(task.T))
    assert not np.allclose(batch.O[:, -1, :64], first)  # the arm moved in view
    assert eyes.timing.frames == 3 * task.T
    assert DX == 34
    eyes.close()  # here, not in a finaliser on whatever thread collects it (EGL)


def test_without_the_first_image_a_rollout_observes_only_the_current_features():
    """The ablation's observation [f_t, x], the same for the worker and the learner's spec."""
    options = {"observation": "vision", "first_image": False, "relative_points": True}
    task = make_simulator("bottle", options, _vision_arrays())
    spec = task_plugin("bottle").define(read_options("bottle", options), 1.0).spec
    assert task.spec.dO == spec.dO == 64 + DX + 9
    pose = task.spec.instances.center
    noise = np.random.default_rng(0).standard_normal((2, task.T, task.spec.dU))
    batch = task.rollout(pose, controller_actor(task.demonstration(pose, 1.0)), noise)
    assert batch.O.shape == (2, task.T, spec.dO)
    np.testing.assert_array_equal(batch.O[:, :, 64 : 64 + DX], batch.X)
    assert not np.allclose(batch.O[:, -1, :64], batch.O[:, 0, :64])
    task.eyes.close()


def test_with_camera_steps_the_camera_looks_at_the_first_steps_only():
    """camera_steps K: f_t is the image's of step t up to K - 1 and that of K - 1 after, the
    same for every sample's own image; K images a rollout are rendered, not T; the same
    rollout looking at every step agrees with it up to step K - 1. Kept frames (the
    end-to-end fit's) repeat the last image, so the learner recomputes the same features."""
    options = {"observation": "vision", "first_image": False, "relative_points": True}
    arrays = _vision_arrays()  # one pose head for both (its weights are drawn unseeded)
    looked = make_simulator("bottle", options, arrays)
    sim = make_simulator("bottle", {**options, "camera_steps": 7}, arrays)
    assert sim.spec.dO == looked.spec.dO == 64 + DX + 9
    pose = sim.spec.instances.center
    noise = np.random.default_rng(2).standard_normal((2, sim.T, sim.spec.dU))
    controller = sim.demonstration(pose, 1.0)
    sim.eyes.keep_frames = True
    batch = sim.rollout(pose, controller_actor(controller), noise)
    every = looked.rollout(pose, controller_actor(controller), noise)
    np.testing.assert_array_equal(batch.X, every.X)  # the demonstration's actions
    np.testing.assert_array_equal(batch.O[:, :7], every.O[:, :7])
    assert not np.allclose(batch.O[:, 6, :64], batch.O[:, 5, :64])  # the arm moves in view
    for t in range(7, sim.T):
        np.testing.assert_array_equal(batch.O[:, t, :64], batch.O[:, 6, :64])
    np.testing.assert_array_equal(batch.O[:, :, 64:], every.O[:, :, 64:])  # state, points
    assert not np.allclose(every.O[:, -1, :64], every.O[:, 6, :64])
    assert sim.eyes.timing.frames == 2 * 7
    frames = batch.frames
    assert frames.shape[:2] == (2, sim.T)
    np.testing.assert_array_equal(frames[:, -1], frames[:, 6])
    np.testing.assert_array_equal(features(sim.eyes.net, frames[:, -1]), batch.O[:, -1, :64])
    for s in (sim, looked):
        s.eyes.close()
    net, head = load_vision(_vision_arrays())
    with pytest.raises(ValueError, match="camera_steps"):
        Eyes(BottleTask(), net, 64, 80, head, camera_steps=0)


def test_the_features_a_worker_computes_are_the_learner_s_for_the_same_image():
    task = BottleTask()
    worker_net, _ = load_vision(_vision_arrays(seed=5))
    eyes = Eyes(task, worker_net, 64, 80)
    pose = task.spec.instances.center
    task.apply_instance(pose)
    data = task.new_data(pose)
    on_worker = eyes.features([data])
    image = eyes.camera.frame(data)
    eyes.close()
    learner_net = FeatureNet()
    learner_net.load_arrays({k[4:]: v for k, v in _vision_arrays(seed=5).items() if "net/" in k})
    np.testing.assert_array_equal(on_worker, features(learner_net.freeze(), image[None]))


def test_relative_points_need_the_pose_head_and_vision_arrays_are_checked():
    net, _ = load_vision(_vision_arrays())
    with pytest.raises(ValueError, match="pose head"):
        Eyes(BottleTask(relative_points=True), net, 64, 80)
    arrays = _vision_arrays()
    del arrays["head/bias"]
    with pytest.raises(ValueError, match="pose head"):
        load_vision(arrays)
    arrays = _vision_arrays()
    arrays["net/final.weight"] = arrays["net/final.weight"][:3]
    with pytest.raises(ValueError, match="shape"):
        load_vision(arrays)


def _shifted_head(task: DoorTask, pose: np.ndarray) -> dict[str, np.ndarray]:
    """Vision arrays whose pose head sees every image the same: the door's true points at
    `pose`, 3 cm along x."""
    task.apply_instance(pose)
    data = task.new_data(pose)
    mujoco.mj_forward(task.model, data)
    arrays = _vision_arrays()
    seen = task.object_points(data) + np.array([0.03, 0.0, 0.0])
    arrays["head/weight"] = np.zeros((18, 64), np.float32)
    arrays["head/bias"] = np.concatenate([seen.ravel(), np.zeros(9)]).astype(np.float32)
    return arrays


def test_a_rollout_records_how_far_the_pose_head_saw_the_object_from_its_first_image():
    task = DoorTask()
    pose = task.spec.instances.center
    arrays = _shifted_head(task, pose)
    net, head = load_vision(arrays)
    task.use_vision(Eyes(task, net, 64, 80, head))
    noise = np.zeros((2, task.T, task.spec.dU))
    task.rollout(pose, controller_actor(task.demonstration(pose, 1.0)), noise)
    np.testing.assert_allclose(task.last_pose_errors, [0.03, 0.03], atol=1e-6)
    task.eyes.close()
    state_based = DoorTask()
    state_based.rollout(pose, controller_actor(state_based.demonstration(pose, 1.0)), noise)
    assert state_based.last_pose_errors is None


@pytest.mark.parametrize("camera_input", ["features+pose", "pose"])
def test_with_the_estimated_pose_a_rollout_observes_the_pose_the_head_reads(camera_input):
    """A head that sees every image the door 3 cm along x: the observation holds that pose
    after the state (and the feature points before it, or none), for the worker and the
    learner's spec alike; observing the pose alone, only the first image is rendered."""
    pose = DoorTask().spec.instances.center + np.array([0.02, -0.01, 0.2])
    arrays = _shifted_head(DoorTask(), pose)
    options = {"observation": "vision", "first_image": False, "camera_input": camera_input}
    sim = make_simulator("door", options, arrays)
    spec = task_plugin("door").define(read_options("door", options), 1.0).spec
    features = 64 if camera_input == "features+pose" else 0
    assert sim.spec.dO == spec.dO == features + DX + 3
    noise = np.random.default_rng(1).standard_normal((2, sim.T, sim.spec.dU))
    batch = sim.rollout(pose, controller_actor(sim.demonstration(pose, 1.0)), noise)
    np.testing.assert_array_equal(batch.O[:, :, features : features + DX], batch.X)
    expected = pose + np.array([0.03, 0.0, 0.0])
    for sample in batch.O:
        np.testing.assert_allclose(sample[:, -3:], np.tile(expected, (sim.T, 1)), atol=1e-5)
    assert sim.eyes.timing.frames == (2 * sim.T if features else 2)
    sim.eyes.close()
    net, head = load_vision(arrays)
    with pytest.raises(ValueError, match="pose head"):
        Eyes(DoorTask(), net, 64, 80, camera_input="pose")
    with pytest.raises(ValueError, match="camera_input 'depth'"):
        Eyes(DoorTask(), net, 64, 80, head, camera_input="depth")


@pytest.mark.parametrize("close", [True, False])
def test_a_camera_simulator_closed_on_its_own_thread_leaves_its_finaliser_nothing(
    close, monkeypatch
):
    """A worker's (or the learner's referee's) simulator renders on the thread that made
    it; left to the garbage collector on another thread, its EGL context cannot be made
    current there (EGL_BAD_ACCESS): close_simulator, on its own thread, frees it first."""
    made = {}

    def on_a_thread() -> None:
        options = {"observation": "vision", "camera_input": "pose", "first_image": False}
        sim = make_simulator("door", options, _vision_arrays())
        pose = sim.spec.instances.center
        sim.rollout(
            pose, controller_actor(sim.demonstration(pose, 1.0)), np.zeros((1, sim.T, sim.spec.dU))
        )
        if close:
            close_simulator(sim)
        made["sim"] = sim

    thread = threading.Thread(target=on_a_thread)
    thread.start()
    thread.join()
    raised = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: raised.append(repr(u.exc_value)))
    del made["sim"]
    gc.collect()
    if close:
        assert raised == []
    else:  # the failure it prevents
        assert any("EGL_BAD_ACCESS" in r for r in raised)
