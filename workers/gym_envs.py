"""Gymnasium environments of the arm tasks: `pigps/Door-v0` and `pigps/Bottle-v0`.

One episode is one rollout of T control steps at 20 Hz on a random pose (or
`options={"pose": [x, y, yaw]}`); reward = -cost; truncated at T. The observation is the
task's (the robot state and the object's pose), or with `observation="pixels"` a dict of
the shoulder camera's image (`camera_height` x `camera_width`, uint8 RGB) and the robot
state alone, which `render_mode="rgb_array"` then renders too.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pigps.tasks.arm import FINGER_GAP
from workers.arm_env import ArmTask


class ArmEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: ArmTask,
        render_mode: str | None = None,
        observation: str = "state",
        camera_height: int = 64,
        camera_width: int = 80,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if observation not in ("state", "pixels"):
            raise ValueError(f"observation must be 'state' or 'pixels', got {observation!r}")
        self.task = task
        self.render_mode = render_mode
        spec = task.spec
        self._camera = None
        if observation == "pixels":
            from workers.camera import Camera

            self._camera = Camera(task.model, camera_height, camera_width)
            image = spaces.Box(0, 255, shape=(camera_height, camera_width, 3), dtype=np.uint8)
            state = spaces.Box(-np.inf, np.inf, shape=(spec.dX,), dtype=np.float64)
            self.observation_space = spaces.Dict({"image": image, "state": state})
        else:
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(spec.dO,), dtype=np.float64)
        self.action_space = spaces.Box(
            task.ctrl_lo.astype(np.float64), task.ctrl_hi.astype(np.float64), dtype=np.float64
        )
        self._renderer = None
        self._data = None
        self._pose = task.nominal.copy()
        self._t = 0

    def _obs(self) -> np.ndarray | dict[str, np.ndarray]:
        x = self.task.state(self._data)
        if self._camera is not None:
            return {"image": self._camera.frame(self._data), "state": x}
        return self.task.observe(x, self._pose)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        space = self.task.instances
        if options and "pose" in options:
            pose = np.asarray(options["pose"], dtype=np.float64)
            if pose.shape != (3,) or not space.contains(pose):
                raise ValueError(f"pose must be [x, y, yaw] within {space.low}..{space.high}")
        else:
            pose = space.sample(self.np_random, 1)[0]
        self._pose = pose
        self.task.apply_instance(pose)
        self._data = self.task.new_data(pose)
        self._t = 0
        return self._obs(), {"pose": pose.copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._data is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        self.task.apply_instance(self._pose)
        self.task.step(self._data, action)
        cost = self.task.step_cost(self._data, self._t, action, self._pose)
        self._t += 1
        truncated = self._t >= self.task.T
        info = {"success": self.task.success(self._data, self._pose) if truncated else False}
        return self._obs(), -cost, False, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self._data is None:
            return None
        if self._camera is not None:  # what the policy sees
            return self._camera.frame(self._data)
        if self._renderer is None:
            from workers.render import FrameRenderer

            self._renderer = FrameRenderer(self.task)
        return self._renderer.frame(self._data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._camera is not None:
            self._camera.close()
            self._camera = None


def make_door(
    render_mode: str | None = None, relative_points: bool = False, **camera: Any
) -> ArmEnv:
    """camera: observation ("state" or "pixels"), camera_height, camera_width."""
    from workers.door import DoorTask

    return ArmEnv(DoorTask(relative_points=relative_points), render_mode, **camera)


def make_bottle(
    render_mode: str | None = None,
    relative_points: bool = False,
    finger_gap: float = FINGER_GAP,
    hand_yaw_follow: float = 1.0,
    camera_view: str = "shoulder",
    **camera: Any,
) -> ArmEnv:
    """hand_yaw_follow matters to the observation with relative_points: it sets the grasp
    the relative points are measured from (`BottleTask.grasp_yaw`); camera_view: "shoulder"
    or "table" (`BottleOptions`); camera: as make_door."""
    from workers.bottle import BottleTask

    task = BottleTask(
        relative_points=relative_points,
        finger_gap=finger_gap,
        hand_yaw_follow=hand_yaw_follow,
        camera_view=camera_view,
    )
    return ArmEnv(task, render_mode, **camera)


def register() -> None:
    """Register the environments with gymnasium (idempotent)."""
    for env_id, entry in (("pigps/Door-v0", make_door), ("pigps/Bottle-v0", make_bottle)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry, max_episode_steps=None)


register()
