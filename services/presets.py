"""Per-task defaults of `pigps train TASK`: a config tree under the user's file and overrides."""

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
}


def preset(task: str) -> dict:
    if task not in PRESETS:
        raise ValueError(f"no preset for task {task!r}; known: {sorted(PRESETS)}")
    return PRESETS[task]
