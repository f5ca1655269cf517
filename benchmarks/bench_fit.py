"""The learner's supervised fit at 1 and 2 torch threads: Adam steps per second.

Run: python -m benchmarks.bench_fit

`GlobalPolicy.fit` with the door and bottle presets' networks and batch sizes on
random data of a run's shapes (the fit's speed depends on the shapes, not the values),
alternating thread counts in one process so that host noise hits both alike. The
learner's thread count is `service.fit_threads` (default 1).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from pigps.policy import GlobalPolicy
from pigps.tasks.registry import task_definition
from services.presets import preset

CASES = {  # name: (preset, hidden, batch size, time input, rows)
    "door preset (2 x 128, batch 64)": ("door", (128, 128), 64, False, 50_000),
    "bottle preset (2 x 256, batch 64)": ("bottle", (256, 256), 64, True, 100_000),
    "bottle, batch 256 (2 x 256)": ("bottle", (256, 256), 256, True, 100_000),
}
DU, T, STEPS, ROUNDS = 8, 200, 400, 3


def observation_size(task: str) -> int:
    """dO of the task under its preset's options (the bottle's relative points: 46)."""
    options = dict(preset(task)["task_options"])
    return task_definition(task, options, 1.0).spec.dO


def steps_per_s(
    task: str, hidden: tuple[int, ...], batch: int, time_input: bool, rows: int
) -> float:
    rng = np.random.default_rng(0)
    dO = observation_size(task)
    policy = GlobalPolicy(dO, DU, hidden, 1.0, 0, T if time_input else None)
    O, Y = rng.normal(size=(rows, dO)), rng.normal(size=(rows, DU))
    precision = np.broadcast_to(np.eye(DU), (rows, DU, DU))
    t = np.tile(np.arange(T), rows // T)
    start = time.perf_counter()
    policy.fit(O, Y, precision, np.ones(rows), t=t, lr=1e-3, steps=STEPS, batch_size=batch, seed=0)
    return STEPS / (time.perf_counter() - start)


def main() -> None:
    for name, case in CASES.items():
        best = {1: 0.0, 2: 0.0}
        for _ in range(ROUNDS):
            for threads in (1, 2):
                torch.set_num_threads(threads)
                best[threads] = max(best[threads], steps_per_s(*case))
        print(
            f"{name:36s}: 1 thread {best[1]:6.0f} steps/s, 2 threads {best[2]:6.0f} "
            f"steps/s, ratio 1/2 {best[1] / best[2]:.2f}"
        )


if __name__ == "__main__":
    main()
