"""Time-varying linear-Gaussian controllers p(u_t | x_t) = N(K_t x_t + k_t, C_t)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _symmetric(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


@dataclass(frozen=True)
class LinearGaussianController:
    """K: [T, dU, dX] feedback gains, k: [T, dU] feedforward, C: [T, dU, dU] covariance."""

    K: np.ndarray
    k: np.ndarray
    C: np.ndarray
    chol: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        k = np.asarray(self.k, dtype=np.float64)
        C = _symmetric(np.asarray(self.C, dtype=np.float64))
        if K.ndim != 3 or k.shape != K.shape[:2] or C.shape != (*K.shape[:2], K.shape[1]):
            raise ValueError(
                f"inconsistent controller shapes: K {K.shape}, k {k.shape}, C {C.shape} "
                "(want [T, dU, dX], [T, dU], [T, dU, dU])"
            )
        for name, a in (("K", K), ("k", k), ("C", C)):
            if not np.isfinite(a).all():
                raise ValueError(f"controller {name} has non-finite entries")
        try:
            chol = np.linalg.cholesky(C)
        except np.linalg.LinAlgError as exc:
            raise ValueError("controller covariance is not positive definite") from exc
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "chol", chol)

    @property
    def T(self) -> int:
        return self.K.shape[0]

    @property
    def dU(self) -> int:
        return self.K.shape[1]

    @property
    def dX(self) -> int:
        return self.K.shape[2]

    @classmethod
    def constant(
        cls, T: int, dX: int, dU: int, variance: float, k: np.ndarray | None = None
    ) -> LinearGaussianController:
        """No feedback, feedforward `k` ([T, dU], zero if None), isotropic `variance`."""
        return cls(
            K=np.zeros((T, dU, dX)),
            k=np.zeros((T, dU)) if k is None else k,
            C=np.tile(variance * np.eye(dU), (T, 1, 1)),
        )

    def act(self, t: int, x: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """x: [B, dX], noise: [B, dU] standard normal -> u: [B, dU]."""
        return x @ self.K[t].T + self.k[t] + noise @ self.chol[t].T

    def mean_actions(self, X: np.ndarray) -> np.ndarray:
        """X: [N, T, dX] -> [N, T, dU]."""
        return np.einsum("tux,ntx->ntu", self.K, X) + self.k[None]

    def feedforward_samples(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """k̄_it = u_it - K_t x_it.  X: [N, T, dX], U: [N, T, dU] -> [N, T, dU]."""
        return U - np.einsum("tux,ntx->ntu", self.K, X)

    def with_feedforward(self, k: np.ndarray, C: np.ndarray) -> LinearGaussianController:
        """The same feedback gains with new k: [T, dU] and C: [T, dU, dU]."""
        return LinearGaussianController(K=self.K, k=k, C=C)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"K": self.K, "k": self.k, "C": self.C}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> LinearGaussianController:
        """The inverse of `to_arrays`; ValueError if an array is missing or invalid."""
        missing = sorted({"K", "k", "C"} - set(arrays))
        if missing:
            raise ValueError(f"the controller lacks arrays {missing}")
        return cls(K=arrays["K"], k=arrays["k"], C=arrays["C"])


def gaussian_kl(mu_p: np.ndarray, C_p: np.ndarray, mu_q: np.ndarray, C_q: np.ndarray) -> np.ndarray:
    """KL(N(mu_p, C_p) || N(mu_q, C_q)), broadcast over leading axes.

    mu_*: [..., d], C_*: [..., d, d] -> [...].
    """
    d = mu_p.shape[-1]
    L_q = np.linalg.cholesky(C_q)
    solved_diff = np.linalg.solve(L_q, (mu_q - mu_p)[..., None])[..., 0]
    C_p_b = np.broadcast_to(C_p, (*np.broadcast_shapes(C_p.shape, C_q.shape),))
    trace = np.trace(np.linalg.solve(C_q, C_p_b), axis1=-2, axis2=-1)
    maha = np.sum(solved_diff**2, axis=-1)
    logdet_q = 2.0 * np.sum(np.log(np.diagonal(L_q, axis1=-2, axis2=-1)), axis=-1)
    logdet_p = np.linalg.slogdet(C_p)[1]
    return 0.5 * (trace + maha - d + logdet_q - logdet_p)


def controller_kl(
    p: LinearGaussianController, q: LinearGaussianController, X: np.ndarray
) -> np.ndarray:
    """Mean over sampled states of KL(p(u_t|x) || q(u_t|x)).  X: [N, T, dX] -> [T]."""
    mu_p = p.mean_actions(X)
    mu_q = q.mean_actions(X)
    kl = gaussian_kl(mu_p, p.C[None], mu_q, q.C[None])
    return kl.mean(axis=0)


def controllers_to_arrays(
    instances: np.ndarray, controllers: list[LinearGaussianController]
) -> dict[str, np.ndarray]:
    """Flat named arrays of a set of controllers and their instances (a demos file)."""
    arrays = {"instances": np.asarray(instances, dtype=np.float64)}
    for i, c in enumerate(controllers):
        arrays.update({f"{i}/{k}": v for k, v in c.to_arrays().items()})
    return arrays


def controllers_from_arrays(
    arrays: dict[str, np.ndarray],
) -> tuple[np.ndarray, list[LinearGaussianController]]:
    instances = arrays["instances"]
    controllers = [
        LinearGaussianController.from_arrays({k: arrays[f"{i}/{k}"] for k in ("K", "k", "C")})
        for i in range(len(instances))
    ]
    return instances, controllers
