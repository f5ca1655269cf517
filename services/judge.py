"""Whether a worker's batch may be a rollout of its job: the wire's shapes, magnitudes
no simulation reaches, the task's physics and, for end-to-end camera jobs, the images.

The learner asks `BatchJudge.judge` for every batch it may take (`Learner._accept`);
what a batch claims is checked here, who may send it is the learner's business.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from pigps.tasks.spec import TaskSpec
from pigps.vision import FeatureNet, features
from proto.messages import RolloutJob, TrajectoryBatch, batch_arrays

# Magnitudes no simulated state, action, observation or cost reaches: finite values past
# them are refused (1e200 actions once passed every check and killed the fit).
PLAUSIBLE = {"X": 1e9, "U": 1e9, "O": 1e9, "costs": 1e12}

# End-to-end batches: images whose feature points the learner recomputes, and how far
# (image coordinates in [-1, 1]) a worker's may be: bfloat16 layers are within 0.1 pixel.
SPOT_CHECKED_IMAGES = 4
FEATURE_TOLERANCE = 0.01


def camera_size(task_options) -> tuple[int, int] | None:
    """A task's camera image (height, width), None if it has no camera."""
    height = getattr(task_options, "camera_height", None)
    return None if height is None else (height, task_options.camera_width)


def implausible(arrays: dict[str, np.ndarray]) -> list[str]:
    """The names of the batch arrays with a value beyond PLAUSIBLE."""
    return [k for k, bound in PLAUSIBLE.items() if np.abs(arrays[k]).max() > bound]


class BatchJudge:
    """Judges batches against their jobs. `physics` is the task's plausibility check
    (`workers.tasks.physics_of`: `implausible(params, X, U, costs, success, O)` -> what is
    impossible); `image_size` is the camera's (height, width), None for a task without
    one; `layers_of(policy_version)` gives an end-to-end policy's vision layers.
    Decoding and the value checks run side by side; the physics and the vision run one
    batch at a time (a gym task's physics is a simulator, the vision a net)."""

    def __init__(
        self,
        spec: TaskSpec,
        image_size: tuple[int, int] | None,
        physics,
        layers_of: Callable[[int], FeatureNet | None],
    ):
        self.spec, self.image_size = spec, image_size
        self.physics = physics
        self.layers_of = layers_of
        self._lock = threading.Lock()
        self._spot_rows = np.random.default_rng()  # unseeded: no worker may predict them

    def judge(self, msg: TrajectoryBatch, job: RolloutJob) -> tuple[dict | None, str]:
        """-> (the batch's arrays, "") if they may be a rollout of `job`; else why not,
        with the arrays if they broke no rule of the wire (only of physics) or None."""
        spec = self.spec
        try:
            arrays = batch_arrays(msg, job.n_samples, spec.T, spec.dX, spec.dU, spec.dO)
            if job.frames:
                if msg.frames is None:
                    raise ValueError("the job asked for the camera images")
                assert self.image_size is not None, "only a camera task's jobs ask for them"
                shape = (job.n_samples, spec.T, *self.image_size, 3)
                arrays["frames"] = msg.frames.numpy(shape, "uint8")
            elif msg.frames is not None:
                raise ValueError("images the job did not ask for")
        except ValueError as exc:
            return None, f"bad_arrays: {exc}"
        absurd = implausible(arrays)
        if absurd:
            return None, f"implausible_values: {absurd}"
        X, U, O, costs, success = (arrays[k] for k in ("X", "U", "O", "costs", "success"))
        params = job.params.numpy().astype(np.float64)
        with self._lock:
            impossible = self.physics.implausible(params, X, U, costs, success, O)
            if job.frames and not impossible:
                impossible = self._unseen(job, arrays)
        if impossible:
            return arrays, f"impossible: {'; '.join(impossible)}"
        return arrays, ""

    def _unseen(self, job: RolloutJob, arrays: dict[str, np.ndarray]) -> list[str]:
        """End-to-end, the images train the vision layers, so they must be those the
        policy saw: at a few rows no worker can foresee, the batch's feature points must
        be what the job's policy's layers see in its images. -> what disagrees, if any."""
        vision = self.layers_of(job.policy_version)
        assert vision is not None, "an end-to-end policy has its own layers"
        frames, O = arrays["frames"], arrays["O"]
        n, T = O.shape[:2]
        rows = self._spot_rows.integers(0, n * T, SPOT_CHECKED_IMAGES)
        seen = features(vision, frames.reshape(n * T, *frames.shape[2:])[rows])
        claimed = O.reshape(n * T, -1)[rows, : seen.shape[1]]
        off = float(np.abs(seen - claimed).max())
        if off <= FEATURE_TOLERANCE:
            return []
        return [f"feature points {off:.3g} off what the policy's layers see in the images"]
