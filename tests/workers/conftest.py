import numpy as np

from pigps.actors import controller_actor


def demo_success_rate(task, seed: int, n: int = 20) -> float:
    """Noiseless scripted demonstrations on n random poses and the range's two corners."""
    space = task.instances
    poses = np.vstack([space.sample(np.random.default_rng(seed), n), space.low, space.high])
    quiet = np.zeros((1, task.spec.T, task.spec.dU))
    return float(
        np.mean(
            [
                task.rollout(p, controller_actor(task.demonstration(p, 1e-6)), quiet).success[0]
                for p in poses
            ]
        )
    )
