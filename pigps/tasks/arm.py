"""The arm tasks as the algorithm sees them (plain data; the simulation is in workers/).

State x (dX = 34): joint angles (7) and velocities (7), finger closure and rate (2),
three points on the hand (9) and their velocities (9). Action u (dU = 8): seven joint
torques and the finger force. Observation o (dO = 37): x and the object's pose
(x, y, yaw). The instance is that pose. With the task option `observation = "vision"`
the pose is not observed: o holds the camera image's 32 feature points now and at the
episode's first step, then x (dO = 64 + 64 + 34 = 162; 98 without the option
`first_image`). The option `camera_input` adds the pose the pre-trained pose head reads
from the first image after x (+3, "features+pose"), or observes that pose instead of
the feature points ("pose": o = [x, estimated pose], laid out as the state-based o).
With the task option `relative_points` the observation also holds the hand's three
points minus where they are when the hand takes hold of the object (dO = 46): GPS's
end-effector points relative to the target, which make reaching a pose a function of
the remaining error rather than of the pose.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pigps.tasks.spec import InstanceSpace, TaskSpec

DX, DU, DO = 34, 8, 37
HAND_POINTS = slice(16, 25)  # the state's three hand points, [9]
# The open gripper's distance between its fingers' centres, metres (workers/mjcf.arm_xml);
# the bottle's task option `finger_gap` sets it within FINGER_GAP_RANGE.
FINGER_GAP = 0.10
FINGER_GAP_RANGE = (0.07, 0.20)
RELATIVE_POINTS_DIM = 9
FEATURE_POINTS_DIM = 64  # 32 feature points (x, y) of the vision layers (pigps.vision)
VISION_DO = 2 * FEATURE_POINTS_DIM + DX  # now, the first step's, the robot state
POSE_PARAMS = 3  # the object's pose (x, y, yaw): observed, or estimated from the camera

DOOR = TaskSpec(
    name="door",
    T=100,
    dX=DX,
    dU=DU,
    dO=DO,
    instances=InstanceSpace(
        ("x", "y", "yaw"), low=[0.44, -0.04, -np.pi / 6], high=[0.60, 0.04, np.pi / 6]
    ),
)
BOTTLE = TaskSpec(
    name="bottle",
    T=200,
    dX=DX,
    dU=DU,
    dO=DO,
    instances=InstanceSpace(
        ("x", "y", "yaw"), low=[0.35, -0.30, -np.pi / 3], high=[0.65, 0.10, np.pi / 3]
    ),
)
SPECS = {"door": DOOR, "bottle": BOTTLE}


def arm_spec(
    name: str,
    relative_points: bool = False,
    observation: str = "state",
    first_image: bool = True,
    camera_input: str = "features",
) -> TaskSpec:
    """The spec of arm task `name`: its observation the state and the object's pose
    (`state`) or the state and the camera's feature points now and at the first step
    (`vision`, VISION_DO; now only without `first_image`; `camera_input` "features+pose"
    adds the pose the pose head sees, "pose" observes only that), widened by the relative
    hand points."""
    spec = SPECS[name]
    dO, image_columns = spec.dO, 0
    if observation == "vision" and camera_input != "pose":
        dO = VISION_DO - FEATURE_POINTS_DIM * (not first_image)
        dO += POSE_PARAMS * (camera_input == "features+pose")
        image_columns = FEATURE_POINTS_DIM
    return replace(spec, dO=dO + RELATIVE_POINTS_DIM * relative_points, image_columns=image_columns)


DEMO_SPREAD = 0.6


def demo_poses(spec: TaskSpec, n: int = 5, spread: float = DEMO_SPREAD) -> np.ndarray:
    """The n demonstrated poses: the centre, then corners of the box that spans `spread`
    (default 60%) of every pose parameter's range about the centre.

    The first four corners are a regular tetrahedron (x * y * yaw > 0), so five demos
    vary every pose parameter independently: with corners like (1, 1, 1), (-1, -1, -1),
    (1, -1, -1), (-1, 1, 1), y and yaw would move together and the global policy would
    never see a door whose yaw and offset disagree. -> [n, 3]
    """
    if not 0 < spread <= 1:
        raise ValueError(f"the demonstrations' spread must be in (0, 1], got {spread}")
    space = spec.instances
    half = 0.5 * spread * (space.high - space.low)
    corners = np.array(
        [
            [1, 1, 1],
            [1, -1, -1],
            [-1, 1, -1],
            [-1, -1, 1],
            [-1, -1, -1],
            [-1, 1, 1],
            [1, -1, 1],
            [1, 1, -1],
        ]
    )
    poses = [space.center] + [space.center + c * half for c in corners]
    if not 1 <= n <= len(poses):
        raise ValueError(f"between 1 and {len(poses)} demonstrated poses, got {n}")
    return np.array(poses[:n])
