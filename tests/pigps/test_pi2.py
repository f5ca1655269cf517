"""Property tests of the KL-constrained PI² step."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pigps.pi2 import (
    PI2Warning,
    cost_to_go,
    damp_covariance,
    floor_covariance,
    pi2_step,
    solve_temperatures,
)

N_T = st.tuples(st.integers(2, 30), st.integers(1, 40))


@st.composite
def cost_matrices(draw, low=0.0, high=1e3):
    n, t = draw(N_T)
    values = st.floats(low, high, allow_nan=False, allow_infinity=False)
    return draw(arrays(np.float64, (n, t), elements=values))


def test_cost_to_go_sums_the_future():
    costs = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(cost_to_go(costs), [[6.0, 5.0, 3.0], [1.0, 1.0, 1.0]])


@settings(max_examples=200, deadline=None)
@given(S=cost_matrices(), eps=st.floats(0.01, 5.0))
def test_weights_form_a_distribution_at_every_step(S, eps):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PI2Warning)
        temps = solve_temperatures(S, eps)
    assert temps.weights.shape == S.shape
    assert (temps.weights >= 0).all()
    np.testing.assert_allclose(temps.weights.sum(axis=0), 1.0, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(S=cost_matrices(), frac=st.floats(0.01, 0.99))
def test_achieved_kl_respects_the_bound(S, frac):
    eps = frac * np.log(S.shape[0])
    temps = solve_temperatures(S, eps)
    assert (temps.kl <= eps + 1e-6).all()
    # Where the bound is reachable the dual's optimum sits on it, not far inside it
    # (costs equal up to rounding are ties: nothing to prefer, KL 0).
    distinct = np.ptp(S, axis=0) > 1e-9 * np.maximum(1.0, np.abs(S).max(axis=0))
    active = ~temps.clamped & distinct
    assert (temps.kl[active] >= eps - 1e-3).all()


def test_unreachable_bound_warns_and_clamps():
    S = np.random.default_rng(0).uniform(0, 10, size=(5, 8))
    with pytest.warns(PI2Warning, match="log N"):
        temps = solve_temperatures(S, epsilon=np.log(5) + 0.1)
    assert temps.clamped.all()
    assert np.isfinite(temps.eta).all() and (temps.eta > 0).all()
    # As greedy as allowed: (almost) all the weight on the best sample.
    best = S.argmin(axis=0)
    assert (temps.weights[best, np.arange(8)] > 0.99).all()


@settings(max_examples=100, deadline=None)
@given(S=cost_matrices())
def test_lower_cost_never_gets_less_weight(S):
    temps = solve_temperatures(S, 0.5 * np.log(S.shape[0]))
    for t in range(S.shape[1]):
        order = np.argsort(S[:, t], kind="stable")
        w = temps.weights[order, t]
        assert (np.diff(w) <= 1e-12).all()


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(2, 20),
    t=st.integers(1, 20),
    exponent=st.floats(-6, 6),
    seed=st.integers(0, 2**31),
)
def test_temperatures_positive_and_finite_across_cost_scales(n, t, exponent, seed):
    rng = np.random.default_rng(seed)
    S = 10.0**exponent * rng.uniform(0.0, 1.0, size=(n, t))
    temps = solve_temperatures(S, 0.5 * np.log(n))
    assert np.isfinite(temps.eta).all() and (temps.eta > 0).all()
    assert np.isfinite(temps.weights).all()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_costs_are_refused(bad):
    costs = np.ones((4, 5))
    costs[2, 3] = bad
    kbar = np.zeros((4, 5, 2))
    with pytest.raises(ValueError, match="finite"):
        pi2_step(kbar, costs, 1.0, 1e-6)


def test_bad_epsilon_and_shapes_are_refused():
    with pytest.raises(ValueError, match="epsilon"):
        solve_temperatures(np.ones((3, 2)), 0.0)
    with pytest.raises(ValueError, match="at least 2 samples"):
        solve_temperatures(np.ones((1, 2)), 1.0)
    with pytest.raises(ValueError, match="does not match"):
        pi2_step(np.zeros((3, 4, 2)), np.ones((3, 5)), 1.0, 1e-6)


@settings(max_examples=50, deadline=None)
@given(n=st.integers(1, 10), t=st.integers(1, 10), du=st.integers(1, 4), seed=st.integers(0, 999))
def test_equal_costs_leave_the_mean_unchanged(n, t, du, seed):
    rng = np.random.default_rng(seed)
    k_old = rng.normal(size=(t, du))
    eps = rng.normal(size=(n, t, du))
    kbar = k_old[None] + np.concatenate([eps, -eps])  # antithetic: sample mean is k_old
    result = pi2_step(kbar, np.full((2 * n, t), 3.7), 0.5, 1e-9)
    np.testing.assert_allclose(result.temperatures.weights, 1.0 / (2 * n))
    np.testing.assert_allclose(result.k, k_old, atol=1e-10)


def test_update_moves_toward_low_cost_samples_and_keeps_exploring():
    rng = np.random.default_rng(1)
    kbar = rng.normal(size=(20, 10, 3))
    costs = np.sum((kbar - 1.0) ** 2, axis=2)  # cost per step: distance of the control from 1
    result = pi2_step(kbar, costs, 1.0, 1e-4)
    assert np.linalg.norm(result.k - 1.0) < np.linalg.norm(kbar.mean(axis=0) - 1.0)
    assert (np.linalg.eigvalsh(result.C) >= 1e-4 - 1e-12).all()


def test_floor_covariance_only_raises_small_eigenvalues():
    C = np.diag([1e-9, 0.5, 2.0])[None]
    floored = floor_covariance(C, 1e-3)
    np.testing.assert_allclose(np.linalg.eigvalsh(floored)[0], [1e-3, 0.5, 2.0])


def test_damped_covariance_keeps_the_old_shape_and_full_rank():
    rng = np.random.default_rng(3)
    du, t = 8, 5
    A = rng.normal(size=(t, du, du))
    C_old = A @ np.swapaxes(A, 1, 2) + du * np.eye(du)
    # Weights on 3 of 10 samples: the weighted covariance has rank 2 in 8 dimensions.
    kbar = rng.normal(size=(10, t, du))
    costs = np.zeros((10, t))
    costs[3:] = 5.0
    plain = pi2_step(kbar, costs, 1.0, 1e-9)
    damped = pi2_step(kbar, costs, 1.0, 1e-9, C_old=C_old, damping=2.0)

    def conditioning(C):
        w = np.linalg.eigvalsh(C)
        return w[:, 0] / w[:, -1]

    assert (conditioning(plain.C) < 0.05 * conditioning(C_old)).all(), "needs a collapse"
    np.testing.assert_allclose(conditioning(damped.C), conditioning(C_old), rtol=1e-9)
    np.testing.assert_allclose(plain.k, damped.k)
    ratio = damped.C / C_old
    np.testing.assert_allclose(ratio, ratio[:, :1, :1] * np.ones((1, du, du)), rtol=1e-9)
    m = np.einsum("tuv,tvu->t", np.linalg.inv(C_old), plain.C) / du
    np.testing.assert_allclose(ratio[:, 0, 0], np.sqrt(m), rtol=1e-6)
    assert (ratio[:, 0, 0] < 1).all(), "concentrated weights shrink the noise"


def test_damping_one_is_the_maximum_likelihood_scale_and_a_match_is_a_fixed_point():
    C_old = np.tile(np.diag([1.0, 4.0]), (3, 1, 1))
    np.testing.assert_allclose(damp_covariance(C_old, C_old, 2.0), C_old)
    np.testing.assert_allclose(damp_covariance(0.25 * C_old, C_old, 1.0), 0.25 * C_old)
    np.testing.assert_allclose(damp_covariance(0.25 * C_old, C_old, 2.0), 0.5 * C_old)
    with pytest.raises(ValueError, match="damping"):
        damp_covariance(C_old, C_old, 0.0)
    with pytest.raises(ValueError, match="C_old"):
        pi2_step(np.zeros((4, 3, 2)), np.ones((4, 3)), 1.0, 1e-6, damping=2.0)


def test_unbiased_covariance_matches_the_sample_covariance_for_uniform_weights():
    rng = np.random.default_rng(5)
    kbar = rng.normal(size=(6, 4, 3))
    plain = pi2_step(kbar, np.zeros((6, 4)), 1.0, 1e-12)
    unbiased = pi2_step(kbar, np.zeros((6, 4)), 1.0, 1e-12, unbiased=True)
    for t in range(4):
        np.testing.assert_allclose(unbiased.C[t], np.cov(kbar[:, t].T), rtol=1e-9)
    np.testing.assert_allclose(unbiased.C, plain.C * 6 / 5, rtol=1e-9)
    np.testing.assert_allclose(unbiased.k, plain.k)


def test_uninformative_weights_shrink_the_plain_estimate_but_not_the_unbiased_one():
    # Costs independent of the noise: the weights carry no information, so the noise's
    # scale should stay where it was on average; the plain estimate shrinks it.
    rng = np.random.default_rng(6)
    n, t, du, runs = 10, 50, 2, 40
    plain, unbiased = [], []
    for _ in range(runs):
        kbar = rng.normal(size=(n, t, du))
        costs = rng.exponential(size=(n, t))
        plain.append(pi2_step(kbar, costs, 1.0, 1e-12).C)
        unbiased.append(pi2_step(kbar, costs, 1.0, 1e-12, unbiased=True).C)
    scale = lambda Cs: float(np.mean(np.trace(np.stack(Cs), axis1=-2, axis2=-1)) / du)  # noqa: E731
    assert scale(plain) < 0.8
    assert abs(scale(unbiased) - 1.0) < 0.05


def test_about_the_old_mean_uninformative_weights_keep_the_noise_even_when_greedy():
    # Costs independent of the noise, at a bound that binds (1) and one above log N (3,
    # the weights on one sample per step): about the old mean the scale stays at 1 on
    # average; about the new mean the greedy step takes it to the floor.
    rng = np.random.default_rng(7)
    n, t, du, runs = 10, 50, 2, 40
    for epsilon in (1.0, 3.0):
        old, new = [], []
        for _ in range(runs):
            kbar = rng.normal(size=(n, t, du))
            costs = rng.exponential(size=(n, t))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PI2Warning)
                old.append(pi2_step(kbar, costs, epsilon, 1e-12, k_old=np.zeros((t, du))).C)
                new.append(pi2_step(kbar, costs, epsilon, 1e-12).C)
        scale = lambda Cs: float(np.mean(np.trace(np.stack(Cs), axis1=-2, axis2=-1)) / du)  # noqa: E731
        assert abs(scale(old) - 1.0) < 0.1, epsilon
        assert scale(new) < (0.8 if epsilon == 1.0 else 1e-3), epsilon


def test_a_greedy_damped_step_about_the_old_mean_is_set_by_the_samples_not_the_floor():
    # The defect behind the single-instance runs' stuck seeds: with epsilon above log N,
    # the damped step about the new mean shrinks C_old by (floor / variance)^(1/d)
    # whatever the samples were. About the old mean it follows the chosen samples.
    rng = np.random.default_rng(8)
    n, t, du, variance = 10, 6, 7, 3.0
    C_old = np.tile(variance * np.eye(du), (t, 1, 1))
    kbar = rng.normal(scale=np.sqrt(variance), size=(n, t, du))
    costs = rng.exponential(size=(n, t))
    factors = {}
    for floor in (1e-4, 1e-8):
        for about in ("new", "old"):
            k_old = np.zeros((t, du)) if about == "old" else None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PI2Warning)
                step = pi2_step(kbar, costs, 3.0, floor, C_old, damping=4.0, k_old=k_old)
            factors[floor, about] = step.C[:, 0, 0] / variance
    np.testing.assert_allclose(factors[1e-4, "new"], (1e-4 / variance) ** 0.25, rtol=1e-3)
    np.testing.assert_allclose(factors[1e-8, "new"], (1e-8 / variance) ** 0.25, rtol=1e-3)
    np.testing.assert_allclose(factors[1e-4, "old"], factors[1e-8, "old"], rtol=1e-3)
    assert np.ptp(factors[1e-4, "old"]) > 0.05, "each step's factor is its own"
    assert (factors[1e-4, "old"] > 0.3).all()


def test_about_the_old_mean_a_consistent_step_widens_the_noise_along_it():
    # All weight on samples displaced the same way: the covariance about the old mean
    # grows along the displacement (the step the costs ask for), about the new one it
    # shrinks to the samples' own spread.
    rng = np.random.default_rng(9)
    kbar = rng.normal(scale=0.1, size=(10, 3, 2)) + np.array([2.0, 0.0])
    step = pi2_step(kbar, np.zeros((10, 3)), 1.0, 1e-12, k_old=np.zeros((3, 2)))
    assert (step.C[:, 0, 0] > 3.5).all() and (step.C[:, 1, 1] < 0.05).all()
    np.testing.assert_allclose(step.k, pi2_step(kbar, np.zeros((10, 3)), 1.0, 1e-12).k)


def test_the_old_mean_must_match_the_samples_and_excludes_the_unbiased_correction():
    kbar, costs = np.zeros((4, 3, 2)), np.ones((4, 3))
    with pytest.raises(ValueError, match="k_old"):
        pi2_step(kbar, costs, 1.0, 1e-6, k_old=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="unbiased"):
        pi2_step(kbar, costs, 1.0, 1e-6, unbiased=True, k_old=np.zeros((3, 2)))


# -- edge cases an independent implementation found (issue 30) -------------------------


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(3, 30),
    magnitude=st.floats(3, 12),
    eps_fraction=st.floats(0.05, 0.95),
    seed=st.integers(0, 2**31),
)
def test_an_outlier_does_not_stop_the_temperature_reaching_epsilon(
    n, magnitude, eps_fraction, seed
):
    """One cost 1e3-1e12 x the others' range: the others' weights can still reach the
    bound, and the step must reach it (not stop at a too-hot bracket end)."""
    rng = np.random.default_rng(seed)
    S = rng.permutation(np.r_[rng.uniform(0.0, 1.0, n - 1), 10.0**magnitude])[:, None]
    # The greediest weights: all on the best sample (no ties with continuous draws).
    eps = eps_fraction * np.log(n)
    temps = solve_temperatures(S, eps)
    assert not temps.clamped.any()
    assert temps.kl[0] <= eps + 1e-9
    assert temps.kl[0] >= eps - 1e-3
    assert np.isfinite(temps.eta).all() and (temps.eta > 0).all()


def test_the_issue_s_outlier_example_reaches_its_bound():
    temps = solve_temperatures(np.r_[np.arange(9.0), 1e7][:, None], 1.0)
    assert not temps.clamped[0] and temps.kl[0] == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(temps.weights[:3, 0], [0.53, 0.25, 0.12], atol=0.01)


def test_flatness_is_relative_to_the_costs_magnitude():
    real = solve_temperatures((1e8 + 1e-5 * np.arange(10.0))[:, None], 0.5)
    assert real.weights[0, 0] > 0.2 and real.kl[0] == pytest.approx(0.5, abs=1e-3)
    # Differences float64 cannot resolve at 1e8 are no information: uniform weights.
    noise = solve_temperatures((1e8 + 1e-9 * np.arange(10.0))[:, None], 0.5)
    np.testing.assert_allclose(noise.weights[:, 0], 0.1)
    small = solve_temperatures((1e-8 * np.arange(10.0))[:, None], 0.5)  # tiny but real
    assert small.kl[0] == pytest.approx(0.5, abs=1e-3)


def test_costs_whose_range_overflows_are_refused_clearly():
    with pytest.raises(ValueError, match="span more than float64"):
        solve_temperatures(np.array([[1e308], [-1e308]]), 0.5)


def test_an_epsilon_below_the_bisection_s_resolution_is_refused():
    S = np.random.default_rng(0).uniform(0, 1, (10, 3))
    with pytest.raises(ValueError, match="epsilon"):
        solve_temperatures(S, 1e-14)
    assert (solve_temperatures(S, 1e-9).kl <= 1e-9 + 1e-15).all()


@pytest.mark.parametrize(("floor", "damping"), [(np.nan, 0.0), (-1e-6, 0.0), (1e-6, -1.0)])
def test_a_bad_covariance_floor_or_damping_is_refused(floor, damping):
    kbar, costs = np.zeros((4, 5, 2)), np.random.default_rng(0).uniform(size=(4, 5))
    with pytest.raises(ValueError, match=r"cov_floor|damping"):
        pi2_step(kbar, costs, 1.0, floor, np.tile(np.eye(2), (5, 1, 1)), damping)


def test_a_non_finite_cost_is_named_by_its_sample_and_time_step():
    costs = np.ones((4, 6))
    costs[2, 4] = np.nan
    with pytest.raises(ValueError, match="sample 2, time step 4"):
        pi2_step(np.zeros((4, 6, 2)), costs, 1.0, 1e-6)


@given(
    arrays(np.float64, (6, 5), elements=st.floats(0, 1e3)),
    arrays(np.float64, (5,), elements=st.floats(-30, 30)),
)
@settings(max_examples=50, deadline=None)
def test_the_bisections_kl_is_the_weights_kl_to_the_last_bit(S, log_eta):
    from pigps.pi2 import _kl_unclipped, _weights_and_kl

    d = S - S.min(axis=0, keepdims=True)
    _, kl = _weights_and_kl(d, log_eta)
    fast = _kl_unclipped(d, -d, log_eta, np.log(d.shape[0]))
    np.testing.assert_array_equal(np.maximum(fast, 0.0), kl)
