"""Turn a policy into an `Actor` for lockstep rollouts of N samples."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pigps.interfaces import Actor
from pigps.lingauss import LinearGaussianController

if TYPE_CHECKING:  # the point mass replays actions without loading torch
    from pigps.policy import GlobalPolicy


def controller_actor(controller: LinearGaussianController) -> Actor:
    def act(t: int, x: np.ndarray, o: np.ndarray, noise: np.ndarray) -> np.ndarray:
        return controller.act(t, x, noise)

    return act


def policy_actor(policy: GlobalPolicy, noise_scale: float = 1.0) -> Actor:
    """u = f(o) + chol(noise_scale * C_pi) eps; noise_scale 0 gives the noiseless policy."""
    chol = np.sqrt(noise_scale) * policy.chol

    def act(t: int, x: np.ndarray, o: np.ndarray, noise: np.ndarray) -> np.ndarray:
        return policy.mean_actions(o, t) + noise @ chol.T

    return act


def residual_actor(policy: GlobalPolicy, residual: LinearGaussianController) -> Actor:
    """u = f(o) + K_t x + k_t + chol(C_t) eps: the global policy plus a controller's action
    (a later PI² round samples the last step's feedforward k and covariance C)."""

    def act(t: int, x: np.ndarray, o: np.ndarray, noise: np.ndarray) -> np.ndarray:
        return policy.mean_actions(o, t) + residual.act(t, x, noise)

    return act


def replay_actor(U: np.ndarray) -> Actor:
    """Plays back recorded actions U: [N, T, dU] (a judge's replay of a worker's batch)."""

    def act(t: int, x: np.ndarray, o: np.ndarray, noise: np.ndarray) -> np.ndarray:
        return U[:, t]

    return act
