"""KL-constrained LQR and the dynamics fit, on a linear system with quadratic cost."""

import itertools

import numpy as np
import pytest

from pigps.dynamics import GaussianMixture, LinearDynamics, fit_dynamics, tuples
from pigps.lingauss import LinearGaussianController
from pigps.lqr import (
    QuadraticCost,
    backward,
    expected_cost,
    fit_quadratic_cost,
    forward,
    kl_constrained_step,
)

T, DX, DU = 30, 4, 2
A = np.eye(DX)
A[0, 2] = A[1, 3] = 0.1
B = np.zeros((DX, DU))
B[2, 0] = B[3, 1] = 0.1
F_TRUE = np.hstack([A, B])
X0 = np.array([1.0, -1.0, 0.0, 0.0])


def simulate(ctrl, n, seed, noise_std=0.01):
    rng = np.random.default_rng(seed)
    X = np.zeros((n, T, DX))
    U = np.zeros((n, T, DU))
    x = X0 + 0.05 * rng.standard_normal((n, DX))
    eps = rng.standard_normal((n, T, DU))
    for t in range(T):
        u = ctrl.act(t, x, eps[:, t])
        X[:, t], U[:, t] = x, u
        x = x @ A.T + u @ B.T + noise_std * rng.standard_normal((n, DX))
    return X, U


@pytest.fixture(scope="module")
def problem():
    Q = np.diag([1.0, 1.0, 0.1, 0.1])
    R = 0.01 * np.eye(DU)
    Cm = np.tile(2 * np.block([[Q, np.zeros((DX, DU))], [np.zeros((DU, DX)), R]]), (T, 1, 1))
    cost = QuadraticCost(Cm, np.zeros((T, DX + DU)), np.zeros(T))
    dyn = LinearDynamics(
        np.tile(F_TRUE, (T - 1, 1, 1)),
        np.zeros((T - 1, DX)),
        np.tile(1e-4 * np.eye(DX), (T - 1, 1, 1)),
        X0,
        1e-4 * np.eye(DX),
    )
    old = LinearGaussianController.constant(T, DX, DU, 0.5)
    return dyn, cost, old


def test_step_approaches_the_lqr_optimum_as_the_bound_loosens(problem):
    dyn, cost, old = problem
    optimum = expected_cost(cost, *forward(dyn, backward(dyn, cost, old, 1e-9)))
    costs = [kl_constrained_step(dyn, cost, old, eps).predicted_cost for eps in (0.1, 1, 10, 100)]
    assert all(a > b for a, b in itertools.pairwise(costs))
    assert costs[0] < expected_cost(cost, *forward(dyn, old))
    assert costs[-1] == pytest.approx(optimum, rel=1e-3)


@pytest.mark.parametrize("epsilon", [0.01, 0.1, 1.0])
def test_tight_bound_is_respected_and_nearly_met(problem, epsilon):
    dyn, cost, old = problem
    step = kl_constrained_step(dyn, cost, old, epsilon)
    assert step.kl <= epsilon * (1 + 1e-6)
    assert step.kl >= 0.95 * epsilon


def test_dynamics_fit_recovers_known_linear_dynamics():
    old = LinearGaussianController.constant(T, DX, DU, 0.5)
    X, U = simulate(old, 20, seed=1)
    prior = GaussianMixture(2, seed=0).fit(tuples(X, U))
    dyn = fit_dynamics(X, U, prior)
    assert np.abs(dyn.F - F_TRUE).max() < 0.05
    assert np.abs(dyn.f).max() < 0.05


def test_fit_with_fewer_samples_than_dimensions_stays_finite_and_positive_definite():
    old = LinearGaussianController.constant(T, DX, DU, 0.5)
    X, U = simulate(old, 40, seed=2)
    prior = GaussianMixture(4, seed=0).fit(tuples(X, U))
    few_X, few_U = X[:3], U[:3]  # 3 samples per step, 10-dimensional tuples
    dyn = fit_dynamics(few_X, few_U, prior)
    assert np.isfinite(dyn.F).all() and np.isfinite(dyn.f).all()
    assert (np.linalg.eigvalsh(dyn.cov) > 0).all()
    assert np.abs(dyn.F - F_TRUE).max() < 0.1
    bare = fit_dynamics(few_X, few_U)  # no prior: still finite thanks to the ridge
    assert np.isfinite(bare.F).all() and (np.linalg.eigvalsh(bare.cov) > 0).all()


def test_quadratic_cost_fit_matches_a_quadratic_cost():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(30, 5, DX))
    U = rng.normal(size=(30, 5, DU))
    costs = np.sum(X**2, axis=2) + 0.5 * np.sum(U**2, axis=2) + 2.0
    model = fit_quadratic_cost(X, U, costs, ridge=1e-6)
    np.testing.assert_allclose(np.diag(model.Cm[2]), [2, 2, 2, 2, 1, 1], rtol=0.05)
    np.testing.assert_allclose(model.c0[2], 2.0, atol=0.1)


def _next_state_costs(X, U, Q, R):
    """A cost of the state each step leads to: c_t = x_{t+1}^T Q x_{t+1} + u_t^T R u_t
    (noise-free true dynamics); [N, T-1]."""
    X1 = X[:, :-1] @ A.T + U[:, :-1] @ B.T
    return np.einsum("nti,ij,ntj->nt", X1, Q, X1) + np.einsum(
        "nti,ij,ntj->nt", U[:, :-1], R, U[:, :-1]
    )


def test_a_next_state_cost_folded_through_the_dynamics_predicts_the_cost():
    from pigps.lqr import fit_cost

    rng = np.random.default_rng(4)
    X = rng.normal(size=(40, 6, DX))
    U = rng.normal(size=(40, 6, DU))
    for t in range(5):  # noise-free
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T
    Q, R = np.diag([1.0, 2.0, 0.5, 0.5]), 0.1 * np.eye(DU)
    costs = np.concatenate([_next_state_costs(X, U, Q, R), np.zeros((40, 1))], axis=1)
    dyn = LinearDynamics(
        np.tile(F_TRUE, (5, 1, 1)), np.zeros((5, DX)), np.zeros((5, DX, DX)), X0, np.eye(DX)
    )
    Z = np.concatenate([X, U], axis=2)

    def residual(model):
        predicted = (
            0.5 * np.einsum("nti,tij,ntj->nt", Z, model.Cm, Z)
            + np.einsum("nti,ti->nt", Z, model.cv)
            + model.c0
        )
        return np.abs(predicted - costs)[:, :-1].max()

    folded = fit_cost(X, U, costs, dyn, cost_state="next", ridge=1e-6)
    # The true cost in z is z^T A^T diag(Q, R) A z: state and action coupled through B.
    true = np.block([[A, B], [np.zeros((DU, DX)), np.eye(DU)]])
    H = 2 * np.block([[Q, np.zeros((DX, DU))], [np.zeros((DU, DX)), R]])
    np.testing.assert_allclose(folded.Cm[2], true.T @ H @ true, rtol=1e-3, atol=1e-6)
    assert residual(folded) < 1e-3
    # A diagonal fit in z cannot hold the coupling.
    assert residual(fit_cost(X, U, costs, dyn, ridge=1e-6)) > 0.1
    with pytest.raises(ValueError, match="cost_state"):
        fit_cost(X, U, costs, dyn, cost_state="later")


def test_lqr_optimiser_improves_a_linear_system_and_reports_its_predictions():
    from pigps.local import optimise_local
    from pigps.lqr import lqr_optimiser
    from pigps.samples import SampleBatch
    from pigps.tasks.spec import InstanceSpace, TaskSpec

    spec = TaskSpec("linear", T, DX, DU, DX, InstanceSpace(("a",), [0.0], [1.0]))
    Q = np.diag([1.0, 1.0, 0.1, 0.1])

    def sample(ctrl, it):
        X, U = simulate(ctrl, 10, seed=it)
        costs = np.einsum("nti,ij,ntj->nt", X, Q, X) + 0.01 * np.sum(U**2, axis=2)
        return SampleBatch(X=X, U=U, O=X, costs=costs, success=np.zeros(10, dtype=bool))

    trace: list[dict] = []
    start = LinearGaussianController.constant(T, DX, DU, 0.5)
    _, history = optimise_local(start, sample, lqr_optimiser(1.0, spec, trace=trace), 5)
    assert history[-1].mean_cost < 0.5 * history[0].mean_cost
    assert len(trace) == 5 and trace[0]["predicted_gain"] is None
    assert all(t["predicted_gain"] is not None for t in trace[1:])


def test_the_model_based_step_keeps_its_bound_and_a_short_history_and_pools_steps():
    from pigps.lqr import fit_models, model_based_step
    from pigps.samples import SampleBatch

    Q = np.diag([1.0, 1.0, 0.1, 0.1])
    ctrl = LinearGaussianController.constant(T, DX, DU, 0.5)
    history: list[np.ndarray] = []
    costs_seen = []
    for it in range(4):
        X, U = simulate(ctrl, 10, seed=it)
        costs = np.einsum("nti,ij,ntj->nt", X, Q, X) + 0.01 * np.sum(U**2, axis=2)
        batch = SampleBatch(X=X, U=U, O=X, costs=costs, success=np.zeros(10, dtype=bool))
        costs_seen.append(costs.sum(axis=1).mean())
        step, history, bound = model_based_step(ctrl, batch, costs, history, 0.5, 0, 2, 2, seed=0)
        assert step.kl <= 0.5 + 1e-9 and len(history) == min(it + 1, 2) and bound is None
        assert not np.allclose(step.controller.K, ctrl.K)  # the gains move too
        ctrl = step.controller
    assert costs_seen[-1] < 0.5 * costs_seen[0]
    # A pooled cost model sees a step's neighbours: a cost only at the last step leaks.
    last_only = np.zeros_like(costs)
    last_only[:, -1] = np.sum(X[:, -1] ** 2, axis=1)
    _, alone, _ = fit_models(batch, last_only, [], 2, 2, 0, cost_window=0)
    _, pooled, _ = fit_models(batch, last_only, [], 2, 2, 0, cost_window=2)
    # (alone: only the curvature floor of the clamp, 1e-6 in standardised units)
    assert np.abs(pooled.Cm[T - 3]).max() > 100 * np.abs(alone.Cm[T - 3]).max()
    assert np.abs(pooled.cv[T - 3]).max() > 100 * np.abs(alone.cv[T - 3]).max()


def test_the_bound_grows_after_a_step_as_good_as_predicted_and_shrinks_after_a_bad_one():
    from pigps.lqr import StepBound, adapted_multiplier

    first = StepBound()
    assert adapted_multiplier(first, 3.0) == 1.0  # nothing to compare with yet
    bound = StepBound(multiplier=1.0, previous=10.0, predicted=8.0)  # predicted gain 2
    assert adapted_multiplier(bound, 9.0) == pytest.approx(1.0)  # half of it: kept
    assert adapted_multiplier(bound, 8.0) == 10.0  # all of it: grows, at most 10x
    assert adapted_multiplier(bound, 10.0) == pytest.approx(0.5)  # none: halved
    assert adapted_multiplier(bound, 12.0) == pytest.approx(0.25)  # worse: less still
    assert adapted_multiplier(StepBound(0.2, 10.0, 8.0), 30.0) == 0.1  # floor
    assert adapted_multiplier(StepBound(5.0, 10.0, 8.0), 8.0) == 10.0  # ceiling


def test_an_adapted_step_keeps_the_adapted_bound_and_carries_its_state():
    from pigps.lqr import StepBound, model_based_step
    from pigps.samples import SampleBatch

    Q = np.diag([1.0, 1.0, 0.1, 0.1])
    ctrl = LinearGaussianController.constant(T, DX, DU, 0.5)
    history: list[np.ndarray] = []
    bound = StepBound()
    multipliers = []
    for it in range(4):
        X, U = simulate(ctrl, 10, seed=it)
        costs = np.einsum("nti,ij,ntj->nt", X, Q, X) + 0.01 * np.sum(U**2, axis=2)
        batch = SampleBatch(X=X, U=U, O=X, costs=costs, success=np.zeros(10, dtype=bool))
        step, history, bound = model_based_step(
            ctrl, batch, costs, history, 0.5, 0, 2, 2, seed=0, bound=bound
        )
        assert bound is not None and bound.predicted == step.predicted_cost
        assert step.kl <= 0.5 * bound.multiplier + 1e-9
        multipliers.append(bound.multiplier)
        ctrl = step.controller
    assert multipliers[0] == 1.0 and len(set(multipliers[1:])) > 1  # it moves


def test_linearising_a_linear_policy_recovers_its_gains_and_feedforward():
    from pigps.lqr import linearise_policy

    rng = np.random.default_rng(0)
    K = rng.normal(size=(T, DU, DX))
    k = rng.normal(size=(T, DU))
    C = np.tile(0.1 * np.eye(DU), (T, 1, 1))
    # Gains that change from step to step: a window of 0 needs N > dX samples a step.
    X = rng.normal(size=(40, T, DX))
    actions = np.einsum("tux,ntx->ntu", K, X) + k
    lin = linearise_policy(X, actions, C, window=0, ridge=1e-9)
    np.testing.assert_allclose(lin.K, K, atol=1e-5)
    np.testing.assert_allclose(lin.k, k, atol=1e-5)
    np.testing.assert_array_equal(lin.C, C)
    # One gain for all steps: 6 samples a step suffice once steps are pooled.
    shared = np.broadcast_to(K[0], K.shape)
    X = rng.normal(size=(6, T, DX))
    lin = linearise_policy(X, np.einsum("tux,ntx->ntu", shared, X) + k, C, ridge=1e-9)
    np.testing.assert_allclose(lin.K, shared, atol=1e-5)
    np.testing.assert_allclose(lin.k, k, atol=1e-5)


def test_a_constant_state_column_gets_no_gain():
    from pigps.lqr import linearise_policy

    rng = np.random.default_rng(1)
    X = rng.normal(size=(20, T, DX))
    X[..., 1] = 3.0
    actions = 2.0 * X[..., :DU] + 1.0
    lin = linearise_policy(X, actions, np.tile(np.eye(DU), (T, 1, 1)), ridge=1e-9)
    assert np.all(lin.K[:, :, 1] == 0.0)
    np.testing.assert_allclose(lin.mean_actions(X), actions, atol=1e-5)


def test_a_step_under_a_shared_prior_keeps_its_bound_and_improves():
    from pigps.lqr import shared_prior, step_under_prior
    from pigps.samples import SampleBatch

    Q = np.diag([1.0, 1.0, 0.1, 0.1])
    ctrl = LinearGaussianController.constant(T, DX, DU, 0.5)

    def batch_of(seed, n=5):
        X, U = simulate(ctrl, n, seed=seed)
        costs = np.einsum("nti,ij,ntj->nt", X, Q, X) + 0.01 * np.sum(U**2, axis=2)
        return SampleBatch(X=X, U=U, O=X, costs=costs, success=np.zeros(n, dtype=bool))

    assert shared_prior([], 4, seed=0) is None
    earlier = [tuples(b.X, b.U) for b in (batch_of(10, 20), batch_of(11, 20))]
    prior = shared_prior(earlier, 4, seed=0)
    batch = batch_of(0)
    for p in (None, prior):
        step = step_under_prior(ctrl, batch, batch.costs, p, 0.5, 0, 4, seed=0)
        assert step.kl <= 0.5 + 1e-6
        X, _ = simulate(step.controller, 50, seed=99)
        X0, _ = simulate(ctrl, 50, seed=99)
        cost = lambda X: np.einsum("nti,ij,ntj->n", X, Q, X).mean()  # noqa: E731
        assert cost(X) < 0.8 * cost(X0)


def test_a_declared_next_state_cost_is_carried_back_through_the_dynamics_exactly():
    """One sample, noise-free linear dynamics: the known cost's model, expanded about
    [x_{t+1}; u_t] and folded back, is exact at the sample's own z_t; the costs the
    batch recorded play no part."""
    from pigps.cost_model import CostModel, Distance
    from pigps.lqr import fit_cost

    rng = np.random.default_rng(6)
    X, U = rng.normal(size=(1, 6, DX)), rng.normal(size=(1, 6, DU))
    for t in range(5):
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T
    model = CostModel((Distance(1.5, (0, 1), (2, 3)),), action_weight=0.2)
    dyn = LinearDynamics(
        np.tile(F_TRUE, (5, 1, 1)), np.zeros((5, DX)), np.zeros((5, DX, DX)), X0, np.eye(DX)
    )
    cost = fit_cost(X, U, np.full((1, 6), np.nan), dyn, known=model)
    Z = np.concatenate([X, U], axis=2)[0]
    predicted = (
        0.5 * np.einsum("ti,tij,tj->t", Z, cost.Cm, Z) + np.einsum("ti,ti->t", Z, cost.cv) + cost.c0
    )
    true = model.value(X[:, 1:], U[:, :-1])[0]
    np.testing.assert_allclose(predicted[:-1], true, rtol=1e-10)
    # The last step (no x_T) is the model about [x_{T-1}; u_{T-1}].
    assert predicted[-1] == pytest.approx(model.value(X[:, -1:], U[:, -1:])[0, 0])
