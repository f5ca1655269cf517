"""What the algorithm needs to know about a task: dimensions, horizon, instance space."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pigps.cost_model import CostModel


@dataclass(frozen=True)
class InstanceSpace:
    """A box of instance parameters (e.g. door pose x, y, yaw), sampled uniformly.

    names: parameter names; low, high: [dP] bounds; ordered: whether nearby values are
    alike instances (a pose), or the values only name them (a reset seed: success by
    parameter range means nothing).
    """

    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    ordered: bool = True

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64)
        high = np.asarray(self.high, dtype=np.float64)
        if low.shape != (len(self.names),) or high.shape != low.shape or (high < low).any():
            raise ValueError(f"bad instance space: names {self.names}, low {low}, high {high}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.low + self.high)

    def sample(self, rng: np.random.Generator, n: int, fraction: float = 1.0) -> np.ndarray:
        """n instances from the box scaled to `fraction` of its size about its centre (above 1,
        grown beyond it) -> [n, dP]."""
        half = 0.5 * fraction * (self.high - self.low)
        return self.center + rng.uniform(-1.0, 1.0, size=(n, len(self.names))) * half

    def sample_around(
        self, rng: np.random.Generator, anchors: np.ndarray, n: int, fraction: float
    ) -> np.ndarray:
        """n instances grown from `anchors` [A, dP] toward the whole box -> [n, dP].

        Each is a uniform sample of the box pulled toward a random anchor:
        a + fraction (u - a). At fraction 0 they are the anchors, at 1 the box uniformly;
        in between, boxes shrunk to `fraction` about each anchor (inside the box); above 1,
        reaching beyond the box by (fraction - 1) of its distance from the anchor.
        """
        anchors = np.atleast_2d(np.asarray(anchors, dtype=np.float64))
        a = anchors[rng.integers(0, len(anchors), size=n)]
        u = self.low + rng.uniform(0.0, 1.0, size=(n, len(self.names))) * (self.high - self.low)
        return a + fraction * (u - a)

    def contains(self, params: np.ndarray, tol: float = 1e-9) -> bool:
        params = np.asarray(params)
        return bool(((params >= self.low - tol) & (params <= self.high + tol)).all())


@dataclass(frozen=True)
class TaskSpec:
    """T control steps; state x: [dX], action u: [dU], policy observation o: [dO], whose
    first `image_columns` are the current camera image's feature points (0: none)."""

    name: str
    T: int
    dX: int
    dU: int
    dO: int
    instances: InstanceSpace
    image_columns: int = 0
    cost: CostModel | None = None  # the cost, where the task declares it (`lqr.cost_model`)
