import numpy as np
import pytest

from pigps.policy import GlobalPolicy


def test_fit_reduces_the_precision_weighted_loss():
    rng = np.random.default_rng(0)
    O = rng.normal(size=(500, 3))
    targets = np.stack([np.sin(O[:, 0]), O[:, 1] * O[:, 2]], axis=1)
    precision = np.broadcast_to(np.eye(2), (500, 2, 2))
    policy = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0)
    report = policy.fit(
        O, targets, precision, np.ones(500), lr=5e-3, steps=500, batch_size=64, seed=0
    )
    assert report.final_loss < 0.2 * report.initial_loss
    err = np.mean((policy.mean_actions(O) - targets) ** 2)
    assert err < 0.1


def test_zero_weight_samples_are_ignored():
    O = np.linspace(-1, 1, 200)[:, None]
    targets = np.where(O > 0, 1.0, -5.0)
    weights = (O[:, 0] > 0).astype(float)
    policy = GlobalPolicy(1, 1, (16,), 1.0, seed=1)
    policy.fit(O, targets, np.ones((200, 1, 1)), weights, lr=1e-2, steps=300, batch_size=50, seed=0)
    assert abs(policy.mean_actions(np.array([[0.5]]))[0, 0] - 1.0) < 0.2


def test_arrays_round_trip_gives_identical_actions():
    rng = np.random.default_rng(3)
    policy = GlobalPolicy(4, 2, (8, 8), 0.3, seed=5)
    O = rng.normal(size=(50, 4))
    policy.fit(
        O,
        rng.normal(size=(50, 2)),
        np.broadcast_to(np.eye(2), (50, 2, 2)),
        np.ones(50),
        lr=1e-2,
        steps=20,
        batch_size=10,
        seed=1,
    )
    other = GlobalPolicy(4, 2, (8, 8), 1.0, seed=99)
    other.load_arrays(policy.to_arrays())
    np.testing.assert_array_equal(other.mean_actions(O), policy.mean_actions(O))
    np.testing.assert_array_equal(other.cov, policy.cov)


def test_load_arrays_refuses_mismatches():
    policy = GlobalPolicy(4, 2, (8,), 1.0, seed=0)
    arrays = policy.to_arrays()
    with pytest.raises(ValueError, match="missing"):
        policy.load_arrays({k: v for k, v in arrays.items() if k != "cov"})
    bad = dict(arrays, obs_mean=np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        policy.load_arrays(bad)
    bad = dict(arrays, obs_mean=np.full(4, np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        policy.load_arrays(bad)


def test_same_seed_same_network():
    a = GlobalPolicy(3, 2, (10,), 1.0, seed=7)
    b = GlobalPolicy(3, 2, (10,), 1.0, seed=7)
    O = np.ones((2, 3))
    np.testing.assert_array_equal(a.mean_actions(O), b.mean_actions(O))
