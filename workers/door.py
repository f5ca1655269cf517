"""Door opening: a hinged door with a spring-loaded lever handle and a latch.

The door (0.5 x 0.8 m) hangs in a frame whose pose (x, y, yaw) is the instance:
x in 0.52 +- 0.08 m, y in 0.0 +- 0.04 m, yaw +- 30 deg. It opens away from the robot.
The latch holds the door shut (an equality constraint on its hinge) until the lever is
turned past `LATCH_RELEASE`; it re-engages when the door is closed and the lever is up.
An "IMU" on the handle reads its orientation and angular velocity relative to the frame.
Cost: the IMU's deviation from the demonstrated readings, plus small joint-velocity and
control costs. Success: the door opened past `OPEN_ANGLE` at the end.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.tasks.arm import DOOR
from workers.arm_env import HOME, ArmTask
from workers.mjcf import TORQUE_LIMITS, scene_xml

LATCH_RELEASE = 0.45  # rad of handle turn that frees the door
OPEN_ANGLE = 0.3  # rad: the door counts as opened
HANDLE_SPRING = 1.0  # Nm/rad
# Door-local geometry (x: towards the robot is negative; y: along the door; z: up)
DOOR_HALF_WIDTH = 0.25
HANDLE_POS = np.array([-0.085, -0.19, 0.38])  # pivot, relative to the frame origin
LEVER_HALF = 0.065
_PRESS_AT = HANDLE_POS + np.array([0.0, LEVER_HALF * 1.2, 0.0])  # door-local, on the lever
_TOUCH = _PRESS_AT + np.array([0.0, 0.0, 0.01 - 0.065])  # the hand's ee, straddling it
FINGER_GAP_CLOSURE = 0.02  # finger closure while straddling the lever (gap 6 cm)

_FRAME = 'rgba=".45 .3 .2 1" contype="0" conaffinity="0"'  # visual only: the hinge limits hold


def _fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:g}" for x in v)


_OBJECTS = f"""
<body name="door_frame" pos="0.62 0 0">
  <geom type="box" size="0.03 0.02 0.45" pos="0 {DOOR_HALF_WIDTH + 0.035} 0.45" {_FRAME}/>
  <geom type="box" size="0.03 0.02 0.45" pos="0 {-DOOR_HALF_WIDTH - 0.035} 0.45" {_FRAME}/>
  <geom type="box" size="0.03 0.31 0.02" pos="0 0 0.92" {_FRAME}/>
  <body name="door" pos="0 {DOOR_HALF_WIDTH + 0.01} 0">
    <joint name="door_hinge" axis="0 0 1" range="0 1.6" damping="1.5" frictionloss="0.2"/>
    <geom name="door_panel" type="box" size="0.015 {DOOR_HALF_WIDTH} 0.4"
          pos="0 {-DOOR_HALF_WIDTH - 0.01} 0.5" mass="4" rgba=".8 .7 .55 1"/>
    <body name="handle" pos="{_fmt(HANDLE_POS - [0, DOOR_HALF_WIDTH + 0.01, 0])}">
      <joint name="handle_hinge" axis="-1 0 0" range="0 1.0" stiffness="{HANDLE_SPRING}"
             springref="-0.3" damping="0.05"/>
      <geom type="cylinder" fromto="0 0 0 {-HANDLE_POS[0] - 0.015} 0 0" size="0.012" mass="0.1"
            rgba=".7 .7 .75 1"/>
      <geom name="lever" type="box" size="0.012 {LEVER_HALF} 0.01" pos="0 {LEVER_HALF} 0"
            mass="0.15" rgba=".75 .75 .8 1" friction="1 0.01 0.001"/>
      <site name="imu" pos="0 {LEVER_HALF} 0" size="0.008" rgba="0 1 0 1"/>
    </body>
  </body>
</body>
"""
_SENSORS = """
<framequat name="imu_quat" objtype="site" objname="imu" reftype="body" refname="door_frame"/>
<frameangvel name="imu_gyro" objtype="site" objname="imu" reftype="body" refname="door_frame"/>
"""
_EQUALITY = '<joint name="latch" joint1="door_hinge" polycoef="0 0 0 0 0"/>'


def rotation_vector(quat: np.ndarray) -> np.ndarray:
    """Unit quaternions [N, 4] (w, x, y, z) -> rotation vectors [N, 3], angle in (-pi, pi]."""
    v = quat[:, 1:]
    sin_half = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(sin_half, quat[:, 0])
    angle = np.where(angle > np.pi, angle - 2.0 * np.pi, angle)
    scale = np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-12), 2.0)
    return v * scale[:, None]


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class DoorTask(ArmTask):
    task_name = "door"
    nominal = DOOR.instances.center

    def __init__(
        self,
        imu_weight: float = 1.0,
        velocity_weight: float = 1e-3,
        control_weight: float = 1e-3,
        demo_pauses: bool = False,
        relative_points: bool = False,
    ):
        super().__init__(scene_xml(_OBJECTS, _SENSORS, _EQUALITY), demo_pauses, relative_points)
        m = self.model
        self.frame = m.body("door_frame").id
        self.door_q = m.jnt_qposadr[m.joint("door_hinge").id]
        self.handle_q = m.jnt_qposadr[m.joint("handle_hinge").id]
        self.latch = m.equality("latch").id
        self.imu_adr = m.sensor("imu_quat").adr[0], m.sensor("imu_gyro").adr[0]
        self.weights = imu_weight, velocity_weight, control_weight
        self.torque_scale = np.append(TORQUE_LIMITS, 40.0)
        self.imu_target = self._record_imu_target()

    # -- instance -------------------------------------------------------------------
    def apply_instance(self, params: np.ndarray) -> None:
        x, y, yaw = params
        self.model.body_pos[self.frame] = [x, y, 0.0]
        self.model.body_quat[self.frame] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    def reset_data(self, data: mujoco.MjData, params: np.ndarray) -> None:
        self._reset_arm(data, finger=FINGER_GAP_CLOSURE)
        data.eq_active[self.latch] = 1

    def after_step(self, data: mujoco.MjData) -> None:
        handle, door = data.qpos[self.handle_q], data.qpos[self.door_q]
        if data.eq_active[self.latch] and handle > LATCH_RELEASE:
            data.eq_active[self.latch] = 0
        elif not data.eq_active[self.latch] and handle < LATCH_RELEASE and door < 0.01:
            data.eq_active[self.latch] = 1

    def object_points(self, data: mujoco.MjData) -> np.ndarray:
        """[3, 3]: the door frame's points at the handle's pivot, 20 cm along the door
        from it and 20 cm above it: the door's pose, whether or not it has opened."""
        local = HANDLE_POS + np.array([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.2]])
        R = data.xmat[self.frame].reshape(3, 3)
        return data.xpos[self.frame] + local @ R.T

    def pose_from_points(self, points: np.ndarray) -> np.ndarray:
        along = points[1] - points[0]  # the door's y axis: (-sin yaw, cos yaw, 0) x 0.2
        yaw = float(np.arctan2(-along[0], along[1]))
        origin = points[0] - _yaw(yaw) @ HANDLE_POS
        return np.array([origin[0], origin[1], yaw])

    def door_angle(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self.door_q])

    def handle_angle(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self.handle_q])

    # -- cost -----------------------------------------------------------------------
    def readings(self, data: mujoco.MjData) -> np.ndarray:
        """[16]: the IMU's frame-relative quaternion (4) and angular velocity (3), the arm's
        joint velocities (7), the handle and door angles (2)."""
        qa, ga = self.imu_adr
        out = np.empty(16)
        out[:4] = data.sensordata[qa : qa + 4]
        out[4:7] = data.sensordata[ga : ga + 3]
        out[7:14] = data.qvel[self.arm_dofs]
        out[14] = data.qpos[self.handle_q]
        out[15] = data.qpos[self.door_q]
        return out

    def imu(self, readings: np.ndarray) -> np.ndarray:
        """[N, 16] readings -> [N, 6]: the handle's orientation as a rotation vector, and its
        angular velocity, both relative to the door frame."""
        return np.concatenate([rotation_vector(readings[:, :4]), readings[:, 4:7]], axis=1)

    def costs(self, readings: np.ndarray, t: int, U: np.ndarray, params: np.ndarray) -> np.ndarray:
        w_imu, w_vel, w_u = self.weights
        err = self.imu(readings) - self.imu_target[t]
        err[:, 3:] *= 0.1  # angular velocity matters less than orientation
        qd = readings[:, 7:14]
        return (
            w_imu * np.sum(err**2, axis=1)
            + w_vel * np.sum(qd**2, axis=1)
            + w_u * np.sum((U / self.torque_scale) ** 2, axis=1)
        )

    def success(self, data: mujoco.MjData, params: np.ndarray) -> bool:
        return self.door_angle(data) > OPEN_ANGLE

    def touched(self, readings: np.ndarray) -> np.ndarray:
        return (readings[:, 14] > 0.1) | (readings[:, 15] > 0.02)

    def outcome(self, data: mujoco.MjData, touched: bool, succeeded: bool) -> str:
        if succeeded:
            return "opened"
        return "handle moved, door not opened" if touched else "handle not moved"

    def _record_imu_target(self) -> np.ndarray:
        """The IMU readings of the demonstration on the nominal pose: [T, 6]."""
        self.imu_target = np.zeros((self.T, 6))
        params = self.nominal
        controller = self.demonstration(params, variance=1e-6)
        self.apply_instance(params)
        data = self.new_data(params)
        readings = []
        for t in range(self.T):
            u = controller.act(t, self.state(data)[None], np.zeros((1, 8)))[0]
            self.step(data, u)
            readings.append(self.readings(data))
        if not self.success(data, params):
            raise RuntimeError("the nominal door demonstration does not open the door")
        return self.imu(np.array(readings))

    # -- demonstration ----------------------------------------------------------------
    def _world(self, params: np.ndarray, local: np.ndarray, door_angle: float = 0.0) -> np.ndarray:
        """A point given in door-local coordinates (door swung by door_angle) in the world."""
        x, y, yaw = params
        hinge = np.array([0.0, DOOR_HALF_WIDTH + 0.01, 0.0])
        p = hinge + _yaw(door_angle) @ (local - hinge)
        return np.array([x, y, 0.0]) + _yaw(yaw) @ p

    def _hand(self, params: np.ndarray, door_angle: float = 0.0) -> np.ndarray:
        """Hand pointing down, fingers across the lever (along the door's normal)."""
        # Columns: hand x along the door, hand y (finger axis) along the door's normal,
        # hand z (the approach direction) down.
        R_local = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        return _yaw(params[2] + door_angle) @ R_local

    def target_hand(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Straddling the lever, about to press it (the demonstration's `touch`)."""
        return self._world(params, _TOUCH), self._hand(params)

    def demonstration(self, params: np.ndarray, variance: float) -> LinearGaussianController:
        """Straddle the lever from above, press it down, push the door open along its arc."""
        above = _PRESS_AT + np.array([0.0, 0.0, 0.12])
        pressed = _TOUCH - np.array([0.0, 0.0, 0.06])
        touch_at, R0 = self.target_hand(params)
        q_above = self.ik(self._world(params, above), R0, HOME)
        q_touch = self.ik(touch_at, R0, q_above)
        q_press = self.ik(self._world(params, pressed), R0, q_touch)
        waypoints = [(25, q_above), (38, q_touch), (48, q_press)]
        q = q_press
        angles = np.linspace(0.0, 0.55, 35)[1:]
        for i, angle in enumerate(angles):
            q = self.ik(self._world(params, pressed, angle), self._hand(params, angle), q)
            waypoints.append((49 + i, q))
        q_des, qd_des = self.path(waypoints)
        return self.tracking_controller(
            q_des, qd_des, np.full(self.T, FINGER_GAP_CLOSURE), variance
        )
