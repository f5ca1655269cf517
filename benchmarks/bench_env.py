"""Env layer overhead: control steps/s of the door and bottle rollouts vs raw mj_step.

Run: python -m benchmarks.bench_env [--samples 10 --repeats 3]

Both sides step the same model 25 x 2 ms per control step on one core, through the
same contacts: the env side is `ArmTask.rollout` with the demonstration controller
and noise (state, observation, action, clipping, latch, cost, success); the raw side
replays the torques it applied with bare `mj_step(model, data, nstep=25)` calls (and
the door's latch logic, which is part of the simulation): the same trajectory exactly.
Ratio = env / raw (target >= 0.9: the env layer costs at most 10%).
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from pigps.actors import controller_actor
from workers.bottle import BottleTask
from workers.door import DoorTask
from workers.mjcf import SUBSTEPS


def raw_steps_per_s(task, U: np.ndarray) -> float:
    """Replay the env rollout's torques U: [N, T, dU] with bare mj_step calls."""
    samples = U.shape[0]
    datas = [task.new_data(task.nominal) for _ in range(samples)]
    U = np.clip(U, task.ctrl_lo, task.ctrl_hi)
    start = time.perf_counter()
    for t in range(task.T):
        for i, d in enumerate(datas):
            d.ctrl[:] = U[i, t]
            mujoco.mj_step(task.model, d, nstep=SUBSTEPS)
            task.after_step(d)  # the latch is part of the simulation, not of the env layer
    return samples * task.T / (time.perf_counter() - start)


def env_steps_per_s(task, samples: int) -> tuple[float, np.ndarray]:
    controller = task.demonstration(task.nominal, 1.0)
    noise = np.random.default_rng(0).standard_normal((samples, task.T, 8))
    start = time.perf_counter()
    batch = task.rollout(task.nominal, controller_actor(controller), noise)
    return samples * task.T / (time.perf_counter() - start), batch.U


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    for task in (DoorTask(), BottleTask()):
        task.apply_instance(task.nominal)
        env_runs = [env_steps_per_s(task, args.samples) for _ in range(args.repeats)]
        env = max(r[0] for r in env_runs)
        raw = max(raw_steps_per_s(task, env_runs[0][1]) for _ in range(args.repeats))
        print(
            f"{task.name:6s}: raw mj_step {raw:7.0f} control steps/s, env {env:7.0f} "
            f"control steps/s, ratio {env / raw:.3f}"
        )


if __name__ == "__main__":
    main()
