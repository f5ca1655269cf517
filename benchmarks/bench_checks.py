"""What the learner's checks of a batch cost, against rolling the batch out.

Run: python -m benchmarks.bench_checks

For each task, one job's batch (10 samples of the demonstration under noise; the point
mass: a PD controller under noise), rolled out once, then judged by the learner's
`implausible` (the point mass: a full replay of states, observations, costs and
successes from the actions; the arm: bounds and the costs' lower bound) and compared
bit for bit as an audit does. Times are medians of repeats, in the same run.
"""

from __future__ import annotations

import numpy as np

import workers  # noqa: F401 - picks the GL backend before mujoco loads
from benchmarks.timing import median_seconds
from pigps.actors import controller_actor
from services.audit import same_batch
from workers.tasks import make_simulator, physics_of


def _pd(goal: np.ndarray):
    def actor(t, x, o, e):
        return 2.0 * (goal - x[:, :2]) - x[:, 2:] + e

    return actor


def measure(task: str, rng: np.random.Generator) -> str:
    sim, judge = make_simulator(task, {}), physics_of(task, {})
    noise = rng.standard_normal((10, sim.spec.T, sim.spec.dU))
    if task == "pointmass":
        params = np.array([1.0, 0.2])
        actor = _pd(params)
    else:
        params = sim.nominal
        actor = controller_actor(sim.demonstration(params, variance=1.0))
    rollout_s = median_seconds(lambda: sim.rollout(params, actor, noise), 3)
    b = sim.rollout(params, actor, noise)
    check_s = median_seconds(
        lambda: judge.implausible(params, b.X, b.U, b.costs, b.success, b.O), 20
    )
    arrays = b.to_arrays()
    copy = {k: v.copy() for k, v in arrays.items()}
    compare_s = median_seconds(lambda: same_batch(arrays, copy), 20)
    return (
        f"{task:9s}: rollout {1e3 * rollout_s:8.1f} ms, plausibility check "
        f"{1e3 * check_s:6.2f} ms ({check_s / rollout_s:.1%}), bit-for-bit compare "
        f"{1e3 * compare_s:5.2f} ms"
    )


def main() -> None:
    rng = np.random.default_rng(0)
    for task in ("pointmass", "door", "bottle"):
        print(measure(task, rng))


if __name__ == "__main__":
    main()
