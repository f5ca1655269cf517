"""Simulators by task name, as the workers run them."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from pigps.interfaces import Simulator
from pigps.tasks.options import (
    BottleOptions,
    DoorOptions,
    PointMassOptions,
    TaskOptions,
    read_options,
)
from pigps.tasks.pointmass import PointMass, PointMassConfig

__all__ = ["make_simulator", "read_options", "state_only"]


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


def make_simulator(
    task: str, options: Mapping | TaskOptions, vision: Mapping[str, np.ndarray] | None = None
) -> Simulator:
    """Task `task`'s simulator set up with `options` (validated here too: they may come
    from the wire); ValueError on a task this worker cannot simulate or a bad option.

    A camera task (option observation = "vision") observes through the frozen vision
    layers `vision` (the arrays of `services.pretrain`'s vision.safetensors), which it
    then needs; `state_only` of its options gives the same simulator without them.
    """
    if task not in SIMULATORS:
        raise ValueError(f"this worker cannot simulate task {task!r}; known: {sorted(SIMULATORS)}")
    chosen = read_options(task, options)
    sim = SIMULATORS[task](chosen)
    sim.visual_randomisation = getattr(chosen, "visual_randomisation", False)
    if getattr(chosen, "observation", "state") == "vision":
        if vision is None:
            raise ValueError(f"task {task} observes through the camera: it needs vision layers")
        from workers.eyes import Eyes, load_vision

        net, head = load_vision(dict(vision))
        size = (chosen.camera_height, chosen.camera_width)
        sim.use_vision(Eyes(sim, net, *size, head, precision=chosen.vision_precision))
    return sim


def state_only(options: TaskOptions) -> TaskOptions:
    """`options` observing the state: the simulator needs no vision layers (demonstrations,
    pre-training images)."""
    if getattr(options, "observation", "state") == "state":
        return options
    return options.model_copy(update={"observation": "state"})


def physics_of(task: str, options: Mapping | TaskOptions) -> Simulator:
    """The task's simulator as a judge of batches (`implausible`): observing the state,
    without the pauses that emulate a slow system."""
    judge = state_only(read_options(task, options))
    if getattr(judge, "step_delay_s", 0.0):
        judge = judge.model_copy(update={"step_delay_s": 0.0})
    return make_simulator(task, judge)
