"""The camera a visuomotor policy sees: the over-the-shoulder view, rendered offscreen
(EGL) into a buffer sized to the image, without multisampling, skybox, haze,
reflections, shadows or textures, its primitives coarsely tessellated and its floor a
few quads (one renderer per worker, reused for every frame). Measured by `python -m
benchmarks.bench_vision` (docs/vision.md): the buffer and flags take a 64x80 frame from
16-35 ms to about 2 ms, the coarse primitives and no textures to about 0.6 ms, the
floor's quads to about 0.4 ms.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

if not os.environ.get("MUJOCO_GL"):  # unset or empty (an empty one is inherited here)
    os.environ["MUJOCO_GL"] = "egl"
os.environ.setdefault("LP_NUM_THREADS", "0")  # as workers/__init__.py says why

import mujoco
import numpy as np

COARSE = (8, 4, 1)  # numslices, numstacks, numquads of the primitives' meshes
DEFAULT_SIZE = (64, 80)  # height, width: the paper's aspect, a 5 ms CNN forward on one core
_OFF = (
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_HAZE,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SHADOW,
)


@contextmanager
def _render_settings(
    model: mujoco.MjModel, height: int, width: int, flat_planes: bool, samples: int = 0
) -> Iterator[None]:
    """The offscreen buffer sized to the image, `samples` multisamples a pixel (none by
    default), coarse primitives, while
    inside (a renderer's context is made then); then as they were, for any other renderer
    of the model. With `flat_planes`, finite planes are drawn as 2 x 2 quads instead of
    their grid of `size[2]`-spaced cells (the floor's 32 x 32: a third of a frame's
    rendering)."""
    q = model.vis.quality
    fields = (
        (model.vis.global_, "offheight", height),
        (model.vis.global_, "offwidth", width),
        (q, "offsamples", samples),
        (q, "numslices", COARSE[0]),
        (q, "numstacks", COARSE[1]),
        (q, "numquads", COARSE[2]),
    )
    saved = [getattr(owner, name) for owner, name, _ in fields]
    planes = np.flatnonzero(
        (model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE))
        & (model.geom_size[:, :2] > 0).all(axis=1)
        & flat_planes
    )
    spacing = model.geom_size[planes, 2].copy()
    for owner, name, value in fields:
        setattr(owner, name, value)
    # A spacing of the plane's larger half-size leaves one cell and two (padding) halves.
    model.geom_size[planes, 2] = model.geom_size[planes, :2].max(axis=1)
    try:
        yield
    finally:
        for (owner, name, _), value in zip(fields, saved, strict=True):
            setattr(owner, name, value)
        model.geom_size[planes, 2] = spacing


def _looks(model: mujoco.MjModel) -> np.ndarray:
    """What visual randomisation changes (colours, lights, cameras), as one array."""
    h = model.vis.headlight
    parts = (
        model.geom_rgba, model.mat_rgba, model.light_dir, model.light_pos, model.light_diffuse,
        model.light_ambient, model.light_specular, model.cam_pos, model.cam_quat,
        h.ambient, h.diffuse, h.specular,
    )  # fmt: skip
    return np.concatenate([np.ravel(a) for a in parts])


def _renderer(model: mujoco.MjModel, height: int, width: int, flat_planes: bool, samples: int = 0):
    with _render_settings(model, height, width, flat_planes, samples):
        renderer = mujoco.Renderer(model, height=height, width=width)
    for flag in _OFF:
        renderer.scene.flags[flag] = 0
    return renderer


class Camera:
    """Frames of one named camera of `model` at height x width, uint8 RGB.

    The model's offscreen buffer is resized to the image and its multisampling turned
    off, or set to `samples` a pixel (rendering only: the physics is untouched). `data`
    must have its kinematics computed (`mj_forward`, or any `mj_step`): a freshly posed
    MjData renders garbage.
    flat_planes: draw finite planes as a few quads while the model looks as it did when
    the camera was made (its colours, lights and cameras; so make it outside a
    `workers.visuals.randomised` scene); False: always with the model's grid.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int = DEFAULT_SIZE[0],
        width: int = DEFAULT_SIZE[1],
        name: str = "shoulder",
        flat_planes: bool = True,
        samples: int = 0,
    ):
        if not (16 <= height <= 2048 and 16 <= width <= 2048):
            raise ValueError(f"camera image must be 16-2048 pixels a side, got {height}x{width}")
        if not 0 <= samples <= 16:
            raise ValueError(f"camera multisamples must be 0-16 a pixel, got {samples}")
        self.model = model
        self.height, self.width, self.samples = height, width, samples
        self.camera_id = model.camera(name).id
        self.renderer = _renderer(model, height, width, flat_planes, samples)
        # The plain scene's floor is lit to saturation: its grid changes no pixel there
        # (tests/workers/test_camera.py) but does under other lights and colours, which
        # are drawn with the model's grid, by a second renderer made when first needed.
        self._plain_looks = _looks(model) if flat_planes else None
        self._gridded: mujoco.Renderer | None = None
        self._options = mujoco.MjvOption()
        self._options.flags[mujoco.mjtVisFlag.mjVIS_TEXTURE] = 0

    def frame(self, data: mujoco.MjData) -> np.ndarray:
        """-> [height, width, 3] uint8."""
        return self.frames([data])[0]

    def frames(self, datas: list[mujoco.MjData]) -> np.ndarray:
        """-> [N, height, width, 3] uint8, one frame of each MjData (the scene's flags,
        set once, persist: `update_scene` leaves them and `render` puts them back)."""
        renderer = self.renderer
        if self._plain_looks is not None and not np.array_equal(
            _looks(self.model), self._plain_looks
        ):
            if self._gridded is None:
                self._gridded = _renderer(self.model, self.height, self.width, False, self.samples)
            renderer = self._gridded
        out = np.empty((len(datas), self.height, self.width, 3), np.uint8)
        for data, image in zip(datas, out, strict=True):
            renderer.update_scene(data, camera=self.camera_id, scene_option=self._options)
            renderer.render(out=image)
        return out

    def project(self, data: mujoco.MjData, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points: [P, 3] world -> pixel coordinates [P, 2] (column, row from the top left)
        and whether each is in front of the camera [P]."""
        pos = data.cam_xpos[self.camera_id]
        R = data.cam_xmat[self.camera_id].reshape(3, 3)  # columns: the camera's x, y, z
        local = (np.asarray(points) - pos) @ R
        depth = -local[:, 2]  # a MuJoCo camera looks along its -z
        f = 0.5 * self.height / np.tan(np.deg2rad(self.model.cam_fovy[self.camera_id]) / 2)
        safe = np.where(depth > 1e-9, depth, np.inf)
        col = 0.5 * self.width + f * local[:, 0] / safe
        row = 0.5 * self.height - f * local[:, 1] / safe
        return np.stack([col, row], axis=1), depth > 1e-9

    def in_view(self, data: mujoco.MjData, points: np.ndarray, margin: float = 0.0) -> bool:
        """Whether every point projects inside the image, `margin` pixels from its edges."""
        pixels, front = self.project(data, points)
        inside = (
            (pixels[:, 0] >= margin)
            & (pixels[:, 0] <= self.width - margin)
            & (pixels[:, 1] >= margin)
            & (pixels[:, 1] <= self.height - margin)
        )
        return bool((front & inside).all())

    def close(self) -> None:
        """Free the GL context (from the thread that made it: EGL contexts are per thread)."""
        self.renderer.close()
        if self._gridded is not None:
            self._gridded.close()

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def geom_corners(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> np.ndarray:
    """The world-frame corners of the bounding boxes of every geom of `body` and its
    descendants: [8 G, 3] (what must be in view for the whole object to be)."""
    root = model.body(body).id
    bodies = {b for b in range(model.nbody) if _descends(model, b, root)}
    corners = []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    for g in range(model.ngeom):
        if model.geom_bodyid[g] not in bodies:
            continue
        half = model.geom_aabb[g, 3:]
        centre = model.geom_aabb[g, :3]
        R = data.geom_xmat[g].reshape(3, 3)
        corners.append(data.geom_xpos[g] + (centre + signs * half) @ R.T)
    return np.concatenate(corners)


def _descends(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body != root and body != 0:
        body = model.body_parentid[body]
    return body == root
