"""Rollout workers: simulation, scripted demonstrations, the rollout loop, the worker process."""

import os

# Offscreen rendering needs a GL backend chosen before mujoco is first imported; EGL
# (software Mesa here) works headless. Nothing renders unless asked to.
os.environ.setdefault("MUJOCO_GL", "egl")
