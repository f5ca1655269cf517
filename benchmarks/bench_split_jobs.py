"""Split jobs: more workers than instances share an iteration (`service.samples_per_job`).

Run: python -m benchmarks.bench_split_jobs [--workers 5,10,25,50] [--instances 5]
     [--job-s 1.0] [--out runs/split-jobs]

Global-sampling iterations of the door's shape (5 instances x 10 samples) served by
fleets of real `Worker`s over Zenoh on loopback, their simulator the sleeper plugin of
`bench_many_workers` (a job of 10 samples sleeps `job-s`, a piece in proportion), so
the two cores carry the service and not MuJoCo. Each fleet runs `iterations` twice,
one run after the other: one job per instance (`service.samples_per_job=null`) and the
instances' samples split into jobs of ceil(10 x instances / workers) samples (what the
default, `auto`, chooses where workers / instances is a whole number). Printed: the median
iteration's wall-clock (from its policy's publication to the end of its one-step fit)
over all but the first iteration (the fleet's start), and the ideal: the most jobs a
worker must run, times a job's sleep.
The real door's rollouts cost more per sample in smaller jobs (its lockstep rollouts
share one policy forward a step): `bench_door_run --compare` measures that.
Writes OUT/split_jobs.json.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.bench_many_workers import install_sleeper, measure

SAMPLES = 10  # bench_many_workers' jobs have 10 samples an instance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="5,10,25,50")
    parser.add_argument("--instances", type=int, default=5)
    parser.add_argument("--job-s", type=float, default=1.0)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("runs/split-jobs"))
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)  # as `pigps learner` runs
    args.out.mkdir(parents=True, exist_ok=True)
    site = install_sleeper(Path(tempfile.mkdtemp()))
    sys.path.insert(0, str(site))
    rows = []
    for n in (int(x) for x in args.workers.split(",")):
        per_job = math.ceil(SAMPLES * args.instances / n)
        for variant, extra in (
            ("whole", ["service.samples_per_job=null"]),
            (f"split {per_job}", [f"service.samples_per_job={per_job}"]),
        ):
            r = measure(n, args.instances, args.job_s, site, extra, args.iterations)
            pieces = math.ceil(SAMPLES / per_job) if variant != "whole" else 1
            rounds = math.ceil(args.instances * pieces / n)  # jobs a worker runs, at most
            ideal = rounds * args.job_s / pieces
            median = float(np.median(r["iteration_wall_s"][1:]))
            rows.append(
                {"variant": variant, "per_job": per_job, "ideal_s": ideal, "median_s": median, **r}
            )
            print(
                f"{n:3d} workers, {variant:>8}: iteration {median:5.2f} s (ideal {ideal:.2f} s), "
                f"lease p99 {r['lease_p99_ms']:.1f} ms",
                flush=True,
            )
    (args.out / "split_jobs.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
