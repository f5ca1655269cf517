"""Time-varying linear-Gaussian dynamics fitted from samples, with a GMM prior (GPS style).

x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Sigma_t). Each time step's fit is the posterior of a
joint Gaussian over (x_t, u_t, x_{t+1}) under a normal-inverse-Wishart prior whose
mean and scale come from a Gaussian mixture fitted to recent (x, u, x') tuples of all
time steps (Levine et al. 2016). The prior keeps the fit well posed with fewer samples
per step than dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp


@dataclass(frozen=True)
class LinearDynamics:
    """F: [T-1, dX, dX+dU], f: [T-1, dX], cov: [T-1, dX, dX]; x0 ~ N(x0_mean, x0_cov)."""

    F: np.ndarray
    f: np.ndarray
    cov: np.ndarray
    x0_mean: np.ndarray
    x0_cov: np.ndarray


class GaussianMixture:
    """A small full-covariance GMM fitted by EM (seeded, regularised)."""

    def __init__(
        self, n_components: int = 8, iterations: int = 30, reg: float = 1e-6, seed: int = 0
    ):
        self.k, self.iterations, self.reg, self.seed = n_components, iterations, reg, seed

    def fit(self, Z: np.ndarray) -> GaussianMixture:
        """Z: [M, D]."""
        M, D = Z.shape
        k = max(1, min(self.k, M // (2 * D) or 1))
        rng = np.random.default_rng(self.seed)
        scale = np.var(Z, axis=0).mean() + 1e-12
        self.mu = Z[rng.choice(M, size=k, replace=False)]
        self.sigma = np.tile(np.cov(Z.T) + self.reg * scale * np.eye(D), (k, 1, 1))
        self.logw = np.full(k, -np.log(k))
        for _ in range(self.iterations):
            resp = np.exp(self._log_resp(Z))  # [M, k]
            counts = resp.sum(axis=0) + 1e-12
            self.logw = np.log(counts / M)
            self.mu = (resp.T @ Z) / counts[:, None]
            for j in range(k):
                diff = Z - self.mu[j]
                self.sigma[j] = (diff * resp[:, j : j + 1]).T @ diff / counts[j]
                self.sigma[j] += (
                    self.reg * scale * np.eye(D) + 1e-8 * np.trace(self.sigma[j]) * np.eye(D) / D
                )
        return self

    def _log_resp(self, Z: np.ndarray) -> np.ndarray:
        D = Z.shape[1]
        logp = np.empty((Z.shape[0], len(self.logw)))
        for j in range(len(self.logw)):
            L = np.linalg.cholesky(self.sigma[j])
            sol = np.linalg.solve(L, (Z - self.mu[j]).T)
            logdet = 2 * np.log(np.diag(L)).sum()
            logp[:, j] = self.logw[j] - 0.5 * (
                np.sum(sol**2, axis=0) + logdet + D * np.log(2 * np.pi)
            )
        return logp - logsumexp(logp, axis=1, keepdims=True)

    def moments(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of the mixture restricted by the responsibilities of Z."""
        w = np.exp(self._log_resp(Z)).mean(axis=0)
        w = w / w.sum()
        mu0 = w @ self.mu
        diff = self.mu - mu0
        phi = np.einsum("k,kij->ij", w, self.sigma) + np.einsum("k,ki,kj->ij", w, diff, diff)
        return mu0, phi


def fit_dynamics(
    X: np.ndarray,
    U: np.ndarray,
    prior: GaussianMixture | None = None,
    prior_strength: float | None = None,
    reg: float = 1e-6,
) -> LinearDynamics:
    """Fit x_{t+1} | x_t, u_t per step.  X: [N, T, dX], U: [N, T, dU].

    With `prior` (fitted on recent tuples), each step's joint covariance is the NIW
    posterior (N S + n0 Phi + N n0/(N+n0) (mu - mu0)(mu - mu0)^T) / (N + n0), with
    n0 = prior_strength (default dim + 2). Without one, a ridge of `reg` keeps it
    invertible.
    """
    N, T, dX = X.shape
    dU = U.shape[2]
    dXU = dX + dU
    D = dXU + dX
    n0 = float(D + 2) if prior_strength is None else prior_strength
    F = np.empty((T - 1, dX, dXU))
    f = np.empty((T - 1, dX))
    cov = np.empty((T - 1, dX, dX))
    scale = np.var(np.concatenate([X, U], axis=2).reshape(-1, dXU), axis=0).mean() + 1e-12
    for t in range(T - 1):
        Z = np.concatenate([X[:, t], U[:, t], X[:, t + 1]], axis=1)
        mu = Z.mean(axis=0)
        diff = Z - mu
        emp = diff.T @ diff / N
        if prior is not None:
            mu0, phi = prior.moments(Z)
            d0 = (mu - mu0)[:, None]
            sigma = (N * emp + n0 * phi + (N * n0) / (N + n0) * d0 @ d0.T) / (N + n0)
        else:
            sigma = emp
        sigma = 0.5 * (sigma + sigma.T)
        sigma[:dXU, :dXU] += reg * scale * np.eye(dXU)
        gain = np.linalg.solve(sigma[:dXU, :dXU], sigma[:dXU, dXU:]).T
        F[t] = gain
        f[t] = mu[dXU:] - gain @ mu[:dXU]
        c = sigma[dXU:, dXU:] - gain @ sigma[:dXU, :dXU] @ gain.T
        c = 0.5 * (c + c.T)
        w, V = np.linalg.eigh(c)
        cov[t] = (V * np.maximum(w, reg * scale)) @ V.T
    x0 = X[:, 0]
    x0_cov = np.cov(x0.T, bias=True) + reg * scale * np.eye(dX) if N > 1 else reg * np.eye(dX)
    return LinearDynamics(F=F, f=f, cov=cov, x0_mean=x0.mean(axis=0), x0_cov=np.atleast_2d(x0_cov))


def tuples(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """All (x_t, u_t, x_{t+1}) of a batch: [N (T-1), dX + dU + dX]."""
    Z = np.concatenate([X[:, :-1], U[:, :-1], X[:, 1:]], axis=2)
    return Z.reshape(-1, Z.shape[2])
