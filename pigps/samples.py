"""A batch of rollouts of one instance, and the noise that produced it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import convolve1d

from pigps.tasks.spec import TaskSpec


def standard_noise(seed: int, n: int, T: int, dU: int, smoothing: float = 0.0) -> np.ndarray:
    """The explicit exploration noise of a job: [n, T, dU] from `seed`, unit variance.

    smoothing: the standard deviation, in time steps, of a Gaussian kernel the white
    noise is filtered with (0: white). Each value stays standard normal, neighbours
    become correlated: at 20 Hz, white torque noise mostly cancels out before the arm
    moves, while smoothed noise of the same variance moves the hand coherently.
    """
    if smoothing < 0:
        raise ValueError(f"noise smoothing must be >= 0, got {smoothing}")
    rng = np.random.default_rng(seed)
    if smoothing == 0:
        return rng.standard_normal((n, T, dU))
    pad = int(np.ceil(4 * smoothing))
    kernel = np.exp(-0.5 * (np.arange(-pad, pad + 1) / smoothing) ** 2)
    kernel /= np.sqrt(np.sum(kernel**2))  # unit variance after filtering
    # Filter a longer sequence and keep the middle, so the ends are as smooth as the rest.
    white = rng.standard_normal((n, T + 2 * pad, dU))
    return convolve1d(white, kernel, axis=1, mode="constant")[:, pad : pad + T]


@dataclass(frozen=True)
class SampleBatch:
    """N rollouts of one instance.

    X: [N, T, dX] states at which actions were taken; U: [N, T, dU] actions;
    O: [N, T, dO] policy observations; costs: [N, T] per-step costs (the last step
    includes any terminal cost); success: [N] task success of each rollout.
    """

    X: np.ndarray
    U: np.ndarray
    O: np.ndarray
    costs: np.ndarray
    success: np.ndarray
    # [N, T, H, W, 3] uint8: the camera image of each step, where a fit trains the vision
    # layers (end-to-end).
    frames: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.X.shape[0]

    def check(self, spec: TaskSpec, n: int | None = None) -> None:
        """Raise ValueError unless shapes match `spec` (and `n` samples) and values are finite."""
        N = self.X.shape[0] if n is None else n
        want = {
            "X": (N, spec.T, spec.dX),
            "U": (N, spec.T, spec.dU),
            "O": (N, spec.T, spec.dO),
            "costs": (N, spec.T),
            "success": (N,),
        }
        for name, shape in want.items():
            a = getattr(self, name)
            if a.shape != shape:
                raise ValueError(f"sample batch {name}: shape {a.shape}, expected {shape}")
            if name != "success" and not np.isfinite(a).all():
                raise ValueError(f"sample batch {name} has non-finite values")
        if self.frames is not None:
            f = self.frames
            if f.dtype != np.uint8 or f.ndim != 5 or f.shape[:2] != (N, spec.T) or f.shape[-1] != 3:
                raise ValueError(
                    f"sample batch frames: {f.dtype} {f.shape}, "
                    f"expected uint8 [{N}, {spec.T}, H, W, 3]"
                )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The named arrays, "frames" among them only where the batch has images."""
        arrays = {k: getattr(self, k) for k in _FIELDS}
        if self.frames is not None:
            arrays["frames"] = self.frames
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SampleBatch:
        """The inverse of `to_arrays`; ValueError if the names are not the batch's."""
        if set(arrays) - {"frames"} != set(_FIELDS):
            raise ValueError(f"a sample batch has arrays {list(_FIELDS)}, got {sorted(arrays)}")
        return cls(**arrays)

    @classmethod
    def join(cls, batches: list[SampleBatch]) -> SampleBatch:
        """The pieces of one instance's batch, in sample order, as one batch; ValueError
        if some carry camera images and others not."""
        if not batches:
            raise ValueError("no batches to join")
        framed = {b.frames is not None for b in batches}
        if len(framed) > 1:
            raise ValueError("some pieces carry camera images and others not")
        arrays = {k: np.concatenate([getattr(b, k) for b in batches]) for k in _FIELDS}
        if framed == {True}:
            arrays["frames"] = np.concatenate([b.frames for b in batches])
        return cls(**arrays)


_FIELDS = ("X", "U", "O", "costs", "success")
