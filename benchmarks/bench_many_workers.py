"""Many workers: what the learner sustains, and its lease latency, with 2 to 128 workers.

Run: python -m benchmarks.bench_many_workers [--workers 2,8,32,128] [--jobs-per-worker 6]
     [--job-s 0.17] [--out runs/many-workers]

Each worker is a real `Worker` with its own Zenoh session (16 to a host process), on
loopback, serving one iteration of `workers x jobs-per-worker` jobs of 10 samples (at
least `least-jobs`). The
simulator is `benchmarks/sleeper_task.py`, installed as a task plugin: the door's
dimensions (a 10-sample batch is 0.6 MB on the wire), a rollout that sleeps the door's
per-job time, so the 2 cores are not spent simulating. Measured from the first lease to
the last accepted batch: jobs/s and trajectories/s, the learner process's CPU time per
job over that phase (decoding, checks, PI² steps, leases, its Zenoh threads; not the
fit), its share of one core,
and each `jobs` request's round trip at the workers (p50, p99). The ideal rate is
workers / job-s jobs a second. Goal (issue 31): >= 2,000 trajectories/s and lease p99
<= 10 ms with 128 workers, the cost per job flat. Writes OUT/many_workers.json and .png.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

PER_HOST = 16
HERE = Path(__file__).resolve().parent


def install_sleeper(into: Path) -> Path:
    """pip-install benchmarks/sleeper_task.py as a plugin package -> its site directory."""
    source = into / "source"
    source.mkdir(parents=True)
    shutil.copy(HERE / "sleeper_task.py", source / "sleeper_task.py")
    (source / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools>=69"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "sleeper-task"\nversion = "0.1.0"\n'
        '[project.entry-points."pigps.tasks"]\nsleeper = "sleeper_task:TASK"\n'
        '[tool.setuptools]\npy-modules = ["sleeper_task"]\n'
    )
    site = into / "site"
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    pip += ["--no-deps", "--no-build-isolation", "--target", str(site), str(source)]
    subprocess.run(pip, check=True, capture_output=True)
    return site


def host(config_path: str, key: str, ids: list[str]) -> None:
    """A worker host: one Worker and Zenoh session per id until the learner is done;
    prints each `jobs` request's round trip (seconds) as JSON."""
    from services.config import load_config
    from workers.transport import ZenohLink
    from workers.worker import Worker

    config = load_config(Path(config_path))
    times: list[float] = []

    class TimedLink(ZenohLink):
        def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
            start = time.perf_counter()
            reply = super().request(endpoint, payload, timeout)
            if endpoint == "jobs":
                times.append(time.perf_counter() - start)
            return reply

    stop = threading.Event()
    links = [TimedLink(config.worker_zenoh, config.run_id, i) for i in ids]
    workers = [Worker(link, config.run_id, i, key) for link, i in zip(links, ids, strict=True)]
    threads = [threading.Thread(target=w.run, args=(stop,)) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for link in links:
        link.close()
    print(json.dumps(times))


def measure(n: int, jobs: int, job_s: float, site: Path) -> dict:
    from services.config import load_config, save_config
    from services.launcher import free_port
    from services.learner import Learner
    from services.transport import LearnerServer

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = load_config(
        overrides=[
            "task=sleeper",
            f"run_id=many{n}",
            f"task_options.job_s={job_s}",
            "algorithm.iterations=1",
            "algorithm.init_iterations=0",
            "algorithm.after_init=global",
            f"algorithm.instances_per_iteration={jobs}",
            "algorithm.n_samples=10",
            "algorithm.policy.steps=1",
            "service.audit_fraction=0",
            f'learner_zenoh.listen=["{endpoint}"]',
            f'worker_zenoh.connect=["{endpoint}"]',
        ]
    )
    run_dir = Path(tempfile.mkdtemp())
    path = save_config(config, run_dir / "cfg")
    learner = Learner(config, run_dir)
    learner.paused = True  # the clock starts once every worker is up
    server = LearnerServer(learner, config.learner_zenoh)
    env = {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    ids = [f"w{i}" for i in range(n)]
    command = [sys.executable, "-m", "benchmarks.bench_many_workers", "--host", str(path)]
    hosts = [
        subprocess.Popen(
            [*command, learner.public_key, *ids[i : i + PER_HOST]],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            env=env,
            text=True,
        )
        for i in range(0, n, PER_HOST)
    ]
    try:
        while len(learner.live_workers) < n:
            time.sleep(0.05)
        time.sleep(1.0)  # every worker past its hello and policy fetch
        runner = threading.Thread(target=learner.run, args=(threading.Event(),))
        cpu, learner.paused = time.process_time(), False
        runner.start()
        while learner.samples_total < 10 * jobs:  # the CPU time of the rollout phase only
            time.sleep(0.001)
        cpu = time.process_time() - cpu
        runner.join()
        latencies = [x for h in hosts for x in json.loads(h.communicate(timeout=120)[0])]
    finally:
        for h in hosts:
            if h.poll() is None:
                h.kill()
        server.close()
    wall = learner.last_accept_at - learner.first_lease_at
    return {
        "workers": n,
        "jobs": jobs,
        "wall_s": wall,
        "jobs_per_s": jobs / wall,
        "trajectories_per_s": 10 * jobs / wall,
        "ideal_jobs_per_s": n / job_s,
        "learner_cpu_ms_per_job": 1000 * cpu / jobs,
        "learner_core_share": cpu / wall,
        "lease_p50_ms": 1000 * float(np.percentile(latencies, 50)),
        "lease_p99_ms": 1000 * float(np.percentile(latencies, 99)),
        "requests": len(latencies),
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["workers"] for r in rows]
    fig, (ax_rate, ax_cost) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax_rate.plot(n, [r["trajectories_per_s"] for r in rows], "o-", label="sustained")
    ax_rate.plot(n, [10 * r["ideal_jobs_per_s"] for r in rows], "k--", label="workers / job time")
    ax_rate.set(xscale="log", yscale="log", xlabel="workers", ylabel="trajectories / s")
    ax_rate.legend()
    ax_cost.plot(n, [r["learner_cpu_ms_per_job"] for r in rows], "o-")
    ax_cost.set(xscale="log", xlabel="workers", ylabel="learner CPU ms per job", ylim=(0, None))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    if sys.argv[1:2] == ["--host"]:
        host(sys.argv[2], sys.argv[3], sys.argv[4:])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="2,8,32,128")
    parser.add_argument("--jobs-per-worker", type=int, default=6)
    parser.add_argument("--least-jobs", type=int, default=60, help="At least this many a run.")
    parser.add_argument("--job-s", type=float, default=0.17)
    parser.add_argument("--out", type=Path, default=Path("runs/many-workers"))
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)  # as `pigps learner` runs (service.fit_threads)
    args.out.mkdir(parents=True, exist_ok=True)
    site = install_sleeper(Path(tempfile.mkdtemp()))
    sys.path.insert(0, str(site))
    rows = []
    for n in (int(x) for x in args.workers.split(",")):
        jobs = max(n * args.jobs_per_worker, args.least_jobs)
        rows.append(measure(n, jobs, args.job_s, site))
        r = rows[-1]
        print(
            f"{n:4d} workers: {r['trajectories_per_s']:7.0f} trajectories/s "
            f"(ideal {10 * r['ideal_jobs_per_s']:.0f}), learner {r['learner_cpu_ms_per_job']:.2f} "
            f"CPU ms/job, {100 * r['learner_core_share']:.0f}% of a core, lease p50 "
            f"{r['lease_p50_ms']:.1f} ms p99 {r['lease_p99_ms']:.1f} ms",
            flush=True,
        )
    (args.out / "many_workers.json").write_text(json.dumps(rows, indent=1))
    plot(rows, args.out / "many_workers.png")


if __name__ == "__main__":
    main()
