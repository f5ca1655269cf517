"""Simulators by task name, as the workers run them."""

from __future__ import annotations

from collections.abc import Callable, Mapping

from pigps.interfaces import Simulator
from pigps.tasks.options import (
    BottleOptions,
    DoorOptions,
    PointMassOptions,
    TaskOptions,
    read_options,
)
from pigps.tasks.pointmass import PointMass, PointMassConfig


def _pointmass(options: PointMassOptions) -> Simulator:
    # fixed_instances is the learner's; the worker only needs the simulation options.
    return PointMass(PointMassConfig(step_delay_s=options.step_delay_s))


def _door(options: DoorOptions) -> Simulator:
    from workers.door import DoorTask

    return DoorTask(demo_pauses=options.demo_pauses, relative_points=options.relative_points)


def _bottle(options: BottleOptions) -> Simulator:
    from workers.bottle import BottleTask

    return BottleTask(
        demo_pauses=options.demo_pauses,
        relative_points=options.relative_points,
        finger_gap=options.finger_gap,
        hand_yaw_follow=options.hand_yaw_follow,
    )


SIMULATORS: dict[str, Callable] = {
    "pointmass": _pointmass,
    "door": _door,
    "bottle": _bottle,
}


def make_simulator(task: str, options: Mapping | TaskOptions) -> Simulator:
    """Task `task`'s simulator set up with `options` (validated here too: they may come
    from the wire); ValueError on a task this worker cannot simulate or a bad option."""
    if task not in SIMULATORS:
        raise ValueError(f"this worker cannot simulate task {task!r}; known: {sorted(SIMULATORS)}")
    return SIMULATORS[task](read_options(task, options))
