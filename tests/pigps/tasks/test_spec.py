"""Instance spaces: uniform sampling, continuation about the centre and about anchors."""

import numpy as np

from pigps.tasks.spec import InstanceSpace

SPACE = InstanceSpace(("x", "y", "yaw"), low=[0.0, -1.0, -2.0], high=[1.0, 1.0, 2.0])


def test_sample_stays_in_a_box_shrunk_about_the_centre():
    rng = np.random.default_rng(0)
    p = SPACE.sample(rng, 500, 0.3)
    half = 0.15 * (SPACE.high - SPACE.low)
    assert (np.abs(p - SPACE.center) <= half + 1e-12).all()
    assert all(SPACE.contains(q) for q in SPACE.sample(rng, 200))


def test_sample_around_grows_from_the_anchors_to_the_whole_box():
    anchors = np.array([[0.2, -0.5, 1.0], [0.8, 0.5, -1.0]])
    rng = np.random.default_rng(1)
    np.testing.assert_allclose(
        np.sort(np.unique(SPACE.sample_around(rng, anchors, 50, 0.0), axis=0), axis=0),
        np.sort(anchors, axis=0),
    )
    near = SPACE.sample_around(rng, anchors, 1000, 0.2)
    assert all(SPACE.contains(q) for q in near)
    span = SPACE.high - SPACE.low
    nearest = np.min(np.abs(near[:, None] - anchors[None]) / span, axis=1).max(axis=1)
    assert nearest.max() <= 0.2 + 1e-12
    # Both anchors are used, and at fraction 1 the samples cover the box uniformly.
    assert (near[:, 0] < 0.5).any() and (near[:, 0] > 0.5).any()
    full = SPACE.sample_around(rng, anchors, 4000, 1.0)
    assert all(SPACE.contains(q) for q in full)
    np.testing.assert_allclose(full.mean(axis=0), SPACE.center, atol=0.05 * span.max())
    np.testing.assert_allclose(full.std(axis=0), span / np.sqrt(12), rtol=0.05)
