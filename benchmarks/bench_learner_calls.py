"""The learner's per-job calls in process, in this checkout and, in turn, in another one.

Run: python -m benchmarks.bench_learner_calls [--against DIR] [--rounds 2]

Times, without Zenoh and without workers, on the sleeper task's shapes (the door's: 10
samples of 100 steps, dU 8): the PI² dual of one batch (`solve_temperatures` on [10,
100] costs, ms a call, best of 5 x 200), the learner's PI² step of a batch (`MDGPS.submit`
of 300 global-sampling batches, CPU ms a batch, best of 3), a lease (`Learner.handle`
of a `jobs` request with 3,000 jobs on the board, 128 workers, µs a request) and a
batch's accept (`Learner.handle` of a `results` request: decoding, the checks and the
signed ack, without its PI² step; CPU ms a batch of 300, best of 3). With
`--against DIR` (another checkout, e.g. a `git worktree` of an earlier commit) each
round measures both, one after the other, each in a process of its own that imports
`pigps`, `services` and `workers` from its checkout: a ratio measured in one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

HERE = Path(__file__).resolve().parent
JOBS = 300
LEASES = 3000


def _config(instances: int, site: Path):
    sys.path.insert(0, str(site))
    from services.config import load_config

    return load_config(
        overrides=[
            "task=sleeper",
            "run_id=calls",
            "task_options.job_s=0",
            "algorithm.iterations=1",
            "algorithm.init_iterations=0",
            "algorithm.after_init=global",
            f"algorithm.instances_per_iteration={instances}",
            "algorithm.n_samples=10",
            "algorithm.policy.steps=1",
            "service.samples_per_job=null",
            "service.audit_fraction=0",
            "service.requests_per_s=1e9",
        ]
    )


def dual_ms() -> float:
    import numpy as np

    from pigps.pi2 import cost_to_go, solve_temperatures

    S = cost_to_go(np.random.default_rng(0).random((10, 100)) * 5)
    return 1e3 * min(timeit.repeat(lambda: solve_temperatures(S, 1.0), number=200, repeat=5)) / 200


def submit_ms(site: Path) -> float:
    from pigps.mdgps import MDGPS
    from workers.jobs import execute_job
    from workers.tasks import make_simulator

    config = _config(JOBS, site)
    task = config.task_definition()
    sim = make_simulator("sleeper", {"job_s": 0})
    best = float("inf")
    for _ in range(3):
        algo = MDGPS(config.algorithm, task.spec, task.fixed_instances, task.initial_controllers)
        plan = algo.plan()
        batches = [execute_job(sim, r, algo.policy) for r in plan]
        start = time.process_time()
        for request, batch in zip(plan, batches, strict=True):
            algo.submit(request.instance, batch)
        best = min(best, 1e3 * (time.process_time() - start) / len(plan))
    return best


def lease_us(site: Path) -> float:
    from proto.codec import encode
    from proto.messages import JobRequest
    from services.learner import Learner

    learner = Learner(_config(LEASES, site), Path(tempfile.mkdtemp()))
    payload = encode(JobRequest(run_id="calls"))
    workers = [f"w{i}" for i in range(128)]
    for w in workers:
        learner.worker_joined(w)
    start = time.perf_counter()
    for i in range(LEASES):
        learner.handle("jobs", payload, workers[i % len(workers)])
    return 1e6 * (time.perf_counter() - start) / LEASES


def accept_ms(site: Path) -> float:
    """CPU ms of `Learner.handle` of one `results` request: decoding, the checks, the
    accept and its signed ack (the PI² step is the compute thread's: not run here)."""
    from proto.arrays import WireArray
    from proto.codec import decode, encode
    from proto.messages import JobRequest, RolloutJob, Signed, TrajectoryBatch
    from services.learner import Learner
    from workers.jobs import execute_job
    from workers.tasks import make_simulator
    from workers.wire import request_from_job

    sim = make_simulator("sleeper", {"job_s": 0})
    best = float("inf")
    for _ in range(3):
        learner = Learner(_config(JOBS, site), Path(tempfile.mkdtemp()))
        learner.worker_joined("w0")
        ask = encode(JobRequest(run_id="calls"))
        payloads = []
        for _ in range(JOBS):
            signed = decode(learner.handle("jobs", ask, "w0"), (Signed,), "calls")
            job = decode(signed.body, (RolloutJob,), "calls")
            batch = execute_job(sim, request_from_job(job, sim.spec), learner.algo.policy)
            message = TrajectoryBatch(
                run_id="calls",
                policy_version=job.policy_version,
                job_id=job.job_id,
                iteration=job.iteration,
                instance=job.instance,
                rollout_s=0.0,
                env_steps=batch.n * sim.spec.T,
                **{k: WireArray.of(v) for k, v in batch.to_arrays().items()},
            )
            payloads.append(encode(message))
        start = time.process_time()
        for payload in payloads:
            learner.handle("results", payload, "w0")
        best = min(best, 1e3 * (time.process_time() - start) / JOBS)
        assert learner.rejected.total() == 0, learner.rejected
    return best


def measure_here(checkout: str, site: str) -> None:
    """The child: every call timed with `checkout`'s code, printed as JSON."""
    sys.path.insert(0, checkout)
    import torch

    torch.set_num_threads(1)
    row = {"dual_ms": dual_ms(), "submit_ms": submit_ms(Path(site))}
    row["lease_us"] = lease_us(Path(site))
    row["accept_ms"] = accept_ms(Path(site))
    print(json.dumps(row), flush=True)


def measure_in(checkout: Path, site: Path) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--child", str(checkout), str(site)]
    run = subprocess.run(command, capture_output=True, text=True)
    if run.returncode != 0:
        tail = "\n".join(run.stderr.strip().splitlines()[-5:])
        sys.exit(f"measuring {checkout} failed:\n{tail}")
    return json.loads(run.stdout.splitlines()[-1])


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        measure_here(sys.argv[2], sys.argv[3])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", type=Path, help="Another checkout, measured in turn.")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    if args.against is not None and not (args.against / "pigps" / "mdgps.py").is_file():
        parser.error(f"--against {args.against}: not a pigps checkout (no pigps/mdgps.py)")
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    from benchmarks.bench_many_workers import install_sleeper

    site = install_sleeper(Path(tempfile.mkdtemp()))
    checkouts = [("this", HERE.parent)] + ([("against", args.against)] if args.against else [])
    for rnd in range(args.rounds):
        for name, path in checkouts:
            r = measure_in(path.resolve(), site)
            print(
                f"round {rnd + 1}, {name:>7} ({path}): PI² dual {r['dual_ms']:.3f} ms, "
                f"submit {r['submit_ms']:.3f} CPU ms a batch, lease {r['lease_us']:.1f} µs, "
                f"accept {r['accept_ms']:.3f} CPU ms a batch",
                flush=True,
            )


if __name__ == "__main__":
    main()
