"""Optimising one local controller on one instance (the paper's single-instance runs)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.pi2 import PI2Result, pi2_step
from pigps.samples import SampleBatch


def pi2_local_update(
    controller: LinearGaussianController,
    batch: SampleBatch,
    costs: np.ndarray,
    epsilon: float,
    cov_floor: float,
    damping: float = 0.0,
    about_old_mean: bool = False,
) -> tuple[LinearGaussianController, PI2Result]:
    """PI² on k and C with K fixed, KL-bounded against `controller` (which sampled batch);
    damping > 0 damps the covariance update against controller.C (`damp_covariance`);
    about_old_mean takes the weighted covariance about controller.k (`weighted_moments`)."""
    kbar = controller.feedforward_samples(batch.X, batch.U)
    k_old = controller.k if about_old_mean else None
    result = pi2_step(kbar, costs, epsilon, cov_floor, controller.C, damping, k_old=k_old)
    return controller.with_feedforward(result.k, result.C), result


LocalStep = Callable[[LinearGaussianController, SampleBatch], LinearGaussianController]
"""One optimiser step: (controller that sampled, its samples) -> the next controller."""


@dataclass(frozen=True)
class LocalIteration:
    iteration: int
    success_rate: float
    mean_cost: float
    exploration: float  # the sampling covariance's trace, mean over time steps


def exploration(controller: LinearGaussianController) -> float:
    """Mean over time steps of tr C_t (C: [T, dU, dU]): how much noise the samples get."""
    return float(np.trace(controller.C, axis1=1, axis2=2).mean())


def pi2_optimiser(
    epsilon: float, cov_floor: float, damping: float = 0.0, about_old_mean: bool = False
) -> LocalStep:
    def step(controller: LinearGaussianController, batch: SampleBatch) -> LinearGaussianController:
        return pi2_local_update(
            controller, batch, batch.costs, epsilon, cov_floor, damping, about_old_mean
        )[0]

    return step


def optimise_local(
    controller: LinearGaussianController,
    sample: Callable[[LinearGaussianController, int], SampleBatch],
    optimiser: LocalStep,
    iterations: int,
) -> tuple[LinearGaussianController, list[LocalIteration]]:
    """Sample `sample(controller, iteration)`, step, repeat; report each iteration's samples."""
    history = []
    for it in range(iterations):
        batch = sample(controller, it)
        history.append(
            LocalIteration(
                it,
                float(np.mean(batch.success)),
                float(batch.costs.sum(axis=1).mean()),
                exploration(controller),
            )
        )
        controller = optimiser(controller, batch)
    return controller, history
