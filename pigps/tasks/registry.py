"""Tasks by name, as the algorithm sees them: spec, fixed instances, initial controllers.

Tasks whose initial controllers come from demonstrations recorded in a simulator (the
MuJoCo arm tasks) leave `initial_controllers` to the workers, which record them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.tasks.arm import DEMO_SPREAD, FINGER_GAP, FINGER_GAP_RANGE, arm_spec, demo_poses
from pigps.tasks.pointmass import PointMass
from pigps.tasks.spec import TaskSpec


@dataclass(frozen=True)
class TaskDefinition:
    spec: TaskSpec
    fixed_instances: np.ndarray  # [I, dP]
    initial_controllers: list[LinearGaussianController] | None


def _pointmass_options(options: dict) -> dict:
    known = {"fixed_instances", "step_delay_s"}
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"unknown point-mass options {sorted(unknown)}; known: {sorted(known)}")
    return {"fixed_instances": int(options.get("fixed_instances", 1)),
            "step_delay_s": float(options.get("step_delay_s", 0.0))}  # fmt: skip


def _pointmass(options: dict, initial_variance: float) -> TaskDefinition:
    n = _pointmass_options(options)["fixed_instances"]
    if n < 1:
        raise ValueError("fixed_instances must be >= 1")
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


# The arm tasks' switches: demo_pauses, demonstrations that stop at every waypoint
# (workers/arm_env); relative_points, the observation's hand points relative to the target.
ARM_FLAGS = ("demo_pauses", "relative_points")


def arm_flags(options: dict) -> dict[str, bool]:
    """The arm tasks' switches in `options` (absent: False); ValueError if one is no bool."""
    flags = {key: options.get(key, False) for key in ARM_FLAGS}
    wrong = {key: value for key, value in flags.items() if not isinstance(value, bool)}
    if wrong:
        raise ValueError(f"arm task options {wrong} must be true or false")
    return flags


def _number_in(options: dict, key: str, default: float, lo: float, hi: float,
               what: str = "a number") -> float:  # fmt: skip
    """options[key] (absent: default) as a float; ValueError unless a number in [lo, hi]."""
    value = options.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        raise ValueError(f"{key} must be {what} in [{lo}, {hi}], got {value!r}")
    return float(value)


def finger_gap(options: dict) -> float:
    """The bottle's option `finger_gap` (absent: FINGER_GAP); ValueError outside its range."""
    return _number_in(options, "finger_gap", FINGER_GAP, *FINGER_GAP_RANGE, "a number of metres")


def demo_spread(options: dict) -> float:
    """The arm tasks' option `demo_spread` (absent: DEMO_SPREAD): the fraction of each pose
    parameter's range the demonstrated poses span; ValueError outside [0.05, 1]."""
    return _number_in(options, "demo_spread", DEMO_SPREAD, 0.05, 1)


def hand_yaw_follow(options: dict) -> float:
    """The bottle's option `hand_yaw_follow` (absent: 1.0): how far the demonstrated hand
    turns with the bottle's yaw, in [0, 1]; ValueError outside."""
    return _number_in(options, "hand_yaw_follow", 1.0, 0, 1)


def _arm_options(name: str, extra: Mapping[str, Callable[[dict], object]],
                 ) -> Callable[[dict], dict]:  # fmt: skip
    """An arm task's options with their defaults; `extra`: its own options, each with the
    function that reads (and so checks) it from the options."""

    def effective(options: dict) -> dict:
        known = {"demos", "demo_spread", *ARM_FLAGS, *extra}
        unknown = set(options) - known
        if unknown:
            raise ValueError(f"unknown {name} options {sorted(unknown)}; known: {sorted(known)}")
        own = {key: read(options) for key, read in extra.items()}
        return {"demos": int(options.get("demos", 5)), "demo_spread": demo_spread(options),
                **arm_flags(options), **own}  # fmt: skip

    return effective


def _arm(
    name: str, read_options: Callable[[dict], dict]
) -> Callable[[dict, float], TaskDefinition]:
    def define(options: dict, initial_variance: float) -> TaskDefinition:
        effective = read_options(options)
        spec = arm_spec(name, effective["relative_points"])
        # The demonstrations are recorded in the simulator (`pigps demos`), not here.
        poses = demo_poses(spec, effective["demos"], effective["demo_spread"])
        return TaskDefinition(spec, poses, None)

    return define


BOTTLE_OPTIONS = {"finger_gap": finger_gap, "hand_yaw_follow": hand_yaw_follow}
OPTIONS: dict[str, Callable[[dict], dict]] = {
    "pointmass": _pointmass_options,
    "door": _arm_options("door", {}),
    "bottle": _arm_options("bottle", BOTTLE_OPTIONS),
}
TASKS: dict[str, Callable[[dict, float], TaskDefinition]] = {
    "pointmass": _pointmass,
    "door": _arm("door", OPTIONS["door"]),
    "bottle": _arm("bottle", OPTIONS["bottle"]),
}


def effective_options(name: str, options: dict) -> dict:
    """Task `name`'s options with every one left out at its default: two option sets that
    set up the same task compare equal. ValueError on an unknown task or a bad option."""
    if name not in OPTIONS:
        raise ValueError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    return OPTIONS[name](options)


def task_definition(name: str, options: dict, initial_variance: float) -> TaskDefinition:
    try:
        factory = TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {sorted(TASKS)}") from None
    return factory(options, initial_variance)
