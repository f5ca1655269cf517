"""One local controller's PI² steps: damping keeps the covariance's shape."""

import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.local import pi2_optimiser
from pigps.samples import SampleBatch

T, DX, DU, N = 5, 3, 4, 10


def _batch(controller: LinearGaussianController, seed: int) -> SampleBatch:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(N, T, DX))
    chol = np.linalg.cholesky(controller.C)  # [T, DU, DU]
    noise = np.einsum("tuv,ntv->ntu", chol, rng.normal(size=(N, T, DU)))
    U = controller.mean_actions(X) + noise
    costs = np.sum(noise**2, axis=2) + rng.normal(size=(N, T))  # favours small noise
    return SampleBatch(X=X, U=U, O=X, costs=costs, success=np.zeros(N, dtype=bool))


def test_damped_step_scales_the_old_covariance():
    C0 = np.diag([1.0, 2.0, 3.0, 4.0])
    start = LinearGaussianController(
        K=np.zeros((T, DU, DX)), k=np.zeros((T, DU)), C=np.tile(C0, (T, 1, 1))
    )
    batch = _batch(start, 0)
    damped = pi2_optimiser(1.0, 1e-9, damping=2.0)(start, batch)
    plain = pi2_optimiser(1.0, 1e-9)(start, batch)
    for t in range(T):
        scale = damped.C[t, 0, 0] / C0[0, 0]
        np.testing.assert_allclose(damped.C[t], scale * C0, rtol=1e-9)
        assert 0.1 < scale < 1.0  # samples with small noise were favoured: it shrinks
        # The plain weighted covariance of a few heavily weighted samples has its own shape.
        best = np.trace(plain.C[t] @ C0) / np.trace(C0 @ C0)
        assert np.linalg.norm(plain.C[t] - best * C0) > 0.1 * np.linalg.norm(best * C0)
    np.testing.assert_allclose(damped.k, plain.k)
