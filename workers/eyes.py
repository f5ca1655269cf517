"""A worker's eyes: what a visuomotor policy observes, computed where the pixels are.

The N samples of a job are rendered in lockstep, and the frozen vision layers run once
per control step on the batch; the observation carries the 32 feature points of the
current image and of the episode's first (the paper keeps those for occlusions by the
arm), then the robot state: o = [f_t (64), f_0 (64), x (34)], never the object's pose
(without `first_image`, o = [f_t, x]). With `camera_input` "features+pose" the object's
pose that the pose head reads from each sample's first image follows x (where the
state-based observation has the true pose); with "pose" o = [x, that pose].
With the task option `relative_points` the hand's points relative to the grasp follow,
the grasp placed where the pose head predicts the object from the first image. With
`camera_steps` K the camera looks at steps 0..K-1 only; f_t is then f_(K-1) for t >= K.

Where the vision layers are trained end-to-end, the eyes see through the policy's own
(`see_through`) and keep each step's images for the learner (`keep_frames`).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from pigps.tasks.arm import HAND_POINTS
from pigps.vision import POSE_DIM, FeatureNet, default_device, features
from workers.arm_env import ArmTask
from workers.camera import Camera

CAMERA_INPUTS = ("features", "features+pose", "pose")  # the task option camera_input


@dataclass
class EyesTiming:
    """Seconds spent rendering and in the vision layers, summed over rollouts."""

    render_s: float = 0.0
    cnn_s: float = 0.0
    frames: int = 0
    extra: dict = field(default_factory=dict)


class Eyes:
    """Observes a task's samples through its camera and the frozen `net`.

    head: the pose head of pre-training ([64] -> [18], metres), needed only with
    relative points. The first image's features are taken at t = 0 of each rollout.
    precision: the vision layers' number format (`pigps.vision.inference_dtype`).
    first_image: whether the observation holds the first image's features too.
    camera_input: "features", "features+pose" or "pose" (the task option).
    camera_steps: the camera looks at the first camera_steps steps only (None: every step).
    camera_samples: the camera's multisamples a pixel (`workers.camera.Camera`).
    """

    def __init__(
        self,
        task: ArmTask,
        net: FeatureNet,
        height: int,
        width: int,
        head: torch.nn.Linear | None = None,
        precision: str = "float32",
        first_image: bool = True,
        camera_input: str = "features",
        camera_steps: int | None = None,
        camera_samples: int = 0,
    ):
        if camera_input not in CAMERA_INPUTS:
            raise ValueError(f"camera_input {camera_input!r}: one of {', '.join(CAMERA_INPUTS)}")
        if camera_steps is not None and camera_steps < 1:
            raise ValueError(f"camera_steps must be at least 1, got {camera_steps}")
        if (task.relative_points or camera_input != "features") and head is None:
            raise ValueError("relative points or an estimated pose need the pose head")
        self.task = task
        # The batched CNN on CUDA when present, in the run's precision (bfloat16 where native).
        self.net = net.to(default_device()).freeze(precision)
        self.precision = precision
        self.net_digest = ""  # that of the policy's layers `see_through` installed
        self.keep_frames = False  # keep every image of a rollout (`take_frames`)
        self._frames: list[np.ndarray] = []
        self.head = head
        self.first_image = first_image
        self.camera_input = camera_input
        self.camera_steps = camera_steps
        self._last: np.ndarray | None = None  # the last image's features, with camera_steps
        self.camera = Camera(task.model, height, width, samples=camera_samples)
        self.timing = EyesTiming()
        self._first: np.ndarray | None = None
        self._target: np.ndarray | None = None
        self._pose: np.ndarray | None = None  # [N, 3], with the estimated pose
        # The pose head's object points from each sample's first image: [N, 3, 3].
        self.first_object_points: np.ndarray | None = None

    def features(self, datas: list[mujoco.MjData]) -> np.ndarray:
        """The current image's feature points of each sample: [N, 64] float32."""
        start = time.perf_counter()
        frames = self.camera.frames(datas)
        if self.keep_frames:
            self._frames.append(frames)
        rendered = time.perf_counter()
        f = features(self.net, frames)
        self.timing.render_s += rendered - start
        self.timing.cnn_s += time.perf_counter() - rendered
        self.timing.frames += len(datas)
        return f

    def observe(self, t: int, datas: list[mujoco.MjData], X: np.ndarray) -> np.ndarray:
        """X: [N, dX] -> O: [N, dO] at time step t (t = 0 starts a rollout). Observing only
        the estimated pose, the camera looks at the first step alone."""
        sees_features = self.camera_input != "pose"
        if t == 0:
            self._frames = []
        looks = self.camera_steps is None or t < self.camera_steps
        if t == 0 or (sees_features and looks):
            f = self.features(datas).astype(np.float64)
            self._last = f
        elif sees_features:  # past camera_steps: the last image's, and its frames again
            assert self._last is not None, "a rollout observes t = 0 first"
            f = self._last
            if self.keep_frames:
                self._frames.append(self._frames[-1])
        if t == 0:
            self._first = f
            self.first_object_points = self.predicted_points(f)[:, :9].reshape(-1, 3, 3)
            if self.camera_input != "features":
                self._pose = np.stack(
                    [self.task.pose_from_points(p) for p in self.first_object_points]
                )
            if self.task.relative_points:
                self._target = self.task.target_points(self.predicted_pose(f[0]))
        assert self._first is not None, "a rollout observes t = 0 first"
        O = []
        if sees_features:
            O += [f, self._first] if self.first_image else [f]
        O.append(X)
        if self.camera_input != "features":
            O.append(self._pose)
        if self.task.relative_points:
            O.append(X[:, HAND_POINTS] - self._target)
        return np.concatenate(O, axis=1)

    def take_frames(self) -> np.ndarray | None:
        """The images kept during the last rollout: [N, T, H, W, 3] uint8; None unless
        `keep_frames` (and then it starts afresh)."""
        if not self.keep_frames:
            return None
        if self.camera_input == "pose":
            raise ValueError("an eye that sees only the first image keeps no image per step")
        frames, self._frames = np.stack(self._frames, axis=1), []
        return frames

    def see_through(self, net: FeatureNet) -> None:
        """Observe with (a frozen copy of) `net`, the policy's own layers, from now on."""
        digest = net.digest()
        if digest != self.net_digest:
            self.net = copy.deepcopy(net).to(default_device()).freeze(self.precision)
            self.net_digest = digest

    def predicted_points(self, feature_points: np.ndarray) -> np.ndarray:
        """The pose head's object and hand points: [N, 64] -> [N, 18] (metres); NaN
        without a head."""
        if self.head is None:
            return np.full((len(feature_points), POSE_DIM), np.nan)
        with torch.no_grad():
            points = self.head(torch.as_tensor(feature_points, dtype=torch.float32))
        return points.numpy().astype(np.float64)

    def predicted_pose(self, feature_points: np.ndarray) -> np.ndarray:
        """The object's pose (x, y, yaw) the pose head sees in one image's features."""
        assert self.head is not None
        points = self.predicted_points(np.asarray(feature_points)[None])[0]
        return self.task.pose_from_points(points[:9].reshape(3, 3))

    def close(self) -> None:
        self.camera.close()


def load_vision(arrays: dict[str, np.ndarray]) -> tuple[FeatureNet, torch.nn.Linear]:
    """The network and pose head of `services.pretrain`'s vision.safetensors arrays
    ("net/..." and "head/weight", "head/bias"); ValueError if they do not fit."""
    net = FeatureNet()
    net.load_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("net/")})
    try:
        weight, bias = arrays["head/weight"], arrays["head/bias"]
    except KeyError as exc:
        raise ValueError(f"the vision arrays lack the pose head ({exc})") from None
    if weight.shape != (POSE_DIM, 64) or bias.shape != (POSE_DIM,):
        raise ValueError(f"pose head of shape {weight.shape}, {bias.shape}")
    if not (np.isfinite(weight).all() and np.isfinite(bias).all()):
        raise ValueError("the pose head has non-finite values")
    head = torch.nn.Linear(64, POSE_DIM)
    with torch.no_grad():
        head.weight.copy_(torch.from_numpy(np.array(weight, np.float32)))
        head.bias.copy_(torch.from_numpy(np.array(bias, np.float32)))
    return net.freeze(), head.eval()
