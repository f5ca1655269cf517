"""A task plugin for service benchmarks: the door's shapes, a rollout that only sleeps.

`bench_many_workers` installs it (entry point `sleeper`) so that many workers on two
cores cost what a real fleet costs the learner, and not the simulation: each job sleeps
the door's per-job time and returns a batch of the door's dimensions (zeros, costs by
the noise), which the learner decodes, checks, steps PI² on and counts like any other.
"""

import time

import numpy as np
from pydantic import Field

from pigps.lingauss import LinearGaussianController
from pigps.samples import SampleBatch
from pigps.tasks.plugin import TaskDefinition, TaskOptionsModel, TaskPlugin
from pigps.tasks.spec import InstanceSpace, TaskSpec

SPACE = InstanceSpace(("x",), low=[0.0], high=[1.0])
SPEC = TaskSpec(name="sleeper", T=100, dX=34, dU=8, dO=37, instances=SPACE)


class SleeperOptions(TaskOptionsModel):
    job_s: float = Field(0.17, ge=0, description="Seconds a job of 10 samples sleeps.")
    job_jitter: float = Field(
        0.0, ge=0, le=1, description="Each job sleeps job_s times 1 +- up to this, uniformly."
    )


class Sleeper:
    spec = SPEC

    def __init__(self, job_s: float, job_jitter: float = 0.0):
        self.job_s, self.job_jitter = job_s, job_jitter
        self._timing = np.random.default_rng()  # the pauses only: no result depends on it

    def rollout(self, params, actor, noise):
        n = noise.shape[0]
        stretch = 1.0 + self.job_jitter * self._timing.uniform(-1.0, 1.0)
        time.sleep(self.job_s * n / 10 * stretch)
        X, O = np.zeros((n, SPEC.T, SPEC.dX)), np.zeros((n, SPEC.T, SPEC.dO))
        costs = np.square(noise).sum(axis=2)  # something for PI² to weigh
        return SampleBatch(X=X, U=noise.copy(), O=O, costs=costs, success=np.zeros(n, bool))

    def implausible(self, params, X, U, costs, success, O=None):
        return [] if np.isfinite(costs).all() and (costs >= 0).all() else ["bad costs"]


def define(options, initial_variance):
    start = LinearGaussianController.constant(SPEC.T, SPEC.dX, SPEC.dU, initial_variance)
    return TaskDefinition(SPEC, np.array([[0.5]]), [start])


TASK = TaskPlugin(
    name="sleeper",
    summary="Benchmark task: the door's shapes, rollouts that sleep (benchmarks/).",
    options=SleeperOptions,
    define=define,
    simulator=lambda options: Sleeper(options.job_s, options.job_jitter),
)
