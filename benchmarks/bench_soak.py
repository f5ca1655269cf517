"""Soak: a long run's memory, open files and checkpoint directory, iteration by iteration.

Run: python -m benchmarks.bench_soak [--iterations 1000] [--workers 2] [--out DIR]

`pigps train pointmass` as processes (learner + workers over Zenoh on loopback), each
iteration made as cheap as the service allows (one instance, 2 samples, one gradient
step) so that a thousand iterations exercise leases, acks, policy publications, fits,
checkpoints and logs a thousand times in a few minutes. Checkpoint retention keeps the
3 newest and every 100th. Every iteration (a new metrics.csv row) the sampler reads each
process's resident memory and open file descriptors from /proc, and the checkpoint
directory's size. Reported: each process's RSS and descriptors after warm-up (10% of
the iterations) and at the end, their growth, and the checkpoint directory's largest
size. Goal (issue 31): growth under 10% after warm-up; the directory bounded.
Writes DIR/soak.json and DIR/soak.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SETTINGS = [
    "algorithm.n_samples=2",
    "algorithm.instances_per_iteration=1",
    "algorithm.init_iterations=0",
    "algorithm.after_init=global",
    "algorithm.policy.steps=1",
    "algorithm.policy.lr_global=1e-5",
    "algorithm.replay_iterations=0",
    "service.keep_checkpoints=3",
    "service.keep_every=100",
]


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _fds(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def _rows(run_dir: Path) -> int:
    try:
        return max(0, len((run_dir / "metrics.csv").read_text().splitlines()) - 1)
    except OSError:
        return 0


def _dir_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.glob("*") if f.is_file()) / 2**20


def soak(iterations: int, workers: int, out: Path) -> dict:
    run_dir = out / "run"
    overrides = [a for s in [f"algorithm.iterations={iterations}", *SETTINGS] for a in ("--set", s)]
    command = [sys.executable, "-m", "services.cli", "train", "pointmass", "--no-evaluate"]
    command += ["--workers", str(workers), "--run-dir", str(run_dir), "--log-level", "WARNING"]
    train = subprocess.Popen([*command, *overrides], stdout=subprocess.DEVNULL)
    samples: list[dict] = []
    seen, start = 0, time.monotonic()
    while train.poll() is None:
        done = _rows(run_dir)
        pids_file = run_dir / "processes.json"
        if done > seen and pids_file.exists():
            seen = done
            pids = json.loads(pids_file.read_text())
            names = {"learner": pids["learner"]}
            names.update({f"worker-{i}": p for i, p in enumerate(pids["workers"])})
            samples.append(
                {
                    "iteration": done,
                    "t": time.monotonic() - start,
                    "rss_mb": {n: _rss_mb(p) for n, p in names.items()},
                    "fds": {n: _fds(p) for n, p in names.items()},
                    "checkpoints_mb": _dir_mb(run_dir / "checkpoints"),
                }
            )
        time.sleep(0.02)
    if train.returncode != 0:
        raise RuntimeError(f"the soak run failed ({train.returncode}): see {run_dir}")
    warm = [s for s in samples if s["iteration"] >= iterations // 10]
    first, last = warm[0], warm[-1]
    processes = {}
    for name in first["rss_mb"]:
        series = [(s["rss_mb"][name], s["fds"][name]) for s in warm if s["rss_mb"][name]]
        rss0, fd0 = series[0]
        rss1, fd1 = series[-1]
        processes[name] = {
            "rss_mb": [rss0, rss1],
            "rss_growth": rss1 / rss0 - 1,
            "rss_max_mb": max(r for r, _ in series),
            "fds": [fd0, fd1],
            "fd_growth": fd1 / fd0 - 1,
        }
    return {
        "iterations": iterations,
        "workers": workers,
        "wall_s": samples[-1]["t"] if samples else None,
        "sampled_iterations": len(samples),
        "warm_up": [first["iteration"], last["iteration"]],
        "processes": processes,
        "checkpoints_mb_max": max(s["checkpoints_mb"] for s in samples),
        "checkpoints_kept": sorted(p.name for p in (run_dir / "checkpoints").glob("iter_*")),
        "samples": samples,
    }


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rss, ax_fd) = plt.subplots(1, 2, figsize=(9, 3.5))
    it = [s["iteration"] for s in result["samples"]]
    for name in result["processes"]:
        ax_rss.plot(it, [s["rss_mb"][name] for s in result["samples"]], label=name)
        ax_fd.plot(it, [s["fds"][name] for s in result["samples"]], label=name)
    ax_rss.set(xlabel="iteration", ylabel="resident memory, MiB", ylim=(0, None))
    ax_fd.set(xlabel="iteration", ylabel="open file descriptors", ylim=(0, None))
    ax_rss.legend()
    fig.suptitle(f"soak: {result['iterations']} iterations, {result['workers']} workers")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/soak"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    result = soak(args.iterations, args.workers, args.out)
    (args.out / "soak.json").write_text(json.dumps(result, indent=1))
    plot(result, args.out / "soak.png")
    print(f"{result['iterations']} iterations in {result['wall_s']:.0f} s")
    for name, p in result["processes"].items():
        print(
            f"{name:9s} RSS {p['rss_mb'][0]:.0f} -> {p['rss_mb'][1]:.0f} MiB "
            f"({100 * p['rss_growth']:+.1f}%), fds {p['fds'][0]} -> {p['fds'][1]} "
            f"({100 * p['fd_growth']:+.1f}%)"
        )
    print(
        f"checkpoints: at most {result['checkpoints_mb_max']:.2f} MiB, kept "
        f"{len(result['checkpoints_kept'])} files"
    )


if __name__ == "__main__":
    main()
