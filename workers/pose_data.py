"""Labelled camera images for pre-training the vision layers (paper IV-D).

Two kinds, as the paper collects them, each image labelled with both poses the
simulator knows (world frame, metres): the object's three points (`ArmTask.object_points`,
standing in for the paper's PPF estimator) and the hand's (`ArmTask.hand_points`, its
forward kinematics) -> labels [N, 18].

- `objects`: the object at random poses of the full range, the arm in varied postures
  about its home posture;
- `task`: frames of the robot executing the task: each pose's demonstration controller
  rolled out under exploration noise, as PI² samples it.

A batch is a function of (task, kind, seed, count, image size): a worker can render it
as a job, and the same job gives the same images anywhere.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

import mujoco
import numpy as np

from pigps.actors import controller_actor
from pigps.samples import standard_noise
from workers.arm_env import HOME, ArmTask
from workers.camera import Camera
from workers.mjcf import ARM_JOINTS
from workers.visuals import randomised

Kind = Literal["objects", "task"]
KINDS: tuple[Kind, ...] = ("objects", "task")
POSTURE_RANGE = 0.5  # rad about HOME, per arm joint, of the `objects` images' postures
TASK_EVERY = 4  # `task` images: every 4th control step of each rollout
TASK_VARIANCE = 3.0  # Nm², the exploration of the rollouts the `task` images come from


def labels(task: ArmTask, data: mujoco.MjData) -> np.ndarray:
    """[18]: the object's three points, then the hand's, world frame."""
    return np.concatenate([task.object_points(data).ravel(), task.hand_points(data).ravel()])


def render_batch(
    task: ArmTask, camera: Camera, kind: Kind, seed: int, count: int
) -> tuple[np.ndarray, np.ndarray]:
    """`count` labelled images of `kind` -> images [count, H, W, 3] uint8, labels
    [count, 18] float32. Deterministic given the arguments."""
    if kind not in KINDS:
        raise ValueError(f"image kind must be one of {KINDS}, got {kind!r}")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rng = np.random.default_rng(seed)
    render = _objects if kind == "objects" else _task
    looks_rng = np.random.default_rng([seed, 1])  # its own stream: the same poses either way
    looks = (lambda model: randomised(model, looks_rng)) if task.visual_randomisation else None
    images, poses = render(task, camera, rng, count, looks or _as_they_are)
    return np.stack(images[:count]), np.stack(poses[:count]).astype(np.float32)


@contextmanager
def _as_they_are(model: mujoco.MjModel) -> Iterator[None]:
    yield


def _objects(task: ArmTask, camera: Camera, rng: np.random.Generator, count: int, looks):
    model = task.model
    lo, hi = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS]].T
    images, poses = [], []
    for pose in task.spec.instances.sample(rng, count):
        task.apply_instance(pose)
        data = task.new_data(pose)
        q = HOME + rng.uniform(-POSTURE_RANGE, POSTURE_RANGE, size=len(HOME))
        data.qpos[task.arm_qpos] = np.clip(q, lo, hi)
        data.qpos[task.finger_qpos] = rng.uniform(0.0, 0.03)
        with looks(model):
            mujoco.mj_forward(model, data)  # the camera's place, jittered or not
            images.append(camera.frame(data))
        poses.append(labels(task, data))
    return images, poses


def _task(task: ArmTask, camera: Camera, rng: np.random.Generator, count: int, looks):
    spec = task.spec
    images, poses = [], []
    while len(images) < count:
        pose = spec.instances.sample(rng, 1)[0]
        controller = task.demonstration(pose, TASK_VARIANCE)
        actor = controller_actor(controller)
        noise = standard_noise(int(rng.integers(2**31)), 1, spec.T, spec.dU, smoothing=2.0)[0]
        task.apply_instance(pose)
        with looks(task.model):
            data = task.new_data(pose)
            for t in range(spec.T):
                if t % TASK_EVERY == 0:
                    images.append(camera.frame(data))
                    poses.append(labels(task, data))
                x = task.state(data)
                u = actor(t, x[None], task.observe(x, pose)[None], noise[t][None])[0]
                task.step(data, u)
    return images, poses
