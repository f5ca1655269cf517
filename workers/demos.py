"""Scripted demonstrations (the simulator's kinesthetic teaching) as initial controllers.

Saved as plain arrays (safetensors): the learner loads them without a simulator.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from pydantic import BaseModel
from safetensors.numpy import save_file

from pigps.lingauss import LinearGaussianController, controllers_to_arrays
from pigps.tasks.registry import task_definition
from workers.tasks import make_simulator, read_options, state_only

DEMOS_FILE = "demos.safetensors"


def record_demos(
    task: str, options: Mapping | BaseModel, variance: float
) -> tuple[np.ndarray, list[LinearGaussianController], np.ndarray]:
    """The task's demonstrated poses, their controllers, and whether each demo succeeds.

    -> poses [n, 3], controllers, success [n] (a noiseless rollout of each controller).
    """
    from pigps.actors import controller_actor

    definition = task_definition(task, options, variance)
    sim = make_simulator(task, state_only(read_options(task, options)))  # controllers see no O
    poses = definition.fixed_instances
    controllers = [sim.demonstration(p, variance) for p in poses]
    quiet = np.zeros((1, sim.spec.T, sim.spec.dU))
    success = np.array(
        [
            bool(sim.rollout(p, controller_actor(c), quiet).success[0])
            for p, c in zip(poses, controllers, strict=True)
        ]
    )
    return poses, controllers, success


def save_demos(path: Path, poses: np.ndarray, controllers: list[LinearGaussianController]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(controllers_to_arrays(poses, controllers), str(path))


def record_run_demos(config, run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Record the demonstrations of `config`'s task (a `services.config.RunConfig`) into
    RUN_DIR/demos.safetensors -> poses [n, 3], success [n]."""
    poses, controllers, success = record_demos(
        config.task, config.task_options, config.algorithm.initial_variance
    )
    save_demos(run_dir / DEMOS_FILE, poses, controllers)
    return poses, success
