"""Each task's options as a typed model: validated once, where a config is read.

`RunConfig.task_options` is one of these (chosen by `task`); the learner sends its
fields in `RunInfo`, and a worker validates them again with the same model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pigps.tasks.arm import DEMO_SPREAD, FINGER_GAP, FINGER_GAP_RANGE


class _Options(BaseModel):
    # strict: `--set task_options.relative_points=no` arrives as the string "no", and a
    # bool must not pass for a number.
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class PointMassOptions(_Options):
    fixed_instances: int = Field(
        1, ge=1, description="Fixed instances (goals) of local sampling, spread on a circle."
    )
    step_delay_s: float = Field(
        0.0, ge=0, description="Sleep per simulated step: a slow simulator for service tests."
    )


class ArmOptions(_Options):
    demos: int = Field(5, ge=1, le=9, description="How many demonstrated poses.")
    demo_spread: float = Field(
        DEMO_SPREAD,
        ge=0.05,
        le=1,
        description=(
            "The fraction of each pose parameter's range the demonstrated poses span "
            "about its centre."
        ),
    )
    demo_pauses: bool = Field(False, description="Demonstrations that stop at every waypoint.")
    relative_points: bool = Field(
        False,
        description=(
            "The observation also holds the hand's three points relative to where the "
            "demonstration takes hold of the object (46 numbers instead of 37)."
        ),
    )

    observation: Literal["state", "vision"] = Field(
        "state",
        description=(
            "What the global policy sees besides the robot's state: the object's true pose "
            "(state), or the feature points of the camera image, now and at the episode's "
            "first step, from the frozen pre-trained vision layers (vision: `pigps pretrain`)."
        ),
    )
    visual_randomisation: bool = Field(
        False,
        description=(
            "Camera runs: the object's and the table's colours, the light's direction and "
            "a 1-2 cm jitter of the camera drawn anew for every job and pre-training image."
        ),
    )
    camera_height: int = Field(64, ge=16, le=2048, description="Camera image height, pixels.")
    camera_width: int = Field(80, ge=16, le=2048, description="Camera image width, pixels.")
    vision_precision: Literal["float32", "bfloat16", "auto"] = Field(
        "float32",
        description=(
            "Number format of the frozen vision layers in the workers (auto: bfloat16 "
            "where the processor computes it natively). bfloat16 took a door job's vision "
            "layers from 0.71 to 0.53 s on one AMX core, feature points within 0.1 pixel "
            "of float32's (benchmarks.bench_vision); pre-training measures float32's."
        ),
    )


class DoorOptions(ArmOptions):
    pass


class BottleOptions(ArmOptions):
    finger_gap: float = Field(
        FINGER_GAP,
        ge=FINGER_GAP_RANGE[0],
        le=FINGER_GAP_RANGE[1],
        description=(
            "The open gripper's distance between its fingers, metres: how far off the hand "
            "may come down and still straddle the bottle."
        ),
    )
    hand_yaw_follow: float = Field(
        1.0, ge=0, le=1, description="How far the demonstrated hand turns with the bottle's yaw."
    )


TaskOptions = PointMassOptions | DoorOptions | BottleOptions
OPTIONS: dict[str, type[TaskOptions]] = {
    "pointmass": PointMassOptions,
    "door": DoorOptions,
    "bottle": BottleOptions,
}


def read_options(task: str, options: Mapping | TaskOptions) -> TaskOptions:
    """Task `task`'s options, validated, every one left out at its default: two option
    sets that set up the same task compare equal. ValueError naming the task and the
    option on an unknown task, an unknown option or a bad value."""
    if task not in OPTIONS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(OPTIONS)}")
    model = OPTIONS[task]
    if isinstance(options, model):
        return options
    if isinstance(options, BaseModel):
        options = options.model_dump()
    known = set(model.model_fields)
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"unknown {task} options {sorted(unknown)}; known: {sorted(known)}")
    try:
        return model.model_validate(dict(options))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}, got {e['input']!r}"
            for e in exc.errors()
        )
        raise ValueError(f"{task} options: {problems}") from None
