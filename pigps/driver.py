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


def rows_of_whole(actor: Actor, whole: int, rows: slice) -> Actor:
    """`actor` for samples `rows` of a batch of `whole`: it acts on a batch of the whole's
    size (zeros in the other rows) and keeps their rows. A torch forward rounds a row
    differently for another batch size, so this gives the piece of a split request the
    very actions the whole request takes."""

    def act(t: int, x: np.ndarray, o: np.ndarray, noise: np.ndarray) -> np.ndarray:
        def padded(a: np.ndarray) -> np.ndarray:
            out = np.zeros((whole, *a.shape[1:]), a.dtype)
            out[rows] = a
            return out

        return actor(t, padded(x), padded(o), padded(noise))[rows]

    return act


def execute(sim: Simulator, request: RolloutRequest, policy: GlobalPolicy) -> SampleBatch:
    """Run one request: its explicit noise comes from its seed, so this is reproducible.
    A piece of a request (`whole_samples`) draws the whole request's noise and runs its
    own rows of it, acting as the whole would (`rows_of_whole`): the pieces' batches,
    joined, are the whole request's batch (where observations come from a camera, up
    to the rounding of its network's convolutions at a smaller batch)."""
    spec = sim.spec
    whole = request.whole_samples or request.n_samples
    noise = standard_noise(request.seed, whole, spec.T, spec.dU, request.noise_smoothing)
    rows = slice(request.first_sample, request.first_sample + request.n_samples)
    if rows.stop > whole:
        raise ValueError(f"samples {rows.start}..{rows.stop} of a request of {whole}")
    actor = request_actor(request, policy)
    if whole == request.n_samples:
        return sim.rollout(request.params, actor, noise)
    return sim.rollout(request.params, rows_of_whole(actor, whole, rows), noise[rows])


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
