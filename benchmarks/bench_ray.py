"""pigps's learner and workers over Zenoh against Ray actors, on the same door rollouts.

Run: pip install -e .[bench]; python -m benchmarks.bench_ray [--jobs 35 --samples 10 --workers 2]

The same `jobs` jobs of `samples` door rollouts (one global-sampling iteration of the
state-based door: random poses, the noisy initial global policy, the same seeds; the
door run's 350 rollouts by default) are run

1. in this process, no transport: the simulation alone (`pigps.driver.execute`);
2. by `workers` Ray actors, each owning a simulator from `workers/`; `ray.util.ActorPool`
   hands each job to whichever actor is free, as pigps's leases do;
3. by pigps's learner and `workers` worker processes over Zenoh on loopback
   (`benchmarks.bench_service.over_zenoh`): leases, signed messages, the learner's checks
   and the PI² step of every batch.

Both distributed sides start their workers first and time from the first job to the last
result. Printed: rollouts/s of each and their ratio (goal: pigps >= 1.0x Ray), and each
side's overhead per job beyond its own simulation: workers x wall-clock / jobs minus the
seconds its workers spent in `execute`. Ray is a benchmark-only extra, never a runtime
dependency.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_service import over_zenoh
from pigps.driver import execute
from pigps.mdgps import RolloutRequest
from pigps.policy import GlobalPolicy
from services.checkpoint import DEMOS
from services.config import RunConfig, load_config, save_config
from services.launcher import free_port
from services.learner import Learner
from workers.demos import record_run_demos
from workers.tasks import make_simulator


def door_config(jobs: int, samples: int, port: int, *overrides: str) -> RunConfig:
    """One iteration of `jobs` random door poses x `samples` rollouts of the global policy."""
    endpoint = f"tcp/127.0.0.1:{port}"
    return load_config(
        overrides=[
            "run_id=bench-ray",
            "task=door",
            "algorithm.iterations=1",
            "algorithm.init_iterations=0",
            "algorithm.after_init=global",
            f"algorithm.instances_per_iteration={jobs}",
            f"algorithm.n_samples={samples}",
            "algorithm.policy.steps=1",
            "service.samples_per_job=null",  # one job an instance, as the baseline
            f'learner_zenoh.listen=["{endpoint}"]',
            f'worker_zenoh.connect=["{endpoint}"]',
            *overrides,
        ]
    )


def run_dir_with_demos(config: RunConfig) -> Path:
    """A fresh run directory holding the config and the door's demonstrations."""
    run_dir = Path(tempfile.mkdtemp())
    save_config(config, run_dir)
    record_run_demos(config, run_dir)
    return run_dir


class RolloutActor:
    """A Ray actor's body: one simulator and the policy, reused for every job."""

    def __init__(self, config: RunConfig, policy: GlobalPolicy):
        import torch

        torch.set_num_threads(1)
        self.sim = make_simulator(config.task, config.task_options)
        self.policy = policy

    def run(self, request: RolloutRequest) -> tuple[dict[str, np.ndarray], float]:
        """-> the batch's arrays and the seconds spent simulating it."""
        start = time.perf_counter()
        batch = execute(self.sim, request, self.policy)
        return batch.to_arrays(), time.perf_counter() - start


def in_process(config: RunConfig, requests: list[RolloutRequest], policy: GlobalPolicy) -> float:
    """Seconds per job of the simulation alone, in this process (after one warm-up job)."""
    actor = RolloutActor(config, policy)
    actor.run(requests[0])
    return sum(actor.run(r)[1] for r in requests) / len(requests)


def with_ray(
    config: RunConfig, requests: list[RolloutRequest], policy: GlobalPolicy, workers: int
) -> tuple[float, float]:
    """-> (wall-clock from the first job to the last result, seconds spent simulating)."""
    import ray
    from ray.util import ActorPool

    env = {"OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "")}
    ray.init(
        num_cpus=workers,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": env},
    )
    try:
        remote = ray.remote(num_cpus=1)(RolloutActor)
        actors = [remote.remote(config, policy) for _ in range(workers)]
        ray.get([a.run.remote(requests[0]) for a in actors])  # start-up and warm-up
        start = time.perf_counter()
        results = list(ActorPool(actors).map_unordered(lambda a, r: a.run.remote(r), requests))
        wall = time.perf_counter() - start
    finally:
        ray.shutdown()
    return wall, sum(seconds for _, seconds in results)


def with_pigps(config: RunConfig, run_dir: Path, workers: int) -> tuple[float, float]:
    """-> (wall-clock from the first lease to the last accepted batch, worker seconds)."""
    a, T = config.algorithm, config.task_definition().spec.T
    steps_per_s = over_zenoh(config, workers, run_dir)
    wall = a.instances_per_iteration * a.n_samples * T / steps_per_s
    with (run_dir / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return wall, float(rows[-1]["rollout_s"])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--jobs", type=int, default=35)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    config = door_config(args.jobs, args.samples, free_port())
    run_dir = run_dir_with_demos(config)
    learner = Learner(config, run_dir)  # the jobs and the policy, as the service plans them
    requests, policy = learner.algo.plan(), learner.algo.policy
    rollouts = args.jobs * args.samples

    sim = in_process(config, requests, policy)
    sides = {"Ray actors": with_ray(config, requests, policy, args.workers)}
    # pigps audits 5% of the jobs by default: another worker runs them again (extra
    # rollouts Ray does not make); without audits it does what the Ray side does.
    for name, audits in (("pigps, no audits", 0.0), ("pigps, 5% audited", 0.05)):
        side = door_config(args.jobs, args.samples, free_port(), f"service.audit_fraction={audits}")
        fresh = Path(tempfile.mkdtemp())  # a run of its own, from the same demonstrations
        shutil.copy(run_dir / DEMOS, fresh / DEMOS)
        sides[name] = with_pigps(side, fresh, args.workers)
    print(f"{args.jobs} door jobs x {args.samples} rollouts, {args.workers} workers")
    print(f"simulation alone, one process: {sim:.3f} s a job")
    for name, (wall, simulated) in sides.items():
        overhead = args.workers * wall / args.jobs - simulated / args.jobs
        print(
            f"{name:17s}: {rollouts / wall:6.1f} rollouts/s ({wall:.2f} s), "
            f"simulating {simulated / args.jobs:.3f} s a job, "
            f"overhead {1e3 * overhead:6.1f} ms a job"
        )
    ray_wall = sides["Ray actors"][0]
    for name in ("pigps, no audits", "pigps, 5% audited"):
        print(f"{name} / Ray throughput: {ray_wall / sides[name][0]:.2f}x (goal >= 1.0)")


if __name__ == "__main__":
    main()
