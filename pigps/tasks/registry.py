"""Tasks by name, as the algorithm sees them: spec, fixed instances, initial controllers.

Tasks whose initial controllers come from demonstrations recorded in a simulator (the
MuJoCo arm tasks) leave `initial_controllers` to the workers, which record them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.tasks.arm import arm_spec, demo_poses
from pigps.tasks.options import (
    OPTIONS,
    ArmOptions,
    PointMassOptions,
    TaskOptions,
    read_options,
)
from pigps.tasks.pointmass import PointMass
from pigps.tasks.spec import TaskSpec


@dataclass(frozen=True)
class TaskDefinition:
    spec: TaskSpec
    fixed_instances: np.ndarray  # [I, dP]
    initial_controllers: list[LinearGaussianController] | None


def _pointmass(options: PointMassOptions, initial_variance: float) -> TaskDefinition:
    n = options.fixed_instances
    sim = PointMass()
    space = sim.spec.instances
    if n == 1:
        fixed = space.center[None]
    else:  # evenly spread on a circle inside the goal box
        angles = 2 * np.pi * np.arange(n) / n
        fixed = space.center + 0.5 * 0.5 * (space.high - space.low) * np.stack(
            [np.cos(angles), np.sin(angles)], axis=1
        )
    controllers = [sim.initial_controller(initial_variance) for _ in range(n)]
    return TaskDefinition(sim.spec, fixed, controllers)


def _arm(name: str) -> Callable[[ArmOptions, float], TaskDefinition]:
    def define(options: ArmOptions, initial_variance: float) -> TaskDefinition:
        spec = arm_spec(name, options.relative_points, options.observation)
        # The demonstrations are recorded in the simulator (`pigps demos`), not here.
        return TaskDefinition(spec, demo_poses(spec, options.demos, options.demo_spread), None)

    return define


TASKS: dict[str, Callable] = {
    "pointmass": _pointmass,
    "door": _arm("door"),
    "bottle": _arm("bottle"),
}
assert set(TASKS) == set(OPTIONS)


def task_definition(
    name: str, options: Mapping | TaskOptions, initial_variance: float
) -> TaskDefinition:
    """Task `name` set up with `options` (validated by `read_options`); ValueError on an
    unknown task or a bad option."""
    return TASKS[name](read_options(name, options), initial_variance)
