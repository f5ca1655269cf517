"""The built-in tasks as the learner sees them: spec, fixed instances, initial controllers.

The arm tasks' initial controllers are demonstrations recorded in the simulator (by
the workers, `pigps demos`), so their definitions leave them out.
"""

from __future__ import annotations

import numpy as np

from pigps.tasks.arm import arm_spec, demo_poses
from pigps.tasks.options import ArmOptions, PointMassOptions
from pigps.tasks.plugin import TaskDefinition
from pigps.tasks.pointmass import PointMass


def pointmass_definition(options: PointMassOptions, initial_variance: float) -> TaskDefinition:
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


def door_definition(options: ArmOptions, initial_variance: float) -> TaskDefinition:
    return _arm("door", options)


def bottle_definition(options: ArmOptions, initial_variance: float) -> TaskDefinition:
    return _arm("bottle", options)


def _arm(name: str, options: ArmOptions) -> TaskDefinition:
    spec = arm_spec(
        name,
        options.relative_points,
        options.observation,
        options.first_image,
        options.camera_input,
    )
    return TaskDefinition(spec, demo_poses(spec, options.demos, options.demo_spread), None)
