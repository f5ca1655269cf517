"""The built-in tasks' plugins (entry points `pigps.tasks` in pyproject.toml), and
simulators by task name as the workers run them."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from pydantic import BaseModel

from pigps.interfaces import Simulator
from pigps.tasks.builtin import bottle_definition, door_definition, pointmass_definition
from pigps.tasks.options import BottleOptions, DoorOptions, PointMassOptions
from pigps.tasks.plugin import TaskPlugin
from pigps.tasks.pointmass import PointMass, PointMassConfig
from pigps.tasks.presets import PRESETS
from pigps.tasks.registry import read_options, task_plugin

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
        camera_view=options.camera_view,
        final_l1_weight=options.final_l1_weight,
        reach_weight=options.reach_weight,
        label=options.bottle_label,
        two_tone=options.bottle_two_tone,
    )


POINTMASS = TaskPlugin(
    name="pointmass",
    summary="The paper's 2-D point mass: reach a random goal and stop there (T 100).",
    options=PointMassOptions,
    define=pointmass_definition,
    simulator=_pointmass,
    preset=PRESETS["pointmass"],
    success="ends within 10 cm of the goal",
)
DOOR = TaskPlugin(
    name="door",
    summary="7-DoF arm opens a door by its handle, door pose randomised (T 100, 20 Hz).",
    options=DoorOptions,
    define=door_definition,
    simulator=_door,
    preset=PRESETS["door"],
    success="the door open past 0.3 rad (17 degrees) at the end",
)
BOTTLE = TaskPlugin(
    name="bottle",
    summary="7-DoF arm picks a bottle up and places it on the target (T 200, 20 Hz).",
    options=BottleOptions,
    define=bottle_definition,
    simulator=_bottle,
    preset=PRESETS["bottle"],
    success="the bottle upright (tilt < 15 degrees) within 4 cm of the goal, released",
)


def make_simulator(
    task: str, options: Mapping | BaseModel, vision: Mapping[str, np.ndarray] | None = None
) -> Simulator:
    """Task `task`'s simulator set up with `options` (validated here too: they may come
    from the wire); ValueError on a task this worker cannot simulate or a bad option.

    A camera task (option observation = "vision") observes through the frozen vision
    layers `vision` (the arrays of `services.pretrain`'s vision.safetensors), which it
    then needs; `state_only` of its options gives the same simulator without them.
    """
    plugin = task_plugin(task)  # ValueError naming the installed tasks
    chosen = read_options(task, options)
    sim = plugin.simulator(chosen)
    sim.visual_randomisation = getattr(chosen, "visual_randomisation", False)
    if getattr(chosen, "observation", "state") == "vision":
        if vision is None:
            raise ValueError(f"task {task} observes through the camera: it needs vision layers")
        from workers.eyes import Eyes, load_vision

        net, head = load_vision(dict(vision))
        size = (chosen.camera_height, chosen.camera_width)
        eyes = Eyes(
            sim,
            net,
            *size,
            head,
            chosen.vision_precision,
            chosen.first_image,
            chosen.camera_input,
            chosen.camera_steps,
            chosen.camera_samples,
        )
        sim.use_vision(eyes)
    return sim


def close_simulator(sim: Simulator) -> None:
    """Free the GL context of a simulator that sees through a camera (its `eyes`).

    Call it from the thread that made the simulator: an EGL context is current in the
    thread that last rendered with it, and a finaliser run by whatever thread the garbage
    collector happens to be on fails there with EGL_BAD_ACCESS."""
    eyes = getattr(sim, "eyes", None)
    if eyes is not None:
        eyes.close()


def state_only(options: BaseModel) -> BaseModel:
    """`options` observing the state: the simulator needs no vision layers (demonstrations,
    pre-training images)."""
    if getattr(options, "observation", "state") == "state":
        return options
    return options.model_copy(update={"observation": "state"})


def physics_of(task: str, options: Mapping | BaseModel) -> Simulator:
    """The task's simulator as a judge of batches (`implausible`): observing the state,
    without the pauses that emulate a slow system."""
    judge = state_only(read_options(task, options))
    if getattr(judge, "step_delay_s", 0.0):
        judge = judge.model_copy(update={"step_delay_s": 0.0})
    return make_simulator(task, judge)
