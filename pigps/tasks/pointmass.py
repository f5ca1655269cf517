"""The paper's simulated comparison task: a 2-D point mass with second-order dynamics.

State x = [px, py, vx, vy], action u = [ax, ay] (acceleration); the instance is the
goal position. Pure numpy: N rollouts step in lockstep as one array.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pigps.actors import replay_actor
from pigps.interfaces import Actor
from pigps.lingauss import LinearGaussianController
from pigps.samples import SampleBatch
from pigps.tasks.spec import InstanceSpace, TaskSpec


@dataclass(frozen=True)
class PointMassConfig:
    T: int = 100
    dt: float = 0.05
    distance_weight: float = 1.0
    control_weight: float = 1e-2
    terminal_weight: float = 10.0
    success_distance: float = 0.1
    step_delay_s: float = 0.0  # wall-clock pause per control step, to emulate a real system


class PointMass:
    """Start at rest at the origin, reach the goal (the instance) and stop there.

    Observation o = [px, py, vx, vy, gx, gy]: the state plus the goal, so one global
    policy can serve every goal; the local controllers act on the state alone.
    """

    def __init__(self, config: PointMassConfig | None = None):
        self.config = config or PointMassConfig()
        self.spec = TaskSpec(
            name="pointmass",
            T=self.config.T,
            dX=4,
            dU=2,
            dO=6,
            instances=InstanceSpace(("goal_x", "goal_y"), low=[0.6, -0.4], high=[1.4, 0.4]),
        )

    def observe(self, X: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """X: [N, 4], goal: [2] -> O: [N, 6]."""
        return np.concatenate([X, np.broadcast_to(goal, (X.shape[0], 2))], axis=1)

    def rollout(self, goal: np.ndarray, actor: Actor, noise: np.ndarray) -> SampleBatch:
        """Run N rollouts in lockstep.  goal: [2], noise: [N, T, 2] standard normal."""
        cfg, spec = self.config, self.spec
        goal = np.asarray(goal, dtype=np.float64)
        n = noise.shape[0]
        x = np.zeros((n, spec.dX))
        X = np.empty((n, spec.T, spec.dX))
        U = np.empty((n, spec.T, spec.dU))
        O = np.empty((n, spec.T, spec.dO))
        costs = np.empty((n, spec.T))
        for t in range(spec.T):
            o = self.observe(x, goal)
            u = actor(t, x, o, noise[:, t])
            X[:, t], O[:, t], U[:, t] = x, o, u
            if cfg.step_delay_s > 0:
                time.sleep(cfg.step_delay_s)
            v = x[:, 2:] + cfg.dt * u
            p = x[:, :2] + cfg.dt * v
            x = np.concatenate([p, v], axis=1)
            dist2 = np.sum((p - goal) ** 2, axis=1)
            costs[:, t] = cfg.dt * (
                cfg.distance_weight * dist2 + cfg.control_weight * np.sum(u**2, axis=1)
            )
        final_dist = np.linalg.norm(x[:, :2] - goal, axis=1)
        costs[:, -1] += cfg.terminal_weight * (final_dist**2 + np.sum(x[:, 2:] ** 2, axis=1))
        return SampleBatch(X=X, U=U, O=O, costs=costs, success=final_dist < cfg.success_distance)

    def implausible(
        self,
        goal: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        costs: np.ndarray,
        success,
        O: np.ndarray | None = None,
    ) -> list[str]:
        """What of a batch claimed for `goal` these dynamics do not give (empty if
        nothing): the states, observations, costs and successes are recomputed from the
        actions. X: [N, T, 4], U: [N, T, 2], costs: [N, T], success: [N], O: [N, T, 6]."""
        replayed = self.rollout(goal, replay_actor(U), np.zeros_like(U))
        O = replayed.O if O is None else O
        why = []
        for name, claimed, true in (
            ("states", X, replayed.X),
            ("observations", O, replayed.O),
            ("costs", costs, replayed.costs),
            ("successes", success, replayed.success),
        ):
            if not np.allclose(claimed, true, rtol=1e-9, atol=1e-12):
                why.append(f"{name} are not what the actions give")
        return why

    def final_distance(self, batch: SampleBatch, goal: np.ndarray) -> np.ndarray:
        """Distance to the goal after the last action.  -> [N]"""
        x = batch.X[:, -1]
        v = x[:, 2:] + self.config.dt * batch.U[:, -1]
        p = x[:, :2] + self.config.dt * v
        return np.linalg.norm(p - goal, axis=1)

    def initial_controller(self, variance: float) -> LinearGaussianController:
        """No demonstration exists for the point mass: zero feedforward, isotropic noise."""
        return LinearGaussianController.constant(self.spec.T, self.spec.dX, self.spec.dU, variance)
