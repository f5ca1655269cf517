"""A declared cost: its value, and a quadratic model that is its expansion about the samples."""

import numpy as np
import pytest

from pigps.cost_model import CostModel, Distance

# Two points of a 7-D state, x[0:3] and x[3:6], and the origin's distance of x[6].
MODEL = CostModel(
    (Distance(0.5, (0, 1, 2), (3, 4, 5)), Distance(2.0, (6,), alpha=1e-2)), action_weight=0.3
)


def _numeric(model, x, u, h=1e-5):
    """The gradient and Hessian of model.value at z = [x; u] by central differences."""
    z = np.concatenate([x, u])
    dX = len(x)

    def f(z):
        return model.value(z[None, None, :dX], z[None, None, dX:])[0, 0]

    eye = np.eye(len(z)) * h
    grad = np.array([(f(z + e) - f(z - e)) / (2 * h) for e in eye])
    hess = np.array(
        [
            [(f(z + a + b) - f(z + a - b) - f(z - a + b) + f(z - a - b)) / (4 * h * h) for b in eye]
            for a in eye
        ]
    )
    return z, grad, hess


def test_the_value_is_the_weighted_distances_and_the_action_s_square():
    x = np.array([1.0, 2.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    u = np.array([1.0, -2.0])
    value = MODEL.value(x[None, None], u[None, None])[0, 0]
    expected = 0.5 * np.sqrt(9 + 1e-4) + 2.0 * np.sqrt(0 + 1e-2) + 0.3 * 5
    assert value == pytest.approx(expected)


def test_one_sample_s_model_is_its_second_order_expansion():
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=7), rng.normal(size=2)
    Cm, cv, c0 = MODEL.expand(x[None, None], u[None, None])
    z, grad, hess = _numeric(MODEL, x, u)
    np.testing.assert_allclose(Cm[0], hess, atol=1e-4)
    np.testing.assert_allclose(Cm[0] @ z + cv[0], grad, atol=1e-6)  # the slope at z
    value = 0.5 * z @ Cm[0] @ z + cv[0] @ z + c0[0]
    assert value == pytest.approx(MODEL.value(x[None, None], u[None, None])[0, 0])


def test_the_model_of_many_samples_is_their_expansions_averaged_and_convex():
    rng = np.random.default_rng(1)
    X, U = rng.normal(size=(5, 3, 7)), rng.normal(size=(5, 3, 2))
    Cm, cv, c0 = MODEL.expand(X, U)
    singles = [MODEL.expand(X[n : n + 1], U[n : n + 1]) for n in range(5)]
    for got, part in zip((Cm, cv, c0), zip(*singles, strict=True), strict=True):
        np.testing.assert_allclose(got, np.mean(part, axis=0))
    assert (np.linalg.eigvalsh(Cm) > -1e-12).all()  # a norm's Hessian is semidefinite


def test_a_distance_is_checked_when_declared_and_against_the_state():
    with pytest.raises(ValueError, match="same size"):
        Distance(1.0, (0, 1), (2,))
    with pytest.raises(ValueError, match="alpha"):
        Distance(1.0, (0,), alpha=0.0)
    with pytest.raises(ValueError, match="beyond"):
        MODEL.value(np.zeros((1, 1, 5)), np.zeros((1, 1, 2)))
