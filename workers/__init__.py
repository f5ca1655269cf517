"""Rollout workers: simulation, scripted demonstrations, the rollout loop, the worker process."""

import os

# Offscreen rendering needs a GL backend chosen before mujoco is first imported; EGL
# (software Mesa here) works headless. Nothing renders unless asked to.
if not os.environ.get("MUJOCO_GL"):  # unset or empty (an empty one is inherited here)
    os.environ["MUJOCO_GL"] = "egl"
