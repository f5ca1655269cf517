"""Inverse kinematics of the arm's `ee` site (damped least squares), and min-jerk paths."""

from __future__ import annotations

import mujoco
import numpy as np


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q


def orientation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) taking R to R_target."""
    q_t, q = quat_from_matrix(R_target), quat_from_matrix(R)
    q_inv = np.empty(4)
    mujoco.mju_negQuat(q_inv, q)
    q_err = np.empty(4)
    mujoco.mju_mulQuat(q_err, q_t, q_inv)
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q_err, 1.0)
    return v


def solve_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    site: int,
    dofs: np.ndarray,
    pos: np.ndarray,
    R: np.ndarray,
    q0: np.ndarray,
    q_rest: np.ndarray,
    iters: int = 200,
    damping: float = 1e-2,
    rest_weight: float = 1e-2,
) -> tuple[np.ndarray, float]:
    """Joint angles of `dofs` putting `site` at pos with orientation R: -> (q, residual).

    Damped least squares from q0, with a small pull towards q_rest in the null space,
    clamped to the joint ranges. `data` is scratch: its qpos is overwritten.
    """
    q = q0.copy()
    lo, hi = model.jnt_range[dofs, 0], model.jnt_range[dofs, 1]
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    err_norm = np.inf
    for _ in range(iters):
        data.qpos[dofs] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = np.concatenate(
            [
                pos - data.site_xpos[site],
                0.5 * orientation_error(R, data.site_xmat[site].reshape(3, 3)),
            ]
        )
        err_norm = float(np.linalg.norm(err))
        if err_norm < 1e-5:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        J = np.vstack([jacp[:, dofs], 0.5 * jacr[:, dofs]])
        JJt = J @ J.T + damping**2 * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, err)
        null = np.eye(len(dofs)) - np.linalg.pinv(J) @ J
        dq += rest_weight * null @ (q_rest - q)
        q = np.clip(q + dq, lo, hi)
    return q, err_norm


def min_jerk(q0: np.ndarray, q1: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points from q0 to q1 (excluding q0) and their rates per unit segment time."""
    s = np.arange(1, n + 1) / n
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    dshape = 30 * s**2 - 60 * s**3 + 30 * s**4
    return q0 + shape[:, None] * (q1 - q0), dshape[:, None] * (q1 - q0)
