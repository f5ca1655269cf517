"""Many workers: what the learner sustains, and its lease latency, with 2 to 128 workers.

Run: python -m benchmarks.bench_many_workers [--workers 2,8,32,128] [--jobs-per-worker 6]
     [--job-s 0.17] [--job-jitter 0] [--repeats 1] [--compare-meshed] [--compare-shm]
     [--compare-serve-threads K] [--compare-pi2-process] [--out runs/many-workers]

Each worker is a real `Worker` with its own Zenoh session (16 to a host process), on
loopback, serving one iteration of `workers x jobs-per-worker` jobs of 10 samples (at
least `least-jobs`). The simulator is `benchmarks/sleeper_task.py`, installed as a task
plugin: the door's dimensions (a 10-sample batch is 0.6 MB on the wire), a rollout that
sleeps the door's per-job time (all alike, or spread by `--job-jitter`), so the 2 cores
are not spent simulating. Measured from the first lease until the last batch is
PI²-stepped (not only accepted: a learner that accepts faster than it steps falls
behind): jobs/s and trajectories/s; the CPU time per
job over that phase of the learner process (decoding, checks, PI² steps, leases, its
Zenoh threads; not the fit) and of the worker host processes, with their shares of one
core; how long after the last accepted batch the last PI² step came; and each `jobs`
request's round trip at the workers (p50, p99). The ideal rate is workers / job-s jobs
a second. `--compare-meshed` measures each fleet again as Zenoh's defaults had it
(`MESHED`), `--compare-shm` with Zenoh's shared-memory transport on (`SHARED_MEMORY`),
`--compare-serve-threads K` with K threads answering the learner's leases,
`--compare-pi2-process` with the PI² steps in a child process (`service.pi2_process`). Each row
also gives, at the learner, a lease's and a batch's time from the thread taking it to
its reply (p50, p99; `LearnerServer.service_times`).
Goal (issue 31): >= 2,000 trajectories/s and lease p99 <= 10 ms with 128 workers, the
cost per job flat. `--repeats R` measures each fleet R times in turn (the plot shows the
medians). Each measurement's learner runs in a process of its own. Writes
OUT/many_workers.json and .png.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from itertools import product
from pathlib import Path

import numpy as np

PER_HOST = 16
HOST_TIMEOUT_S = 20.0  # after the run, for a host's workers to hear 'done' and finish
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

    def report(*_: object) -> None:
        print(json.dumps(times), flush=True)
        os._exit(0)

    signal.signal(signal.SIGTERM, report)  # the parent's, once the run is over
    stop = threading.Event()
    links = [TimedLink(config.worker_zenoh, config.run_id, i) for i in ids]
    workers = [Worker(link, config.run_id, i, key) for link, i in zip(links, ids, strict=True)]
    threads = [threading.Thread(target=w.run, args=(stop,)) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(json.dumps(times), flush=True)  # before closing: meshed sessions close slowly
    for link in links:
        link.close()


def host_times(host: subprocess.Popen, timeout: float) -> tuple[list[float], bool]:
    """A host's round trips, and whether its workers all heard 'done' within `timeout`
    of the run's end (else it is told to report what it has: some never heard it)."""
    ready, _, _ = select.select([host.stdout], [], [], timeout)
    if not ready:
        host.terminate()
    return json.loads(host.stdout.readline()), bool(ready)


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (Linux's /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# What the sessions did before pigps set them (Zenoh's defaults, on loopback here): every
# peer listens, the learner tells each worker of the others and they connect to each
# other, and idle workers ask for a job 20 times a second however many they are.
MESHED = [
    "learner_zenoh.gossip=true",
    "worker_zenoh.gossip=true",
    'worker_zenoh.listen=["tcp/127.0.0.1:0"]',
    "service.idle_polls_per_s=1e9",
]

# Zenoh's default, off in pigps's sessions since: its 16 MB pool per session, locked in
# memory, cost the 128 workers of one host 10-17 CPU ms a job against 4-7.
SHARED_MEMORY = ["learner_zenoh.shared_memory=true", "worker_zenoh.shared_memory=true"]


def measure(
    n: int,
    jobs: int,
    job_s: float,
    site: Path,
    extra: Sequence[str] = (),
    iterations: int = 1,
    job_jitter: float = 0.0,
    serve_threads: int | None = None,
) -> dict:
    """`iterations` > 1: the rates are the whole run's (and its fits'); "iteration_wall_s"
    lists each iteration's wall-clock, from its policy's publication to its fit's end."""
    from services.checkpoint import read_metrics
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
            f"task_options.job_jitter={job_jitter}",
            f"algorithm.iterations={iterations}",
            "algorithm.init_iterations=0",
            "algorithm.after_init=global",
            f"algorithm.instances_per_iteration={jobs}",
            "algorithm.n_samples=10",
            "algorithm.policy.steps=1",
            "service.samples_per_job=null",  # one job an instance, as measured before
            "service.audit_fraction=0",
            f'learner_zenoh.listen=["{endpoint}"]',
            f'worker_zenoh.connect=["{endpoint}"]',
            *extra,
        ]
    )
    run_dir = Path(tempfile.mkdtemp())
    path = save_config(config, run_dir / "cfg")
    learner = Learner(config, run_dir)
    learner.paused = True  # the clock starts once every worker is up
    threads = {} if serve_threads is None else {"serve_threads": serve_threads}
    server = LearnerServer(learner, config.learner_zenoh, **threads)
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
        hosts_cpu = sum(process_cpu_s(h.pid) for h in hosts)
        served = {e: len(server.service_times[e]) for e in ("jobs", "results")}
        cpu, learner.paused = time.process_time(), False
        runner.start()
        while learner.samples_total < 10 * jobs * iterations:  # the rollout phase's CPU only
            time.sleep(0.001)
        cpu, stepped_at = time.process_time() - cpu, learner.clock()
        hosts_cpu = sum(process_cpu_s(h.pid) for h in hosts) - hosts_cpu
        # At the learner: each request from our thread taking it to its reply.
        inside = {e: list(server.service_times[e])[k:] for e, k in served.items()}
        runner.join()
        heard = [host_times(h, HOST_TIMEOUT_S) for h in hosts]
        latencies = [x for times, _ in heard for x in times]
        hung = sum(not finished for _, finished in heard)
    finally:
        for h in hosts:
            if h.poll() is None:
                h.kill()
        server.close()
    # Until the last batch is PI²-stepped, not only accepted: a learner that accepts
    # faster than it steps falls behind, and does not sustain the rate.
    wall = stepped_at - learner.first_lease_at
    lag = stepped_at - learner.last_accept_at
    jobs *= iterations
    return {
        "iteration_wall_s": [float(r["wall_s"]) for r in read_metrics(run_dir)],
        "workers": n,
        "jobs": jobs,
        "wall_s": wall,
        "jobs_per_s": jobs / wall,
        "trajectories_per_s": 10 * jobs / wall,
        "job_s": job_s,
        "job_jitter": job_jitter,
        "ideal_jobs_per_s": n / job_s,
        "step_lag_s": lag,
        "learner_cpu_ms_per_job": 1000 * cpu / jobs,
        "learner_core_share": cpu / wall,
        "workers_cpu_ms_per_job": 1000 * hosts_cpu / jobs,
        "workers_core_share": hosts_cpu / wall,
        "lease_p50_ms": 1000 * float(np.percentile(latencies, 50)),
        "lease_p99_ms": 1000 * float(np.percentile(latencies, 99)),
        "requests": len(latencies),
        **{
            f"{e}_served_p{q}_ms": 1000 * float(np.percentile(times, q))
            for e, times in inside.items()
            for q in (50, 99)
        },
        "hosts_hung": hung,
    }


def measure_apart(
    n: int,
    jobs: int,
    job_s: float,
    site: Path,
    extra: Sequence[str],
    jitter: float,
    serve_threads: int | None = None,
):
    """`measure` in a learner process of its own, so that no measurement inherits an
    earlier one's sessions, threads or memory."""
    spec = {"n": n, "jobs": jobs, "job_s": job_s, "site": str(site), "extra": list(extra)}
    spec["serve_threads"] = serve_threads
    command = [sys.executable, "-m", "benchmarks.bench_many_workers", "--measure"]
    run = subprocess.run(
        [*command, json.dumps({**spec, "job_jitter": jitter})],
        stdout=subprocess.PIPE,
        text=True,
        check=True,
        cwd=HERE.parent,
    )
    return json.loads(run.stdout.splitlines()[-1])


def host_speed_ms() -> float:
    """This host's speed just now: CPU ms of one PI² dual of a 10-sample door batch
    (`pigps.pi2.solve_temperatures`, [10, 100]), the best of 5 x 100. The host's speed
    varied 2x between runs minutes apart; rows are comparable through it."""
    from pigps.pi2 import cost_to_go, solve_temperatures

    S = cost_to_go(np.random.default_rng(0).random((10, 100)))
    best = float("inf")
    for _ in range(5):
        start = time.process_time()
        for _ in range(100):
            solve_temperatures(S, 1.0)
        best = min(best, (time.process_time() - start) * 10)
    return best


def measure_here(spec: dict) -> None:
    """The `--measure` process: one `measure` of `spec`, printed as JSON."""
    import torch

    torch.set_num_threads(1)  # as `pigps learner` runs (service.fit_threads)
    sys.path.insert(0, spec["site"])
    site = Path(spec.pop("site"))
    n, jobs, job_s = spec.pop("n"), spec.pop("jobs"), spec.pop("job_s")
    speed = host_speed_ms()
    print(json.dumps({**measure(n, jobs, job_s, site, **spec), "host_dual_ms": speed}))


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rate, ax_cost) = plt.subplots(1, 2, figsize=(9, 3.5))
    variants = dict.fromkeys(r["variant"] for r in rows)
    for variant, style in zip(variants, ("o-", "s:", "^--", "v-."), strict=False):
        mine = [r for r in rows if r["variant"] == variant]
        if not mine:
            continue
        n = sorted({r["workers"] for r in mine})

        def median(key: str, mine=mine, n=n) -> list[float]:  # over a fleet's repeats
            return [float(np.median([r[key] for r in mine if r["workers"] == k])) for k in n]

        ax_rate.plot(n, median("trajectories_per_s"), style, label=variant)
        for who, colour in (("learner", "C0"), ("workers", "C1")):
            cost = median(f"{who}_cpu_ms_per_job")
            ax_cost.plot(n, cost, style, color=colour, label=f"{who}, {variant}")
    n = sorted({r["workers"] for r in rows})
    ax_rate.plot(n, [10 * k / rows[0]["job_s"] for k in n], "k--", label="workers / job time")
    ax_rate.set(xscale="log", yscale="log", xlabel="workers", ylabel="trajectories / s")
    ax_rate.legend()
    ax_cost.set(xscale="log", yscale="log", xlabel="workers", ylabel="CPU ms per job")
    ax_cost.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    if sys.argv[1:2] == ["--host"]:
        host(sys.argv[2], sys.argv[3], sys.argv[4:])
        return
    if sys.argv[1:2] == ["--measure"]:
        measure_here(json.loads(sys.argv[2]))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="2,8,32,128")
    parser.add_argument("--jobs-per-worker", type=int, default=6)
    parser.add_argument("--least-jobs", type=int, default=60, help="At least this many a run.")
    parser.add_argument("--job-s", type=float, default=0.17)
    parser.add_argument(
        "--job-jitter",
        type=float,
        default=0.0,
        help="Each job sleeps job-s times 1 +- up to this (uniform); 0: all alike.",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/many-workers"))
    parser.add_argument(
        "--compare-meshed",
        action="store_true",
        help="Also measure each fleet as Zenoh's defaults had it (MESHED), in the same run.",
    )
    parser.add_argument(
        "--repeats", type=int, default=1, help="Measure each fleet this many times, in turn."
    )
    parser.add_argument(
        "--compare-shm",
        action="store_true",
        help="Also measure each fleet with Zenoh's shared memory on (SHARED_MEMORY).",
    )
    parser.add_argument(
        "--compare-pi2-process",
        action="store_true",
        help="Also measure each fleet with the PI² steps in a child process (service.pi2_process).",
    )
    parser.add_argument(
        "--compare-serve-threads",
        type=int,
        metavar="K",
        help="Also measure each fleet with K threads answering the learner's leases "
        "(services.transport.SERVE_THREADS by default).",
    )
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    site = install_sleeper(Path(tempfile.mkdtemp()))
    rows = []
    variants = [("pigps", [], None)] + ([("meshed", MESHED, None)] if args.compare_meshed else [])
    variants += [("shm", SHARED_MEMORY, None)] if args.compare_shm else []
    apart = ["service.pi2_process=true"]
    variants += [("pi2proc", apart, None)] if args.compare_pi2_process else []
    k = args.compare_serve_threads
    if k is not None and k < 1:
        parser.error("--compare-serve-threads must be at least 1")
    variants += [(f"serve{k}", [], k)] if k is not None else []
    for n in (int(x) for x in args.workers.split(",")):
        jobs = max(n * args.jobs_per_worker, args.least_jobs)
        for repeat, (variant, extra, serve) in product(range(args.repeats), variants):
            r = measure_apart(n, jobs, args.job_s, site, extra, args.job_jitter, serve)
            rows.append({"variant": variant, "repeat": repeat, **r})
            r = rows[-1]
            print(
                f"{variant:>6} {n:4d} workers: {r['trajectories_per_s']:5.0f} trajectories/s "
                f"(ideal {10 * r['ideal_jobs_per_s']:.0f}); CPU ms/job: learner "
                f"{r['learner_cpu_ms_per_job']:.1f} ({100 * r['learner_core_share']:.0f}% of a "
                f"core), workers {r['workers_cpu_ms_per_job']:.1f} "
                f"({100 * r['workers_core_share']:.0f}%); lease p50 {r['lease_p50_ms']:.1f} ms "
                f"p99 {r['lease_p99_ms']:.1f} ms; last PI² step {r['step_lag_s']:.2f} s after "
                f"the last accept; hosts whose workers never heard 'done': {r['hosts_hung']}; "
                f"host: a PI² dual {r['host_dual_ms']:.3f} ms; at the learner, from taking "
                f"it to the reply: a lease p50/p99 {r['jobs_served_p50_ms']:.1f}/"
                f"{r['jobs_served_p99_ms']:.1f} ms, a batch {r['results_served_p50_ms']:.1f}/"
                f"{r['results_served_p99_ms']:.1f} ms",
                flush=True,
            )
    (args.out / "many_workers.json").write_text(json.dumps(rows, indent=1))
    plot(rows, args.out / "many_workers.png")


if __name__ == "__main__":
    main()
