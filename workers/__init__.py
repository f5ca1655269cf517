"""Rollout workers: simulation, scripted demonstrations, the rollout loop, the worker process."""

import os

# Offscreen rendering needs a GL backend chosen before mujoco is first imported; EGL
# (software Mesa here) works headless. Nothing renders unless asked to.
if not os.environ.get("MUJOCO_GL"):  # unset or empty (an empty one is inherited here)
    os.environ["MUJOCO_GL"] = "egl"
# Software GL (Mesa llvmpipe) rasterizes in the calling thread: one worker per core, so
# its own raster threads only wait on the others (a door job's rendering 0.74 -> 0.40 s,
# the same pixels; docs/vision.md#cost). A GPU's EGL driver ignores it.
os.environ.setdefault("LP_NUM_THREADS", "0")
