"""The in-process loop: MDGPS driven end to end with no transport.

The learner service drives the same `MDGPS` object; with the same seeds both give the
same results, because a rollout depends only on its request and the policy arrays.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pigps.actors import controller_actor, policy_actor, residual_actor
from pigps.interfaces import Actor, Simulator
from pigps.mdgps import MDGPS, IterationReport, RolloutRequest
from pigps.policy import GlobalPolicy
from pigps.samples import SampleBatch, standard_noise


def request_actor(request: RolloutRequest, policy: GlobalPolicy) -> Actor:
    if request.mode == "local":
        if request.controller is None:
            raise ValueError("a local-mode request needs a controller")
        return controller_actor(request.controller)
    if request.controller is not None:
        return residual_actor(policy, request.controller)
    return policy_actor(policy, request.noise_scale)


def execute(sim: Simulator, request: RolloutRequest, policy: GlobalPolicy) -> SampleBatch:
    """Run one request: its explicit noise comes from its seed, so this is reproducible."""
    spec = sim.spec
    noise = standard_noise(
        request.seed, request.n_samples, spec.T, spec.dU, request.noise_smoothing
    )
    return sim.rollout(request.params, request_actor(request, policy), noise)


def evaluate_policy(
    sim: Simulator, policy: GlobalPolicy, instances: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The noiseless global policy on each instance: -> success [M] bool, total cost [M]."""
    actor = policy_actor(policy, noise_scale=0.0)
    noise = np.zeros((1, sim.spec.T, sim.spec.dU))
    results = [sim.rollout(p, actor, noise) for p in np.atleast_2d(instances)]
    return (
        np.array([bool(b.success[0]) for b in results]),
        np.array([float(b.costs.sum()) for b in results]),
    )


def train_in_process(
    algo: MDGPS,
    sim: Simulator,
    on_iteration: Callable[[IterationReport], None] | None = None,
) -> list[IterationReport]:
    """Run every remaining iteration; returns one report per iteration."""
    reports = []
    while not algo.done:
        for request in algo.plan():
            algo.submit(request.instance, execute(sim, request, algo.policy))
        if not algo.complete:
            algo.next_round()
            continue
        report = algo.finish_iteration()
        reports.append(report)
        if on_iteration is not None:
            on_iteration(report)
    return reports
