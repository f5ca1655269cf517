import numpy as np
import pytest

from pigps.lingauss import LinearGaussianController, controller_kl, gaussian_kl


def _controller(rng, T=5, dU=2, dX=3, var=0.5):
    return LinearGaussianController(
        K=rng.normal(size=(T, dU, dX)),
        k=rng.normal(size=(T, dU)),
        C=np.tile(var * np.eye(dU), (T, 1, 1)),
    )


def test_act_with_explicit_noise_recovers_feedforward_samples():
    rng = np.random.default_rng(0)
    c = _controller(rng)
    X = rng.normal(size=(4, 5, 3))
    noise = rng.normal(size=(4, 5, 2))
    U = np.stack([c.act(t, X[:, t], noise[:, t]) for t in range(5)], axis=1)
    kbar = c.feedforward_samples(X, U)
    np.testing.assert_allclose(kbar, c.k[None] + noise * np.sqrt(0.5))
    np.testing.assert_allclose(c.mean_actions(X), U - noise * np.sqrt(0.5))


def test_gaussian_kl_matches_closed_form():
    mu = np.zeros(3)
    kl = gaussian_kl(mu, np.eye(3), mu + 1.0, 2.0 * np.eye(3))
    expected = 0.5 * (3 / 2 + 3 / 2 - 3 + 3 * np.log(2.0))
    np.testing.assert_allclose(kl, expected)
    assert gaussian_kl(mu, np.eye(3), mu, np.eye(3)) == pytest.approx(0.0, abs=1e-12)


def test_controller_kl_is_zero_for_itself_and_grows_with_the_shift():
    rng = np.random.default_rng(1)
    c = _controller(rng)
    X = rng.normal(size=(6, 5, 3))
    np.testing.assert_allclose(controller_kl(c, c, X), 0.0, atol=1e-12)
    shifted = c.with_feedforward(c.k + 1.0, c.C)
    more = c.with_feedforward(c.k + 2.0, c.C)
    assert (controller_kl(more, c, X) > controller_kl(shifted, c, X)).all()


def test_bad_controllers_are_refused():
    with pytest.raises(ValueError, match="shapes"):
        LinearGaussianController(np.zeros((3, 2, 4)), np.zeros((3, 3)), np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="positive definite"):
        LinearGaussianController(np.zeros((3, 2, 4)), np.zeros((3, 2)), np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        k = np.zeros((3, 2))
        k[0, 0] = np.nan
        LinearGaussianController(np.zeros((3, 2, 4)), k, np.tile(np.eye(2), (3, 1, 1)))


def test_arrays_round_trip():
    c = _controller(np.random.default_rng(2))
    d = LinearGaussianController.from_arrays(c.to_arrays())
    np.testing.assert_array_equal(d.K, c.K)
    np.testing.assert_array_equal(d.C, c.C)
