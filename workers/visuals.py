"""Visual randomisation of an arm task's scene for the camera (task option
`visual_randomisation`, off by default): the object's and the table's colours, the
light's direction and a jitter of the camera's position, drawn per job (or per
pre-training image) and put back afterwards. Rendering only: the physics is untouched.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager

import mujoco
import numpy as np

CAMERA_JITTER = 0.015  # m, standard deviation per axis, clipped at 2 cm
OBJECT_BODIES = ("door_frame", "bottle", "table")  # whichever the scene has


def _geoms(model: mujoco.MjModel) -> np.ndarray:
    roots = [model.body(b).id for b in OBJECT_BODIES if _has_body(model, b)]
    ids = []
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        while body not in roots and body != 0:
            body = model.body_parentid[body]
        if body in roots:
            ids.append(g)
    return np.array(ids, dtype=int)


def _has_body(model: mujoco.MjModel, name: str) -> bool:
    try:
        model.body(name)
    except KeyError:
        return False
    return True


def job_seed(params: np.ndarray, noise: np.ndarray) -> int:
    """A seed fixed by what fixes a job's rollouts (its pose and its explicit noise)."""
    digest = hashlib.sha256(np.ascontiguousarray(params).tobytes() + noise.tobytes()).digest()
    return int.from_bytes(digest[:8], "little")


@contextmanager
def randomised(model: mujoco.MjModel, rng: np.random.Generator) -> Iterator[None]:
    """The scene with new colours, light and camera position while inside."""
    geoms = _geoms(model)
    cam = model.camera("shoulder").id
    saved = model.geom_rgba[geoms].copy(), model.light_dir.copy(), model.cam_pos[cam].copy()
    try:
        model.geom_rgba[geoms, :3] = rng.uniform(0.05, 0.95, size=(len(geoms), 3))
        direction = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
        model.light_dir[:] = direction / np.linalg.norm(direction)
        jitter = np.clip(rng.normal(0.0, CAMERA_JITTER, 3), -0.02, 0.02)
        model.cam_pos[cam] = saved[2] + jitter
        yield
    finally:
        model.geom_rgba[geoms], model.light_dir[:], model.cam_pos[cam] = saved
