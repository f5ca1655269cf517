"""Bottle pick-and-place: pick a flat bottle anywhere in a 30 x 40 cm area, place it
upright at the goal.

The instance is the bottle's starting pose (x, y, yaw): x in 0.50 +- 0.15 m, y in
-0.10 +- 0.20 m, yaw +- 60 deg (120 deg in all; the gripper is symmetric under a half
turn, so this covers every grasp orientation). Cost: the squared distance of three
points on the bottle's axis (bottom, middle, top) from their goal positions at the end,
plus small joint-velocity and control costs at every step. Success: at the end the
bottle stands upright (tilt < 15 deg), within 4 cm of the goal, released on the table.
The gripper's opening (`finger_gap`, default 10 cm between the fingers' centres) sets how
far the hand may miss the bottle sideways and still straddle it. `hand_yaw_follow` sets
how far the demonstrated hand turns with the bottle's yaw (1: fingers across the
bottle's narrow side at every yaw; 0: the same hand orientation at every pose, the
closing fingers turning the bottle into line).
"""

from __future__ import annotations

import mujoco
import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.tasks.arm import BOTTLE, FINGER_GAP
from workers.arm_env import HOME, ArmTask
from workers.mjcf import SHOULDER_CAMERA, SHOULDER_POS, TORQUE_LIMITS, aimed_camera, scene_xml

TABLE_TOP = 0.12
HALF = np.array([0.03, 0.0225, 0.08])  # bottle half sizes: 6 x 4.5 x 16 cm
GOAL = np.array([0.42, 0.32])
AXIS_POINTS = np.array([[0.0, 0.0, -HALF[2]], [0.0, 0.0, 0.0], [0.0, 0.0, HALF[2]]])
# The hand's ee above the bottle's centre at the grasp: slightly above its centre of mass.
# The palm's underside (7 cm above ee) then reaches into the cap, so in the demonstrations
# the palm comes to rest on the cap, 2 cm above this target, as the fingers close.
GRASP_HEIGHT = 0.03
GRASP_TURN = np.pi  # the hand's yaw relative to the bottle's (see BottleTask.grasp_yaw)
SUCCESS_DISTANCE = 0.04
L1_ALPHA = 1e-4  # m^2: the ramp's l1 term is quadratic within about a centimetre
SUCCESS_TILT = np.deg2rad(15.0)
# reach_weight's window: the steps about the demonstrations' grasp (the hand reaches the
# grasp height and the fingers close at step 50).
REACH_STEPS = range(45, 56)

# camera_view="table": the shoulder camera from the same place, aimed at the bottle's
# table and zoomed (50 -> 30 deg), so the bottle is larger in the image: the recorded
# bottle and hand points of every pre-training image fill the frame with a 6 pixel margin
# at 64x80, where the shoulder view leaves two thirds of it to the floor and the sky.
CAMERAS = {
    "shoulder": SHOULDER_CAMERA,
    "table": aimed_camera("shoulder", SHOULDER_POS, np.array([0.43, -0.03, 0.35]), 30),
}

# bottle_label: the bottle's two narrow ends (normal to its long side, x) in yellow, 1 mm
# proud of the box, visual only (no contact, no mass: the physics is the same bit for bit).
_LABEL = "".join(
    f'<geom type="box" size="0.0005 {HALF[1] - 0.001} {HALF[2] - 0.001}" '
    f'pos="{side * (HALF[0] + 0.0005)} 0 0" rgba=".95 .85 .1 1" contype="0" conaffinity="0" '
    'mass="0"/>'
    for side in (-1, 1)
)
# bottle_two_tone: the bottle's +x half (its narrow end and half of each other face) in
# yellow, 0.5 mm proud, visual only. Unlike the two ends' label above it is not the same
# under a half turn, so the centres of its yellow and blue halves, 3 cm apart, show the turn.
_HALF_LABEL = (
    f'<geom type="box" size="{HALF[0] / 2 + 0.0005} {HALF[1] + 0.0005} {HALF[2] + 0.0005}" '
    f'pos="{HALF[0] / 2} 0 0" rgba=".95 .85 .1 1" contype="0" conaffinity="0" mass="0"/>'
)

_OBJECTS = f"""
<body name="table" pos="0.5 0.05 {TABLE_TOP / 2}">
  <geom type="box" size="0.3 0.42 {TABLE_TOP / 2}" rgba=".55 .45 .35 1"
        friction="0.8 0.005 0.0001"/>
</body>
<site name="goal" pos="{GOAL[0]} {GOAL[1]} {TABLE_TOP + 0.001}" type="cylinder" size="0.04 0.001"
      rgba="0 .8 0 .5"/>
<body name="bottle" pos="0.5 -0.1 {TABLE_TOP + HALF[2]}">
  <freejoint name="bottle"/>
  <geom name="bottle" type="box" size="{HALF[0]} {HALF[1]} {HALF[2]}" mass="0.3"
        friction="1.2 0.01 0.001" condim="4" rgba=".2 .45 .85 1"/>
  <geom type="cylinder" size="0.012 0.02" pos="0 0 {HALF[2] + 0.02}" mass="0.02"
        rgba=".9 .9 .9 1"/>
  {{label}}
</body>
"""


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class BottleTask(ArmTask):
    task_name = "bottle"
    nominal = BOTTLE.instances.center

    def __init__(
        self,
        final_weight: float = 100.0,
        velocity_weight: float = 1e-3,
        control_weight: float = 1e-3,
        demo_pauses: bool = False,
        relative_points: bool = False,
        finger_gap: float = FINGER_GAP,
        hand_yaw_follow: float = 1.0,
        camera_view: str = "shoulder",
        final_l1_weight: float = 0.0,
        label: bool = False,
        reach_weight: float = 0.0,
        two_tone: bool = False,
    ):
        if camera_view not in CAMERAS:
            raise ValueError(f"camera_view {camera_view!r}: one of {sorted(CAMERAS)}")
        super().__init__(
            scene_xml(
                _OBJECTS.replace(
                    "{label}", (_LABEL if label else "") + (_HALF_LABEL if two_tone else "")
                ),
                finger_gap=finger_gap,
                shoulder=CAMERAS[camera_view],
            ),
            demo_pauses,
            relative_points,
        )
        m = self.model
        self.bottle = m.body("bottle").id
        self.bottle_q = m.jnt_qposadr[m.joint("bottle").id]
        self.weights = final_weight, velocity_weight, control_weight
        self.final_l1_weight = final_l1_weight
        self.reach_weight = reach_weight
        self.hand_yaw_follow = hand_yaw_follow
        self.torque_scale = np.append(TORQUE_LIMITS, 40.0)
        self.goal_points = np.array([GOAL[0], GOAL[1], TABLE_TOP + HALF[2]]) + AXIS_POINTS

    # -- instance -------------------------------------------------------------------
    def apply_instance(self, params: np.ndarray) -> None:
        """The bottle is a free body: its pose is set per rollout in `reset_data`."""

    def reset_data(self, data: mujoco.MjData, params: np.ndarray) -> None:
        self._reset_arm(data, finger=0.0)
        x, y, yaw = params
        adr = self.bottle_q
        data.qpos[adr : adr + 3] = [x, y, TABLE_TOP + HALF[2]]
        data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(self.model, data)

    def bottle_points(self, data: mujoco.MjData) -> np.ndarray:
        """[3, 3]: the bottle's bottom, middle and top points in the world."""
        R = data.xmat[self.bottle].reshape(3, 3)
        return data.xpos[self.bottle] + AXIS_POINTS @ R.T

    def object_points(self, data: mujoco.MjData) -> np.ndarray:
        """[3, 3]: the bottle's centre, a point 3 cm along its long side and its top:
        its position, yaw and tilt (AXIS_POINTS alone are blind to yaw)."""
        local = np.array([[0.0, 0.0, 0.0], [HALF[0], 0.0, 0.0], [0.0, 0.0, HALF[2]]])
        R = data.xmat[self.bottle].reshape(3, 3)
        return data.xpos[self.bottle] + local @ R.T

    def pose_from_points(self, points: np.ndarray) -> np.ndarray:
        along = points[1] - points[0]  # the long side: (cos yaw, sin yaw, 0) x HALF[0]
        return np.array([points[0][0], points[0][1], float(np.arctan2(along[1], along[0]))])

    def tilt(self, data: mujoco.MjData) -> float:
        return float(np.arccos(np.clip(data.xmat[self.bottle].reshape(3, 3)[2, 2], -1.0, 1.0)))

    # -- cost -----------------------------------------------------------------------
    def readings(self, data: mujoco.MjData) -> np.ndarray:
        """[18]: qvel (7), the bottle's three axis points (9) and the hand's `ee` x, y (2)."""
        hand_xy = data.site_xpos[self.ee_site, :2]
        return np.concatenate([data.qvel[self.arm_dofs], self.bottle_points(data).ravel(), hand_xy])

    def costs(self, readings: np.ndarray, t: int, U: np.ndarray, params: np.ndarray) -> np.ndarray:
        w_final, w_vel, w_u = self.weights
        qd = readings[:, :7]
        cost = w_vel * np.sum(qd**2, axis=1) + w_u * np.sum((U / self.torque_scale) ** 2, axis=1)
        if self.reach_weight and t in REACH_STEPS:
            # The hand's sideways miss of the bottle's middle while the fingers close:
            # where no sample lifts the bottle the final cost hardly differs between
            # them, and this tells PI² which came nearer to a grasp.
            miss = readings[:, 16:18] - readings[:, 10:12]
            cost = cost + self.reach_weight / len(REACH_STEPS) * np.sum(miss**2, axis=1)
        if t == self.T - 1:
            points = readings[:, 7:16].reshape(-1, 3, 3)
            # Summed as ever: a reordered sum moves the last bits, and contacts amplify them.
            cost = cost + w_final * np.sum((points - self.goal_points) ** 2, axis=(1, 2))
            if self.final_l1_weight:
                squared = np.sum((points - self.goal_points) ** 2, axis=2)  # [N, 3] d_p^2
                cost = cost + self.final_l1_weight * np.sqrt(L1_ALPHA + squared).sum(axis=1)
        return cost

    def success(self, data: mujoco.MjData, params: np.ndarray) -> bool:
        centre = data.xpos[self.bottle]
        near = np.linalg.norm(centre[:2] - GOAL) < SUCCESS_DISTANCE
        on_table = abs(centre[2] - (TABLE_TOP + HALF[2])) < 0.01
        return bool(near and on_table and self.tilt(data) < SUCCESS_TILT)

    def touched(self, readings: np.ndarray) -> np.ndarray:
        """Grasped or partly grasped: the bottle's middle lifted off the table by 1 cm."""
        return readings[:, 7 + 5] > TABLE_TOP + HALF[2] + 0.01

    def outcome(self, data: mujoco.MjData, touched: bool, succeeded: bool) -> str:
        if succeeded:
            return "placed"
        if not touched:
            return "never lifted"
        if data.xpos[self.bottle][2] > TABLE_TOP + HALF[2] + 0.01:
            return "still held"
        if self.tilt(data) >= SUCCESS_TILT:
            return "fell over"
        return "placed off the goal"

    # -- demonstration ----------------------------------------------------------------
    def _hand(self, yaw: float) -> np.ndarray:
        """Hand pointing down, fingers across the bottle's narrow side (its local y)."""
        R_local = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        return _yaw(yaw) @ R_local

    def grasp_yaw(self, yaw: float) -> float:
        """The hand's yaw grasping a bottle of `yaw`: hand_yaw_follow times the bottle's
        yaw, turned by GRASP_TURN.

        With hand_yaw_follow 1 the fingers close across the bottle's narrow side. With
        0 the hand keeps one orientation: the box's diagonal (7.5 cm) fits the open
        gripper, and the closing fingers turn the bottle into line with them. The paper
        (V-C) saw its learned bottle policy do this, grasping with "only a slight change
        of the orientation", and a network imitates a fixed hand across poses far
        better (docs/bottle.md, the imitation ceiling's "hand fixed" row).

        The gripper is symmetric under a half turn, so yaw and yaw + pi grasp alike,
        and yaw + pi is reachable over the whole range; choosing per pose whichever
        IK reached first turned the hand by pi between poses inside the range, and
        the global policy, which interpolates between demonstrations, grasped crosswise
        there (`tests/workers/test_bottle.py` checks the grasp is continuous)."""
        return self.hand_yaw_follow * yaw + GRASP_TURN

    def target_hand(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The grasp: at GRASP_HEIGHT above the bottle's centre, turned by grasp_yaw."""
        x, y, yaw = params
        return np.array([x, y, TABLE_TOP + HALF[2] + GRASP_HEIGHT]), self._hand(self.grasp_yaw(yaw))

    def demo_waypoints(self, params: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """The demonstration's (time step, joint angles [7]) waypoints for a bottle pose:
        above the bottle, grasp, lifted, over the goal, placed, retreated."""
        (x, y, grasp_z), hand = self.target_hand(params)
        targets = (
            (30, [x, y, grasp_z + 0.15]),
            (50, [x, y, grasp_z]),
            (80, [x, y, grasp_z + 0.12]),
            (120, [*GOAL, grasp_z + 0.12]),
            (140, [*GOAL, grasp_z + 0.005]),
            (175, [*GOAL, grasp_z + 0.15]),
        )
        q = HOME
        waypoints = []
        for t, pos in targets:
            q = self.ik(np.array(pos), hand, q)
            waypoints.append((t, q))
        return waypoints

    def demonstration(self, params: np.ndarray, variance: float) -> LinearGaussianController:
        """Reach above the bottle, descend, squeeze, lift, carry, lower, release, retreat.

        The fingers close as the hand reaches the grasp height and open as the bottle
        touches down. Closing earlier, their friction on the bottle stopped the descent
        and the arm rested on the bottle until the path rose again: a pause, and so a
        fixed point of the global policy (see `ArmTask.path`).
        """
        waypoints = self.demo_waypoints(params)
        q_des, qd_des = self.path(waypoints)
        closed = np.zeros(self.T)
        closed[50:140] = self.model.jnt_range[self.model.joint("finger_l").id, 1]
        squeeze = np.where(closed > 0, 12.0, -3.0)
        return self.tracking_controller(q_des, qd_des, closed, variance, finger_force=squeeze)
