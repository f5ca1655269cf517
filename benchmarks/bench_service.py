"""Service overhead: rollout throughput over Zenoh vs without transport, and policy broadcast.

Run: python -m benchmarks.bench_service [--instances 24 --samples 100 --workers 2]

1. Throughput. The same rollout jobs (one iteration of `instances` jobs of `samples`
   point-mass rollouts each, noisy global policy) are run (a) by `workers` processes
   with no transport (a spawn pool), and (b) by the learner with `workers` worker
   processes over Zenoh on loopback. Both measured in this run; the ratio (b)/(a) is
   the share of throughput the service keeps (target >= 0.95).
2. Broadcast latency. The learner's publisher puts a 1 MB and an 8 MB policy message;
   the time until every worker session has it, median over repeats.
3. Join latency (`--join`, alone). A worker started 2-3 s before its learner (as the
   launcher starts them, during the demonstrations): from the learner's session opening
   to the worker's first answered query, with Zenoh's own reconnect schedule and with
   `ZenohSettings.connect_retry_max_ms` at 1 s and at 100 ms (pigps train's workers), the
   mean over 5 head starts between 2 and 3 s (where in its retry schedule it is).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from pigps.driver import execute
from proto.session import open_session, zenoh_config
from proto.settings import ZenohSettings
from services.config import RunConfig, load_config, save_config
from services.launcher import free_port
from services.learner import Learner
from services.transport import LearnerServer


def _config(instances: int, samples: int, port: int) -> RunConfig:
    endpoint = f"tcp/127.0.0.1:{port}"
    return load_config(
        overrides=[
            "run_id=bench",
            "algorithm.iterations=1",
            "algorithm.init_iterations=0",
            "algorithm.after_init=global",
            f"algorithm.instances_per_iteration={instances}",
            f"algorithm.n_samples={samples}",
            "algorithm.policy.steps=1",
            "service.samples_per_job=null",  # one job an instance, as the baseline
            f'learner_zenoh.listen=["{endpoint}"]',
            f'worker_zenoh.connect=["{endpoint}"]',
        ]
    )


def _run_job(args) -> int:
    import torch

    torch.set_num_threads(1)
    config, index = args
    learner = Learner(config, Path(tempfile.mkdtemp()))
    request = learner.algo.plan()[index]
    from workers.tasks import make_simulator

    batch = execute(make_simulator(config.task, {}), request, learner.algo.policy)
    return batch.n * batch.X.shape[1]


def without_transport(config: RunConfig, workers: int) -> float:
    """Env steps/s of the same jobs in `workers` processes (1: one process), no transport."""
    ctx = multiprocessing.get_context("spawn")
    jobs = [(config, i) for i in range(config.algorithm.instances_per_iteration)]
    with ctx.Pool(workers) as pool:
        pool.map(_run_job, jobs[:workers])  # warm-up: imports, torch init
        start = time.perf_counter()
        steps = sum(pool.map(_run_job, jobs, chunksize=1))
        return steps / (time.perf_counter() - start)


def over_zenoh(config: RunConfig, workers: int, run_dir: Path | None = None) -> float:
    """Env steps/s from the first lease to the last accepted batch, workers over Zenoh;
    the learner writes into `run_dir` (a fresh one by default)."""
    run_dir = run_dir or Path(tempfile.mkdtemp())
    path = save_config(config, run_dir / "cfg")
    learner = Learner(config, run_dir)
    learner.paused = True  # start the clock only once every worker is up
    server = LearnerServer(learner, config.learner_zenoh)
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "worker",
                "--config",
                str(path),
                "--id",
                f"bench-{i}",
                "--learner-key",
                learner.public_key,
                "--log-level",
                "WARNING",
            ],
            stderr=subprocess.DEVNULL,
        )
        for i in range(workers)
    ]
    stop = threading.Event()
    try:
        while len(learner.live_workers) < workers:
            time.sleep(0.05)
        time.sleep(1.0)  # let every worker finish its hello and policy fetch
        learner.paused = False
        learner.run(stop)
    finally:
        for p in procs:
            p.wait(timeout=60)
        server.close()
    spec = learner.spec
    steps = config.algorithm.instances_per_iteration * config.algorithm.n_samples * spec.T
    # Each worker pays its start-up before its first job; count from the first lease.
    return steps / (learner.last_accept_at - learner.first_lease_at)


def broadcast_latency(size: int, workers: int, repeats: int) -> float:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    import zenoh

    publisher_session = open_session(ZenohSettings(listen=[endpoint]))
    subscribers = [open_session(ZenohSettings(connect=[endpoint])) for _ in range(workers)]
    received: list[list[float]] = [[] for _ in range(workers)]
    subs = [
        s.declare_subscriber(
            "bench/policy", lambda sample, i=i: received[i].append(time.perf_counter())
        )
        for i, s in enumerate(subscribers)
    ]
    pub = publisher_session.declare_publisher(
        "bench/policy", congestion_control=zenoh.CongestionControl.BLOCK
    )
    time.sleep(0.5)
    payload = bytes(size)
    latencies = []
    for r in range(repeats):
        start = time.perf_counter()
        pub.put(payload)
        while any(len(x) <= r for x in received):
            time.sleep(0.0002)
        latencies.append(max(x[r] for x in received) - start)
    for s in subs:
        s.undeclare()
    pub.undeclare()
    for s in [*subscribers, publisher_session]:
        s.close()
    return statistics.median(latencies)


def join_latency(retry_max_ms: int | None, head_start_s: float = 3.0) -> float:
    """A worker's session opened `head_start_s` before the learner's: seconds from the
    learner's session opening to the worker's first answered query, with our
    `connect_retry_max_ms` (or, None, Zenoh's own retry: 1 s doubling to 4 s)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    worker_settings = ZenohSettings(connect=[endpoint])
    config = zenoh_config(worker_settings)
    if retry_max_ms is None:
        config.insert_json5("connect/retry", "null")
    else:
        retry = worker_settings.model_copy(update={"connect_retry_max_ms": retry_max_ms})
        config = zenoh_config(retry)
    import zenoh

    worker = zenoh.open(config)
    time.sleep(head_start_s)
    learner = open_session(ZenohSettings(listen=[endpoint]))
    start = time.perf_counter()
    queryable = learner.declare_queryable("bench/hello", lambda q: q.reply("bench/hello", b"x"))
    try:
        while not [r for r in worker.get("bench/hello", timeout=0.2) if r.ok is not None]:
            time.sleep(0.01)
        return time.perf_counter() - start
    finally:
        queryable.undeclare()
        learner.close()
        worker.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--instances", type=int, default=24)
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--join", action="store_true", help="only the join latency (3.)")
    args = parser.parse_args()
    if args.join:
        retries = (
            ("Zenoh's own retry", None),
            ("connect_retry_max_ms 1000", 1000),
            ("connect_retry_max_ms 100 (pigps train's workers)", 100),
        )
        heads = (2.0, 2.25, 2.5, 2.75, 3.0)  # how long before: where in its retry schedule
        for name, ms in retries:
            lat = statistics.mean(join_latency(ms, head) for head in heads)
            print(
                f"worker started 2-3 s before the learner, {name}: joins {lat:.2f} s after it "
                "(mean of 5 head starts)"
            )
        return
    config = _config(args.instances, args.samples, free_port())
    single = without_transport(config, 1)
    pool = without_transport(config, args.workers)
    dist = over_zenoh(config, args.workers)
    print(f"jobs: {args.instances} x {args.samples} point-mass rollouts, {args.workers} workers")
    print(f"one process, no transport:        {single:10.0f} env steps/s")
    print(f"{args.workers} processes, no transport:      {pool:10.0f} env steps/s")
    print(f"learner + {args.workers} workers over Zenoh:  {dist:10.0f} env steps/s")
    print(f"ratio vs one process (target >= 0.95): {dist / single:.3f}")
    print(f"ratio vs {args.workers} processes (ideal scaling): {dist / pool:.3f}")
    for size in (1 << 20, 8 << 20):
        lat = broadcast_latency(size, args.workers, args.repeats)
        print(
            f"policy broadcast {size >> 20} MB to {args.workers} workers: {lat * 1e3:.2f} ms median"
        )


if __name__ == "__main__":
    main()
