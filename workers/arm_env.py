"""What the door and bottle tasks share: the arm's state, 20 Hz torque stepping, lockstep
rollouts of N samples, and the PD-tracking controllers scripted demonstrations become.

State x (dX = 34): joint angles (7), joint velocities (7), finger closure and its rate
(2), three points on the hand (9) and their velocities (9). Action u (dU = 8): torques
of the seven joints and the finger force, clipped to the actuator limits. Observation
o = x + the object's pose (x, y, yaw): what the state-based global policy sees; with
`relative_points`, also the hand's three points minus where they are when the hand takes
hold of the object (`ArmTask.target_hand`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from scipy.interpolate import CubicSpline

from pigps.interfaces import Actor
from pigps.lingauss import LinearGaussianController
from pigps.samples import SampleBatch
from pigps.tasks.arm import DU, DX, HAND_POINTS, arm_spec
from workers.kinematics import min_jerk, solve_ik
from workers.mjcf import ARM_JOINTS, ARM_SENSOR_DIM, SUBSTEPS

if TYPE_CHECKING:
    from workers.eyes import Eyes

# Joint-space PD gains of the demonstration controllers (the fixed feedback K).
# Bounds of a plausible batch (`ArmTask.implausible`): far past what honest door and
# bottle jobs reach (tests/workers/test_plausibility.py passes them) and short of what
# breaks the fit.
ACTION_SLACK = 10.0
# What the simulation can reach, with a margin: bang-bang torques at the actuator limits
# (the most violent input the clip lets through) drive the joints up to 0.33 rad past
# their soft limits and up to 50 rad/s (tests/workers/test_plausibility.py measures it).
JOINT_RANGE_SLACK = 1.0  # rad beyond a joint's range
MAX_JOINT_SPEED = 150.0  # rad/s
MAX_REACH = 2.0  # m, any hand point's coordinate from the base

KP = np.array([300.0, 300.0, 160.0, 160.0, 60.0, 30.0, 10.0, 30.0])
KD = np.array([10.0, 10.0, 6.0, 6.0, 2.0, 1.0, 0.3, 0.5])
# Hand 0.35 m in front of the base, 0.55 m up, pointing down.
HOME = np.array([0.0, -0.1, 0.0, 1.62, 0.0, 1.62, 1.57])


class ArmTask(ABC):
    """One MuJoCo model, N MjData stepped in lockstep; instance = the object's pose."""

    task_name: str  # its spec (dimensions, horizon, instance space): pigps.tasks.arm.SPECS
    nominal: np.ndarray  # the demonstrated pose of the single-instance experiments

    def __init__(self, xml: str, demo_pauses: bool = False, relative_points: bool = False):
        self.spec = arm_spec(self.task_name, relative_points)
        self.demo_pauses = demo_pauses
        self.relative_points = relative_points
        self.name, self.T, self.instances = self.spec.name, self.spec.T, self.spec.instances
        self.model = mujoco.MjModel.from_xml_string(xml)
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.arm_dofs = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self.finger_qpos = m.jnt_qposadr[m.joint("finger_l").id]
        self.finger_dof = m.jnt_dofadr[m.joint("finger_l").id]
        self.ee_site = m.site("ee").id
        # The state's hand points, in the hand's frame relative to `ee`: [3, 3].
        self.hand_offsets = np.array([m.site_pos[m.site(s).id] for s in ("ee_a", "ee_b", "ee_c")])
        self.hand_offsets -= m.site_pos[self.ee_site]
        self.ctrl_lo, self.ctrl_hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        self._scratch = mujoco.MjData(m)
        self.eyes: Eyes | None = None
        self.visual_randomisation = False  # workers.visuals, per job, with eyes only

    def use_vision(self, eyes: Eyes) -> None:
        """Observe through `eyes` (workers.eyes): the camera's feature points and the
        robot state instead of the state and the object's true pose."""
        self.eyes = eyes
        self.spec = arm_spec(
            self.task_name, self.relative_points, "vision", eyes.first_image, eyes.camera_input
        )

    # -- instance and state ---------------------------------------------------------
    @abstractmethod
    def apply_instance(self, params: np.ndarray) -> None:
        """Move the object to pose `params` in the (shared) model, without recompiling."""

    @abstractmethod
    def reset_data(self, data: mujoco.MjData, params: np.ndarray) -> None:
        """Initial state of one rollout on instance `params` (the model already posed)."""

    def new_data(self, params: np.ndarray) -> mujoco.MjData:
        data = mujoco.MjData(self.model)
        self.reset_data(data, params)
        return data

    def _reset_arm(self, data: mujoco.MjData, finger: float = 0.0) -> None:
        mujoco.mj_resetData(self.model, data)
        data.qpos[self.arm_qpos] = HOME
        data.qpos[self.finger_qpos] = finger
        mujoco.mj_forward(self.model, data)

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """x: [34] (see the module docstring); the hand points come from sensors."""
        x = np.empty(DX)
        x[:7] = data.qpos[self.arm_qpos]
        x[7:14] = data.qvel[self.arm_dofs]
        x[14] = data.qpos[self.finger_qpos]
        x[15] = data.qvel[self.finger_dof]
        x[16:] = data.sensordata[:ARM_SENSOR_DIM]
        return x

    @abstractmethod
    def object_points(self, data: mujoco.MjData) -> np.ndarray:
        """[3, 3]: three points rigidly attached to the object, in the world: the pose
        label of pre-training images (the paper's PPF estimate)."""

    @abstractmethod
    def pose_from_points(self, points: np.ndarray) -> np.ndarray:
        """The instance (x, y, yaw) whose `object_points` at rest are `points` [3, 3]
        (from a pose estimate: the pose head's prediction)."""

    def hand_points(self, data: mujoco.MjData) -> np.ndarray:
        """[3, 3]: the hand's three points in the world (the paper's forward kinematics)."""
        return data.sensordata[:9].reshape(3, 3).copy()

    @abstractmethod
    def target_hand(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the demonstration's hand takes hold of the object at pose `params`:
        (`ee` position [3], hand orientation [3, 3])."""

    def target_points(self, params: np.ndarray) -> np.ndarray:
        """[9]: the state's three hand points (x[HAND_POINTS]) with the hand at `target_hand`."""
        pos, R = self.target_hand(params)
        return (pos + self.hand_offsets @ R.T).ravel()

    def observe_batch(
        self, X: np.ndarray, params: np.ndarray, target: np.ndarray | None = None
    ) -> np.ndarray:
        """X: [N, dX] states on pose params: [3] -> O: [N, dO]; `target` is
        target_points(params), passed in by callers that observe a pose many times."""
        O = [X, np.broadcast_to(params, (X.shape[0], len(params)))]
        if self.relative_points:
            O.append(X[:, HAND_POINTS] - (self.target_points(params) if target is None else target))
        return np.concatenate(O, axis=1)

    def observe(self, x: np.ndarray, params: np.ndarray) -> np.ndarray:
        """x: [dX] -> o: [dO]."""
        return self.observe_batch(x[None], np.asarray(params, dtype=np.float64))[0]

    # -- stepping -------------------------------------------------------------------
    def step(self, data: mujoco.MjData, u: np.ndarray) -> None:
        """One 20 Hz control step: 25 physics steps of 2 ms with the torques held."""
        data.ctrl[:] = np.clip(u, self.ctrl_lo, self.ctrl_hi)
        mujoco.mj_step(self.model, data, nstep=SUBSTEPS)
        self.after_step(data)

    def after_step(self, data: mujoco.MjData) -> None:  # noqa: B027 - optional hook
        """Task logic between control steps (the door's latch)."""

    @abstractmethod
    def readings(self, data: mujoco.MjData) -> np.ndarray:
        """What the cost needs of one sample after a step: [R] (copied, cheap)."""

    @abstractmethod
    def costs(self, readings: np.ndarray, t: int, U: np.ndarray, params: np.ndarray) -> np.ndarray:
        """l(x_t, u_t) of N samples at once.  readings: [N, R], U: [N, dU] -> [N]."""

    def implausible(
        self,
        params: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        costs: np.ndarray,
        success,
        O: np.ndarray | None = None,
    ) -> list[str]:
        """What of a batch claimed for this task no rollout of it produces (the learner's
        check of a worker's batch; empty if nothing). X: [N, T, dX], U: [N, T, dU],
        costs: [N, T]. Without the simulator's readings (the door's IMU, the bottle's
        pose) the costs are checked against their lower bound, which the state and the
        actions give exactly: l_t >= w_vel |qd_t+1|^2 + w_u |u_t / scale|^2 (the bottle's
        is that, but at its last step); nor is success checked. What is left only a rerun
        of the job shows (docs/reliability.md#threat-model)."""
        why = []
        limits = np.maximum(np.abs(self.ctrl_lo), np.abs(self.ctrl_hi))
        # The actor's actions are recorded before the clip to the actuator limits, so
        # exploration may exceed them; by ten times, no Gaussian of a sane run does.
        if (np.abs(U) > ACTION_SLACK * limits).any():
            why.append(f"actions over {ACTION_SLACK:g}x the actuator limits")
        q_range = self.model.jnt_range[[self.model.joint(j).id for j in ARM_JOINTS]]
        q = X[..., :7]
        slack = JOINT_RANGE_SLACK
        if ((q < q_range[:, 0] - slack) | (q > q_range[:, 1] + slack)).any():
            why.append(f"joint angles over {slack:g} rad beyond the joints' range")
        if (np.abs(X[..., 7:14]) > MAX_JOINT_SPEED).any():
            why.append(f"joint speeds over {MAX_JOINT_SPEED:g} rad/s")
        if (np.abs(X[..., HAND_POINTS]) > MAX_REACH).any():
            why.append(f"hand points over {MAX_REACH:g} m from the base")
        _, w_vel, w_u = self.weights
        floor = w_vel * np.sum(X[:, 1:, 7:14] ** 2, axis=2)
        floor += w_u * np.sum((U[:, :-1] / self.torque_scale) ** 2, axis=2)
        if (costs < 0).any() or (costs[:, :-1] < floor * (1 - 1e-9) - 1e-12).any():
            why.append("costs below what the states and actions cost")
        return why

    def step_cost(self, data: mujoco.MjData, t: int, u: np.ndarray, params: np.ndarray) -> float:
        """l(x_t, u_t) of one sample after the step taken at time t."""
        return float(self.costs(self.readings(data)[None], t, u[None], params)[0])

    @abstractmethod
    def success(self, data: mujoco.MjData, params: np.ndarray) -> bool: ...

    @abstractmethod
    def touched(self, readings: np.ndarray) -> np.ndarray:
        """readings: [N, R] -> [N] whether each sample has touched the object meaningfully
        (for calibrating the exploration noise)."""

    @abstractmethod
    def outcome(self, data: mujoco.MjData, touched: bool, succeeded: bool) -> str:
        """How one rollout ended, in words (`pigps eval` counts the failures' outcomes);
        `touched`: whether it ever touched the object (`touched`), `succeeded`: `success`."""

    def rollout(self, params: np.ndarray, actor: Actor, noise: np.ndarray) -> SampleBatch:
        """N rollouts in lockstep: one actor call (one batched policy forward) per step.

        params: [3] object pose; noise: [N, T, dU] standard normal. With eyes and visual
        randomisation the scene's looks are drawn from the job (its pose and noise).
        """
        params = np.asarray(params, dtype=np.float64)
        if self.eyes is not None and self.visual_randomisation:
            from workers.visuals import job_seed, randomised

            with randomised(self.model, np.random.default_rng(job_seed(params, noise))):
                return self._rollout(params, actor, noise)
        return self._rollout(params, actor, noise)

    def _rollout(self, params: np.ndarray, actor: Actor, noise: np.ndarray) -> SampleBatch:
        self.apply_instance(params)
        n, T = noise.shape[0], self.T
        datas = [self.new_data(params) for _ in range(n)]
        X = np.empty((n, T, DX))
        U = np.empty((n, T, DU))
        O = np.empty((n, T, self.spec.dO))
        costs = np.empty((n, T))
        touched = np.zeros(n, dtype=bool)
        target = self.target_points(params) if self.relative_points else None
        # Where the object is at t = 0, for the pose head's error: [N, 3, 3].
        true_points = (
            None if self.eyes is None else np.stack([self.object_points(d) for d in datas])
        )
        for t in range(T):
            x = np.stack([self.state(d) for d in datas])
            if self.eyes is None:
                o = self.observe_batch(x, params, target)
            else:
                o = self.eyes.observe(t, datas, x)
            u = actor(t, x, o, noise[:, t])
            X[:, t], O[:, t], U[:, t] = x, o, u
            applied = np.clip(u, self.ctrl_lo, self.ctrl_hi)
            readings = []
            for i, d in enumerate(datas):
                d.ctrl[:] = applied[i]
                mujoco.mj_step(self.model, d, nstep=SUBSTEPS)
                self.after_step(d)
                readings.append(self.readings(d))
            R = np.stack(readings)
            costs[:, t] = self.costs(R, t, u, params)
            touched |= self.touched(R)
        success = np.array([self.success(d, params) for d in datas])
        # Side channels for noise calibration and evaluation, not on the wire.
        self.last_touched = touched
        self.last_pose_errors = self._first_image_errors(true_points)
        self.last_outcomes = [
            self.outcome(d, bool(c), bool(s))
            for d, c, s in zip(datas, touched, success, strict=True)
        ]
        frames = self.eyes.take_frames() if self.eyes is not None else None
        return SampleBatch(X=X, U=U, O=O, costs=costs, success=success, frames=frames)

    def _first_image_errors(self, true_points: np.ndarray | None) -> np.ndarray | None:
        """Per sample, the mean distance (metres) of the object's three points as the pose
        head saw them in the first image from where they were: [N]; None without eyes."""
        seen = None if self.eyes is None else self.eyes.first_object_points
        if seen is None or true_points is None:
            return None
        return np.linalg.norm(seen - true_points, axis=-1).mean(axis=-1)

    # -- demonstrations -------------------------------------------------------------
    def ik(self, pos: np.ndarray, R: np.ndarray, q0: np.ndarray) -> np.ndarray:
        """Joint angles reaching (pos, R): seeded at q0, then at HOME turned towards pos."""
        turned = HOME.copy()
        turned[0] = np.arctan2(pos[1], pos[0])
        residual = np.inf
        for seed in (q0, turned):
            q, residual = solve_ik(
                self.model, self._scratch, self.ee_site, self.arm_qpos, pos, R, seed, turned
            )
            if residual <= 5e-3:
                return q
        raise ValueError(f"{self.name}: IK target {pos} not reached (residual {residual:.3g})")

    def tracking_controller(
        self,
        q_des: np.ndarray,
        qd_des: np.ndarray,
        finger_des: np.ndarray,
        variance: float,
        finger_force: np.ndarray | None = None,
    ) -> LinearGaussianController:
        """PD tracking of a joint path as a linear-Gaussian controller.

        u_t = KP (q*_t - q_t) + KD (qd*_t - qd_t) + b qd*_t: K_t = [-KP, -KD] on the
        joint part of x (zero elsewhere), k_t = KP q*_t + (KD + b) qd*_t, where b is the
        joint damping the feedforward cancels. q_des, qd_des: [T, 7], finger_des: [T];
        finger_force: [T] feedforward finger force (a squeeze while grasping).
        """
        T = self.T
        damping = np.append(self.model.dof_damping[self.arm_dofs], 0.0)
        q_all = np.concatenate([q_des, finger_des[:, None]], axis=1)
        qd_all = np.concatenate([qd_des, np.zeros((T, 1))], axis=1)
        K = np.zeros((T, DU, DX))
        for j in range(7):
            K[:, j, j] = -KP[j]
            K[:, j, 7 + j] = -KD[j]
        K[:, 7, 14] = -KP[7]
        K[:, 7, 15] = -KD[7]
        k = KP * q_all + (KD + damping) * qd_all
        if finger_force is not None:
            k[:, 7] += finger_force
        C = np.tile(variance * np.eye(DU), (T, 1, 1))
        return LinearGaussianController(K=K, k=k, C=C)

    @abstractmethod
    def demonstration(self, params: np.ndarray, variance: float) -> LinearGaussianController:
        """A scripted demonstration for pose `params`, as the initial local controller."""

    def path(self, waypoints: list[tuple[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """A joint path from HOME through (time step, q) waypoints, held after the last.

        A C2 cubic spline, at rest only at the start and after the last waypoint: a
        time-invariant global policy cannot tell from a resting state how long to rest,
        so every pause in a demonstration became a fixed point the policy stalled in.
        With `demo_pauses`, min-jerk segments that stop at every waypoint instead (the
        earlier demonstrations, for comparison). -> q_des, qd_des: [T, 7] (rates per
        second); q_des[t] is the target one step after t.
        """
        dt = SUBSTEPS * self.model.opt.timestep
        if not self.demo_pauses:
            times = [0] + [t for t, _ in waypoints]
            spline = CubicSpline(
                times, np.stack([HOME] + [q for _, q in waypoints]), bc_type="clamped"
            )
            s = np.minimum(np.arange(1, self.T + 1), times[-1])
            return spline(s), spline(s, 1) / dt
        q_des = np.empty((self.T, 7))
        qd_des = np.zeros((self.T, 7))
        t_prev, q_prev = 0, HOME
        for t_next, q_next in waypoints:
            n = t_next - t_prev
            q_seg, rate = min_jerk(q_prev, q_next, n)
            q_des[t_prev:t_next] = q_seg
            qd_des[t_prev:t_next] = rate / (n * dt)
            t_prev, q_prev = t_next, q_next
        q_des[t_prev:] = q_prev
        return q_des, qd_des
