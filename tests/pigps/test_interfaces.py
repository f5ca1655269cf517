"""The array protocols of pigps.interfaces: implementations round-trip, refuse bad input."""

import numpy as np
import pytest

from pigps.interfaces import ArrayState, ArrayValue
from pigps.lingauss import LinearGaussianController
from pigps.policy import GlobalPolicy
from pigps.samples import SampleBatch


def _controller() -> LinearGaussianController:
    rng = np.random.default_rng(0)
    return LinearGaussianController(
        K=rng.normal(size=(5, 2, 4)), k=rng.normal(size=(5, 2)), C=np.tile(np.eye(2), (5, 1, 1))
    )


def _batch() -> SampleBatch:
    rng = np.random.default_rng(1)
    return SampleBatch(
        X=rng.normal(size=(3, 5, 4)),
        U=rng.normal(size=(3, 5, 2)),
        O=rng.normal(size=(3, 5, 4)),
        costs=rng.normal(size=(3, 5)),
        success=np.array([True, False, True]),
    )


@pytest.mark.parametrize("value", [_controller(), _batch()], ids=["controller", "batch"])
def test_array_values_round_trip(value):
    assert isinstance(value, ArrayValue)
    again = type(value).from_arrays(value.to_arrays())
    for name, array in value.to_arrays().items():
        np.testing.assert_array_equal(again.to_arrays()[name], array)


@pytest.mark.parametrize("value", [_controller(), _batch()], ids=["controller", "batch"])
def test_array_values_refuse_missing_arrays(value):
    arrays = value.to_arrays()
    arrays.pop(next(iter(arrays)))
    with pytest.raises(ValueError):
        type(value).from_arrays(arrays)


def test_the_global_policy_loads_its_state_and_refuses_a_bad_one_unchanged():
    policy = GlobalPolicy(4, 2, (8,), 1.0, seed=0)
    other = GlobalPolicy(4, 2, (8,), 1.0, seed=1)
    assert isinstance(policy, ArrayState)
    before = policy.to_arrays()
    bad = other.to_arrays()
    bad["cov"] = -np.eye(2)  # not positive definite: refused before anything changes
    with pytest.raises(ValueError):
        policy.load_arrays(bad)
    for name, array in policy.to_arrays().items():
        np.testing.assert_array_equal(array, before[name])
    policy.load_arrays(other.to_arrays())
    for name, array in policy.to_arrays().items():
        np.testing.assert_array_equal(array, other.to_arrays()[name])
