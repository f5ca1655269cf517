"""The whole state-based door run through the service: wall-clock and where it went.

Run: python -m benchmarks.bench_door_run [--workers 2] [--compare 'NAME: KEY=VALUE ...']
     python -m benchmarks.bench_door_run --audits 0,0.05,0.2

`pigps train door --workers 2` in a fresh run directory: 2 initialisation + 5 global
iterations of 5 poses x 10 samples (the paper's 350-rollout budget). Reported: the
wall-clock of the training (from the learner's first iteration to its last checkpoint,
which excludes process start-up and the demonstration recording, printed separately)
and its split into rollouts (worker time / workers), PI² steps, supervised fits, and
learner waiting, and the training's wall-clock over its rollout time (goal <= 1.5x). Each
`--compare` runs the preset again with its settings, one run after the other.
Target: <= 60 s on a 2-core machine. Absolute times depend on the
host, so it also prints the host's raw `mj_step` speed on the door (the development
machine's quiet reference: ~4,400 control steps/s), measured before the run.

`--audits F1,F2,...` runs it once per `service.audit_fraction` (same seed, one after the
other) and prints each run's audit rollouts and wall-clock against the first's: the cost
of audited rollouts (docs/reliability.md#threat-model).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _host_speed() -> float:
    """The door's raw mj_step rate on this host (benchmarks.bench_env), best of 3."""
    from benchmarks.bench_env import env_steps_per_s, raw_steps_per_s
    from workers.door import DoorTask

    task = DoorTask()
    task.apply_instance(task.nominal)
    _, U = env_steps_per_s(task, 10)
    return max(raw_steps_per_s(task, U) for _ in range(3))


def _train(workers: int, *settings: str) -> tuple[list[dict], float]:
    """`pigps train door` in a fresh directory -> its metrics rows and the whole time."""
    run_dir = Path(tempfile.mkdtemp()) / "door"
    start = time.perf_counter()
    overrides = [arg for setting in settings for arg in ("--set", setting)]
    subprocess.run(
        [
            *(sys.executable, "-m", "services.cli", "train", "door", "--no-evaluate"),
            *("--workers", str(workers), "--run-dir", str(run_dir), "--log-level", "WARNING"),
            *overrides,
        ],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    total = time.perf_counter() - start
    with (run_dir / "metrics.csv").open() as fh:
        return list(csv.DictReader(fh)), total


def compare_audits(fractions: list[float], workers: int) -> None:
    base = None
    for fraction in fractions:
        rows, _ = _train(workers, f"service.audit_fraction={fraction}")
        jobs = sum(int(float(r["samples"])) for r in rows) // 10  # 10 samples a job
        audits = sum(int(float(r["audit_jobs"])) + int(float(r["audit_settled"])) for r in rows)
        wall = sum(float(r["wall_s"]) for r in rows)
        base = base or wall
        print(
            f"audit_fraction {fraction:g}: {jobs} jobs + {audits} audit rollouts "
            f"({audits / jobs:.1%} more), training wall-clock {wall:.1f} s ({wall / base:.2f}x)"
        )


def _split(name: str, rows: list[dict], total: float, workers: int) -> float:
    """Print one run's time split -> its training wall-clock over its rollout time."""

    def col(key: str) -> float:
        return sum(float(r[key]) for r in rows)

    wall = col("wall_s")
    rollouts = col("rollout_s") / workers
    samples = sum(int(float(r["samples"])) for r in rows)
    print(f"{name}: {len(rows)} iterations, {samples} rollouts, {workers} workers")
    print(f"training wall-clock: {wall:6.1f} s (target <= 60 s)")
    print(f"  rollouts:          {rollouts:6.1f} s ({col('rollout_s'):.1f} s of worker time)")
    print(f"  PI² steps:         {col('pi2_s'):6.1f} s")
    print(f"  supervised fits:   {col('fit_s'):6.1f} s")
    print(f"  learner waiting:   {col('learner_idle_s'):6.1f} s")
    if "stale_batches" in rows[0]:
        print(f"  stale batches:     {col('stale_batches'):6.0f}")
    print(f"training / rollouts: {wall / rollouts:6.2f}x (goal <= 1.5x)")
    print(f"whole command (start-up, demonstrations, shutdown included): {total:.1f} s")
    return wall / rollouts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--audits", type=str, default="", help="audit fractions, e.g. 0,0.05")
    parser.add_argument(
        "--compare",
        action="append",
        default=[],
        help="'NAME: KEY=VALUE ...': also run the preset with these settings, in this run",
    )
    args = parser.parse_args()
    if args.audits:
        return compare_audits([float(f) for f in args.audits.split(",")], args.workers)
    print(f"host: raw mj_step on the door {_host_speed():.0f} control steps/s (one core)")
    runs = [("door run", ())]
    for text in args.compare:
        name, _, settings = text.partition(":")
        runs.append((name.strip(), tuple(settings.split())))
    ratios = {}
    first_costs = None
    for name, settings in runs:
        rows, total = _train(args.workers, *settings)
        ratios[name] = _split(
            name + (f" ({' '.join(settings)})" if settings else ""), rows, total, args.workers
        )
        costs = [r["mean_cost"] for r in rows]  # as written: every digit
        if first_costs is None:
            first_costs = costs
        else:  # a setting of the service alone (samples_per_job) changes no number
            print(f"every iteration's mean cost that of the door run: {costs == first_costs}")
        print()
    for name, ratio in ratios.items():
        print(f"{name:20s}: training {ratio:.2f}x its rollout time")


if __name__ == "__main__":
    main()
