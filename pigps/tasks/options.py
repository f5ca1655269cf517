"""Each task's options as a typed model: validated once, where a config is read.

`RunConfig.task_options` is the task plugin's model (`pigps.tasks.registry.read_options`);
the learner sends its fields in `RunInfo`, and a worker validates them again with it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pigps.tasks.arm import DEMO_SPREAD, FINGER_GAP, FINGER_GAP_RANGE
from pigps.tasks.plugin import TaskOptionsModel


class PointMassOptions(TaskOptionsModel):
    fixed_instances: int = Field(
        1, ge=1, description="Fixed instances (goals) of local sampling, spread on a circle."
    )
    step_delay_s: float = Field(
        0.0, ge=0, description="Sleep per simulated step: a slow simulator for service tests."
    )


class ArmOptions(TaskOptionsModel):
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
    first_image: bool = Field(
        True,
        description=(
            "Camera runs: the observation also holds the feature points of the episode's "
            "first image (the paper's, for when the arm hides the object later); off, "
            "only the current image's (64 numbers fewer)."
        ),
    )
    camera_input: Literal["features", "features+pose", "pose"] = Field(
        "features",
        description=(
            "Camera runs: what the policy gets of the image: the feature points (the "
            "paper's), those and the object's pose (x, y, yaw) that the pre-trained pose "
            "head reads from the episode's first image, or that pose alone, where the "
            "state-based observation has the true pose (the pose head then a frozen layer "
            "of the policy; `first_image` does not apply)."
        ),
    )
    camera_steps: int | None = Field(
        None,
        ge=1,
        description=(
            "Camera runs with feature points: the camera looks at the first camera_steps "
            "steps of an episode only, and the policy sees that last image's feature points "
            "from then on (None: a new image every step). Once the hand holds the object, "
            "the current image shows the effect of the policy's own actions (the bottle "
            "still on the table), which a fitted policy can key on in place of the time "
            "and so hold still for good; the first steps' images guide the reach."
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
    camera_samples: int = Field(
        0,
        ge=0,
        le=16,
        description=(
            "Multisamples per pixel of the camera's offscreen buffer (0: none). With 4 a "
            "pixel at an object's edge is shaded by how much of it the object covers, "
            "not all or nothing (the software renderer here draws at most 4)."
        ),
    )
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
    final_l1_weight: float = Field(
        0.0,
        ge=0,
        le=1e3,
        description=(
            "Weight of a sharp term added to the final cost, w * sum_p sqrt(1e-4 + d_p^2) "
            "over the bottle's three axis points' distances d_p to the goal (metres; the "
            "l1/l2 ramp of the GPS code): it separates a placement from a near miss that "
            "the quadratic term (100 x sum d_p^2) hardly tells apart. 0: the quadratic alone."
        ),
    )
    reach_weight: float = Field(
        0.0,
        ge=0,
        le=1e5,
        description=(
            "Not the paper's cost: weight of the hand's sideways miss of the bottle while "
            "the fingers close, w * mean over steps 45-55 of |ee_xy - bottle_xy|^2 "
            "(metres), added to the cost of those steps. Where no sample lifts the bottle "
            "its final cost hardly tells them apart; this says which came nearer a grasp. "
            "0: the paper's cost."
        ),
    )
    camera_view: Literal["shoulder", "table"] = Field(
        "shoulder",
        description=(
            "Camera runs: the door's over-the-shoulder view, or the same camera aimed at "
            "the bottle's table and zoomed to 30 degrees (the bottle 2.5x the pixels; "
            "docs/vision.md measures both)."
        ),
    )
    bottle_label: bool = Field(
        False,
        description=(
            "Camera runs: the bottle's two narrow ends coloured yellow (visual only: no "
            "mass, no contact), for its turn to show in the image; at 64x80 the pose head "
            "sees the yaw no better with it (docs/vision.md)."
        ),
    )
    bottle_two_tone: bool = Field(
        False,
        description=(
            "Camera runs: the bottle's +x half coloured yellow (visual only: no mass, no "
            "contact), a marking that, unlike bottle_label's, is not the same under a half "
            "turn; at 64x80 and 128x160 the pose head sees the yaw no better with it "
            "(docs/vision.md)."
        ),
    )


# The built-in tasks' options (a plugin's are its own `TaskOptionsModel`).
TaskOptions = PointMassOptions | DoorOptions | BottleOptions
