"""The built-in tasks' presets: the config tree `pigps train TASK` starts from, under the
user's file and overrides (each task plugin carries its own; workers/tasks.py). A
preset's `camera_runs` tree is what changes for camera runs (task_options.observation =
"vision"; services.config.load_config)."""

from __future__ import annotations

PRESETS: dict[str, dict] = {
    # Global policy sampling from the first iteration: the point mass has no demonstrations.
    "pointmass": {
        "task": "pointmass",
        "task_options": {"fixed_instances": 4},
        "algorithm": {
            "n_samples": 20,
            "init_iterations": 0,
            "iterations": 20,
            "after_init": "global",
            "instances_per_iteration": 4,
            "epsilon": 2.0,
            "policy": {"steps": 200, "lr_global": 3e-3},
        },
    },
    # Paper V-C: 2 iterations of local sampling on the 5 demonstrated poses, then global
    # policy sampling on 5 new random poses x 10 samples per iteration, lower learning rate.
    "door": {
        "task": "door",
        "task_options": {
            "demos": 5,
            # Camera runs observe the door's pose as the pre-trained pose head reads it
            # from the first image, not the 128 feature-point coordinates: on validation
            # poses 98%, 97%, 95% against 74%, 77%, 87% of 100 (seeds 0-2; docs/vision.md).
            "camera_input": "pose",
        },
        "algorithm": {
            "n_samples": 10,
            "init_iterations": 2,
            "iterations": 7,
            "after_init": "global",
            "instances_per_iteration": 5,
            "epsilon": 1.0,
            "initial_variance": 3.0,
            # Smoothed noise moves the hand coherently (white torque noise at 20 Hz mostly
            # cancels out); damped covariances keep all 8 torque directions explored.
            # docs/door.md (variants) measures the run without both.
            "noise_smoothing": 2.0,
            "covariance_damping": 2.0,
            # Paper IV-C: the local steps' cost includes a KL penalty against the global
            # policy, so the local controllers stay imitable.
            "kl_penalty": 0.1,
            # Fit on the last 4 iterations' optimised controls too: with only 5 new poses
            # per iteration, each fit alone forgets the poses before.
            "replay_iterations": 4,
            # 125 steps of 512 rows, not 2,000 of 64: fits of 3 s a run against 17 s and
            # validation success no lower (docs/variants_door_fit.md,
            # docs/variants_door_steps.md, 3 seeds each).
            "policy": {
                "hidden": [128, 128],
                "lr_init": 5e-3,
                "lr_global": 1e-3,
                "steps": 125,
                "batch_size": 512,
            },
        },
        # Camera runs fit 250 steps: with 125 their policies placed 93.0% of the
        # validation poses against 98.3% (3 seeds, docs/variants_door_vision_steps.md).
        # They pre-train in bfloat16 where the CPU has it: 153-162 s against 186-207 s,
        # the same pose errors, validation 97.7% against 95.3% (3 seeds,
        # docs/variants_door_vision_ptbf16.md); elsewhere (auto) in float32 as before.
        "camera_runs": {"algorithm": {"policy": {"steps": 250}}, "vision": {"dtype": "auto"}},
    },
    "bottle": {
        "task": "bottle",
        # The demonstrated hand keeps one orientation at every bottle yaw (the closing
        # fingers turn the bottle into line), as the paper's learned policy grasped, and
        # the network sees the hand's points relative to the grasp (GPS's end-effector
        # points): 37% -> 53% on the 30 test poses (2 seeds) became 58% -> 77% (3 seeds, an
        # earlier session's builds; docs/bottle.md, reports of variants: "turning" and
        # "eps1").
        # The demonstrations span 75% of each pose parameter's range, not 60%: every run
        # failed the poses nearest the robot, beyond the demonstrations (docs/bottle.md);
        # on validation poses 85.5% against 78.5% of 100 (seeds 0-1, docs/variants_bottle.md).
        "task_options": {
            "demos": 5,
            "demo_spread": 0.75,
            "hand_yaw_follow": 0.0,
            "relative_points": True,
            # Camera runs see only the current image's feature points, not the first
            # image's too: on validation poses 66% against 47% of 100 (seed 0; test and
            # other poses in docs/vision.md). A guess at why: at initialisation the first
            # image's 64 numbers take five values, one per demonstrated pose, to key on.
            "first_image": False,
        },
        "algorithm": {
            "n_samples": 10,
            "init_iterations": 2,
            "iterations": 22,
            "after_init": "global",
            "instances_per_iteration": 5,
            # Epsilon 0.5 was adopted for beating 1 on the test poses; on validation poses
            # 1 is as good (87.5% against 85.5% of 100, seeds 0-1, +2.0 +- 3.4 points;
            # docs/variants_bottle.md), so the convention keeps the default.
            "epsilon": 1.0,
            "initial_variance": 1.0,
            "noise_smoothing": 2.0,
            "covariance_damping": 2.0,
            "continuation_iterations": 15,
            # The sampled area starts at the demonstrated span (75% of the range) and
            # grows to the full range, as in the paper: started at 30% about the centre,
            # inside the demonstrations, the poses beyond them came only in the last few
            # iterations. On validation poses 85.5% against 83.5% of 100 (seeds 0-1,
            # docs/variants_bottle.md).
            "continuation_start": 0.75,
            "replay_iterations": 4,
            # 200 steps with grasp and release: the network needs more capacity and a
            # longer fit than the door's to imitate the local controllers at all, and the
            # phase of the episode: at the grasp the hand rests while the fingers close
            # and the lift's target moves on, so a time-invariant policy held the closed
            # gripper there for good (2 of 5 demonstrated poses placed after initialisation,
            # 3 and 5 of 5 with it, seeds 0 and 1, before the grasp fix: README).
            # 750 steps of 512 rows, not 6,000 of 64: the same rows seen, runs half as
            # long, validation success 81.7% against 77.7% (3 seeds,
            # docs/variants_bottle_fit.md). Commands of reports from before pin the old fits
            # with `--set algorithm.policy.steps=6000 --set algorithm.policy.batch_size=64`.
            "policy": {
                "hidden": [256, 256],
                "lr_init": 5e-3,
                "lr_global": 1e-4,
                "steps": 750,
                "batch_size": 512,
                "time_input": True,
                # Fits in bfloat16 where the CPU has it: 43 s of fits a run against 75, and
                # validation success 87.3% against 81.0% (3 seeds; docs/variants_bottle_bf16.md).
                # On a CPU without it (auto) the fits stay float32, the preset before.
                "fit_dtype": "auto",
            },
        },
        # Camera runs hide the current image's feature points from 3 in 10 of each
        # minibatch's rows: their policies waited with the bottle grasped for an image of
        # it lifted. On validation poses 76.3% against 69.3% (seeds 0-3, each +6 to +8
        # points, the same vision layers; docs/vision.md, "Hiding the image: feature dropout").
        # Their fits are bfloat16 where the CPU has it too, as above: validation 79.7% against
        # 76.7%, fits 56 s a run against 84 (3 seeds; docs/variants_bottle_vision_bf16.md).
        # They pre-train in bfloat16 where the CPU has it, as the door's do: 1.3-1.8x faster,
        # validation 76.7% against 79.7% (-3.0, within one s.e. of 3.4; the same page). Two
        # more seeds each way kept it: float32 pre-training at this rate failed on both.
        "camera_runs": {
            "algorithm": {"policy": {"feature_dropout": 0.3}},
            "vision": {"dtype": "auto"},
        },
    },
}
