"""The explicit exploration noise of a job."""

import numpy as np
import pytest

from pigps.samples import standard_noise


def test_white_noise_is_the_seeded_standard_normal():
    np.testing.assert_array_equal(
        standard_noise(5, 3, 7, 2), np.random.default_rng(5).standard_normal((3, 7, 2))
    )


@pytest.mark.parametrize("sigma", [1.5, 2.0, 4.0])
def test_smoothed_noise_keeps_unit_variance_everywhere_and_correlates_neighbours(sigma):
    eps = standard_noise(1, 4000, 30, 2, smoothing=sigma)
    assert eps.shape == (4000, 30, 2)
    std = eps.std(axis=(0, 2))  # per time step, first and last included
    np.testing.assert_allclose(std, 1.0, atol=0.05)
    lag1 = np.mean(eps[:, 1:] * eps[:, :-1])
    assert lag1 == pytest.approx(np.exp(-1 / (4 * sigma**2)), abs=0.03)
    assert abs(np.mean(eps[..., 0] * eps[..., 1])) < 0.03, "dimensions stay independent"


def test_smoothing_is_reproducible_and_refuses_negative_widths():
    np.testing.assert_array_equal(standard_noise(2, 2, 9, 3, 1.5), standard_noise(2, 2, 9, 3, 1.5))
    with pytest.raises(ValueError, match="smoothing"):
        standard_noise(2, 2, 9, 3, -1.0)
