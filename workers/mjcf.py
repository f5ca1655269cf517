"""MJCF, written from primitives: a 7-DoF torque-controlled arm with a two-finger gripper.

Kinematics and masses follow a lightweight 7-DoF arm (KUKA LWR 4 class): axes
z-y-z-y-z-y-z, link lengths 0.31 / 0.40 / 0.39 / 0.078 m, ~15 kg, joint torque limits
176 / 176 / 100 / 100 / 100 / 38 / 38 Nm. Every link has `gravcomp="1"` (the robot's
own gravity compensation), and joint damping plus rotor armature keep 20 Hz
zero-order-hold torque control stable. Simulation: 2 ms steps, implicit-fast
integration, elliptic friction cones with impratio 10 (grasps hold).
"""

from __future__ import annotations

import numpy as np

from pigps.tasks.arm import FINGER_GAP

ARM_JOINTS = tuple(f"j{i}" for i in range(1, 8))
TORQUE_LIMITS = (176.0, 176.0, 100.0, 100.0, 100.0, 38.0, 38.0)
FINGER_FORCE = 40.0
ARMATURE = (0.6, 0.6, 0.4, 0.4, 0.15, 0.1, 0.05)
DAMPING = (12.0, 12.0, 8.0, 8.0, 3.0, 2.0, 1.0)
TIMESTEP = 0.002
SUBSTEPS = 25  # 25 x 2 ms = one 20 Hz control step

_LINKS = [
    # name, body offset from parent, joint axis, capsule end (local), radius, mass
    ("link1", (0, 0, 0.11), (0, 0, 1), (0, 0, 0.20), 0.060, 2.7),
    ("link2", (0, 0, 0.20), (0, 1, 0), (0, 0, 0.20), 0.060, 2.7),
    ("link3", (0, 0, 0.20), (0, 0, 1), (0, 0, 0.20), 0.055, 2.5),
    ("link4", (0, 0, 0.20), (0, 1, 0), (0, 0, 0.195), 0.055, 2.5),
    ("link5", (0, 0, 0.195), (0, 0, 1), (0, 0, 0.195), 0.050, 1.3),
    ("link6", (0, 0, 0.195), (0, 1, 0), (0, 0, 0.04), 0.045, 1.5),
    ("link7", (0, 0, 0.04), (0, 0, 1), (0, 0, 0.038), 0.040, 0.3),
]
_RANGES = (2.9, 2.0, 2.9, 2.6, 2.9, 2.6, 2.9)


def _fmt(v) -> str:
    return " ".join(f"{x:g}" for x in v)


def arm_xml(finger_gap: float = FINGER_GAP) -> str:
    """The arm as a body tree rooted at the world origin, with its actuators' names.

    Sites: `ee` at the fingertips' centre, `ee_a`/`ee_b`/`ee_c` three points rigidly on
    the hand (the end-effector points of the robot state).
    """
    opening = 0.5 * finger_gap
    xml = [
        '<body name="base" pos="0 0 0">',
        '<geom type="cylinder" size="0.08 0.055" pos="0 0 0.055" rgba=".3 .3 .35 1"'
        ' contype="0" conaffinity="0"/>',
    ]
    for i, (name, pos, axis, end, radius, mass) in enumerate(_LINKS):
        lim = _RANGES[i]
        xml.append(f'<body name="{name}" pos="{_fmt(pos)}" gravcomp="1">')
        xml.append(
            f'<joint name="{ARM_JOINTS[i]}" axis="{_fmt(axis)}" range="{-lim} {lim}" '
            f'damping="{DAMPING[i]}" armature="{ARMATURE[i]}"/>'
        )
        xml.append(
            f'<geom type="capsule" fromto="0 0 0 {_fmt(end)}" size="{radius}" mass="{mass}" '
            f'rgba=".85 .55 .2 1" contype="0" conaffinity="0"/>'
        )
    # The hand: a palm, two fingers on slide joints coupled by an equality constraint.
    xml += [
        '<body name="hand" pos="0 0 0.038" gravcomp="1">',
        '<geom name="palm" type="box" size="0.03 0.035 0.015" pos="0 0 0.015" mass="0.4"'
        ' rgba=".2 .2 .2 1" contype="2" conaffinity="1"/>',
        '<site name="ee" pos="0 0 0.1" size="0.01" rgba="1 0 0 1"/>',
        '<site name="ee_a" pos="0 0 0.1" size="0.005"/>',
        '<site name="ee_b" pos="0.05 0 0.1" size="0.005"/>',
        '<site name="ee_c" pos="0 0.05 0.1" size="0.005"/>',
        '<site name="camera_target" pos="0 0 0.1" size="0.001"/>',
    ]
    for side, sign in (("l", 1), ("r", -1)):
        xml += [
            f'<body name="finger_{side}" pos="0 {sign * opening:g} 0.03" gravcomp="1">',
            f'<joint name="finger_{side}" type="slide" axis="0 {-sign} 0"'
            f' range="0 {opening - 0.004:g}" damping="10" armature="0.1"/>',
            f'<geom name="finger_{side}" type="box" size="0.025 0.006 0.045" pos="0 0 0.045"'
            ' mass="0.05" friction="1.5 0.01 0.001" rgba=".25 .25 .25 1"'
            ' contype="2" conaffinity="1" condim="4"/>',
            "</body>",
        ]
    xml.append("</body>")  # hand
    xml += ["</body>"] * len(_LINKS)
    xml.append("</body>")  # base
    return "\n".join(xml)


def actuators_xml() -> str:
    lines = [
        f'<motor name="m{i + 1}" joint="{j}" ctrlrange="{-t} {t}" gear="1"/>'
        for i, (j, t) in enumerate(zip(ARM_JOINTS, TORQUE_LIMITS, strict=True))
    ]
    lines.append(
        f'<motor name="grip" joint="finger_l" ctrlrange="{-FINGER_FORCE} {FINGER_FORCE}"/>'
    )
    return "\n".join(lines)


# The hand points of the robot state, first in sensordata: positions, then velocities.
ARM_SENSORS = "\n".join(
    [f'<framepos name="{s}_pos" objtype="site" objname="{s}"/>' for s in ("ee_a", "ee_b", "ee_c")]
    + [
        f'<framelinvel name="{s}_vel" objtype="site" objname="{s}"/>'
        for s in ("ee_a", "ee_b", "ee_c")
    ]
)
ARM_SENSOR_DIM = 18


# The over-the-shoulder camera the visuomotor policies see (the door's; a task may aim its own
# from the same place, SHOULDER_POS).
SHOULDER_POS = np.array([-0.35, -0.55, 1.35])
SHOULDER_CAMERA = """<camera name="shoulder" pos="-0.35 -0.55 1.35"
            xyaxes="0.484 -0.875 0 0.595 0.329 0.734" fovy="50"/>"""


def aimed_camera(name: str, pos: np.ndarray, target: np.ndarray, fovy: float) -> str:
    """A camera at pos looking at target (world frame, metres), its image rows level with
    the floor; fovy the vertical field of view in degrees -> its MJCF element."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    xyaxes = " ".join(f"{v:.6f}" for v in (*right, *up))
    at = " ".join(f"{v:g}" for v in pos)
    return f'<camera name="{name}" pos="{at}" xyaxes="{xyaxes}" fovy="{fovy:g}"/>'


def scene_xml(
    objects: str,
    sensors: str = "",
    equalities: str = "",
    finger_gap: float = FINGER_GAP,
    shoulder: str = SHOULDER_CAMERA,
) -> str:
    """A full model: floor, light, cameras (`shoulder`: the policy's camera element), the
    arm (its gripper opening `finger_gap` m), `objects`, the gripper coupling."""
    return f"""
<mujoco model="pigps">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="0"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".75 .75 .75" rgb2=".65 .65 .65"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.4 -0.6 2.0" dir="0 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="grid" contype="1" conaffinity="1"/>
    {shoulder}
    <camera name="overview" pos="0.45 -1.6 1.2" xyaxes="1 0 0 0 0.5 0.87"/>
    {arm_xml(finger_gap)}
    {objects}
  </worldbody>
  <equality>
    <joint joint1="finger_r" joint2="finger_l" polycoef="0 1 0 0 0"/>
    {equalities}
  </equality>
  <actuator>
    {actuators_xml()}
  </actuator>
  <sensor>
    {ARM_SENSORS}
    {sensors}
  </sensor>
</mujoco>
"""
