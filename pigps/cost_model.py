"""A task's cost declared as terms of the state and action, for the LQR step's model.

The GPS work expands a known cost about the samples; `pigps.lqr.fit_quadratic_cost`
must guess a black-box cost from ten samples a step instead. A task that knows its cost
declares it here: distances between points of the state, and a square of the action.

Shapes: N samples, T steps, dX state, dU action, dZ = dX + dU; z = [x; u].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class Distance:
    """weight * sqrt(|x[a] - x[b]|^2 + alpha): how far a point of the state is from
    another (b empty: from the origin). alpha (m^2) rounds the cone's tip, so that the
    curvature stays finite where the distance is zero."""

    weight: float
    a: tuple[int, ...]
    b: tuple[int, ...] = ()
    alpha: float = 1e-4

    def __post_init__(self) -> None:
        if not self.a or (self.b and len(self.b) != len(self.a)):
            raise ValueError(f"Distance needs a point and one of the same size: {self.a}, {self.b}")
        if self.weight < 0 or self.alpha <= 0:
            raise ValueError(f"Distance needs weight >= 0, alpha > 0: {self.weight}, {self.alpha}")

    def selection(self, dX: int) -> np.ndarray:
        """S [k, dX] with S x = x[a] - x[b]."""
        if max(self.a + self.b) >= dX:
            raise ValueError(f"Distance indexes {self.a} {self.b} beyond a state of {dX}")
        S = np.zeros((len(self.a), dX))
        S[np.arange(len(self.a)), self.a] = 1.0
        if self.b:
            S[np.arange(len(self.b)), self.b] -= 1.0
        return S


@dataclass(frozen=True)
class CostModel:
    """l(x, u) = sum of the distances + action_weight |u|^2, of the state the step starts
    from (`state` "current") or the one it leads to ("next", as Gymnasium's rewards)."""

    distances: tuple[Distance, ...]
    action_weight: float
    state: Literal["current", "next"] = "next"

    def value(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """X: [N, T, dX] the states the costs are of, U: [N, T, dU] -> [N, T]."""
        total = self.action_weight * np.sum(U**2, axis=-1)
        for d in self.distances:
            v = X @ d.selection(X.shape[-1]).T
            total = total + d.weight * np.sqrt(np.sum(v**2, axis=-1) + d.alpha)
        return total

    def expand(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The quadratic model of each step, about the samples: each sample's second-order
        expansion about its own z, averaged over the samples (as the GPS work does).
        X: [N, T, dX] the states the costs are of, U: [N, T, dU] ->
        (Cm [T, dZ, dZ], cv [T, dZ], c0 [T]) of l ~ 0.5 z^T Cm z + cv^T z + c0."""
        N, T, dX = X.shape
        dU = U.shape[-1]
        Z = np.concatenate([X, U], axis=-1)
        value = self.action_weight * np.sum(U**2, axis=-1)
        grad = np.zeros((N, T, dX + dU))
        hess = np.zeros((N, T, dX + dU, dX + dU))
        grad[..., dX:] = 2.0 * self.action_weight * U
        hess[..., dX:, dX:] = 2.0 * self.action_weight * np.eye(dU)
        for d in self.distances:
            S = d.selection(dX)
            v = X @ S.T  # [N, T, k]
            s = np.sqrt(np.sum(v**2, axis=-1) + d.alpha)[..., None]  # [N, T, 1]
            value = value + d.weight * s[..., 0]
            grad[..., :dX] += d.weight * (v / s) @ S
            k = v.shape[-1]
            inner = np.eye(k) / s[..., None] - np.einsum("nti,ntj->ntij", v, v) / s[..., None] ** 3
            hess[..., :dX, :dX] += d.weight * np.einsum("ki,ntkl,lj->ntij", S, inner, S)
        Hz = np.einsum("ntij,ntj->nti", hess, Z)
        Cm = hess.mean(axis=0)
        cv = (grad - Hz).mean(axis=0)
        c0 = (value - np.sum(grad * Z, axis=-1) + 0.5 * np.sum(Z * Hz, axis=-1)).mean(axis=0)
        return 0.5 * (Cm + Cm.transpose(0, 2, 1)), cv, c0
