"""Simulators by task name, as the workers run them."""

from __future__ import annotations

from collections.abc import Callable

from pigps.interfaces import Simulator
from pigps.tasks.pointmass import PointMass, PointMassConfig
from pigps.tasks.registry import arm_flags, effective_options, finger_gap, hand_yaw_follow


def _pointmass(options: dict) -> Simulator:
    # fixed_instances is the learner's; the worker only needs the simulation options.
    return PointMass(
        PointMassConfig(step_delay_s=effective_options("pointmass", options)["step_delay_s"])
    )


def _door(options: dict) -> Simulator:
    from workers.door import DoorTask

    return DoorTask(**arm_flags(options))


def _bottle(options: dict) -> Simulator:
    from workers.bottle import BottleTask

    return BottleTask(
        **arm_flags(options),
        finger_gap=finger_gap(options),
        hand_yaw_follow=hand_yaw_follow(options),
    )


SIMULATORS: dict[str, Callable[[dict], Simulator]] = {
    "pointmass": _pointmass,
    "door": _door,
    "bottle": _bottle,
}


def make_simulator(task: str, options: dict) -> Simulator:
    try:
        factory = SIMULATORS[task]
    except KeyError:
        raise ValueError(
            f"this worker cannot simulate task {task!r}; known: {sorted(SIMULATORS)}"
        ) from None
    return factory(options)
