"""The prior GPS local optimiser: fitted linear dynamics and KL-constrained LQR.

Given linear-Gaussian dynamics and a quadratic model of the cost, the step minimises
E[cost]/eta - E[log p_old(u|x)] - H(p) by a backward Riccati pass (so the result is
again a linear-Gaussian controller N(K x + k, C)), with the temperature eta found by a
bisection so that the mean per-step KL(p_new || p_old) under the new trajectory
distribution is epsilon. The bound is adapted between iterations from the predicted
against the actual improvement (Levine & Abbeel 2014).

Shapes: T steps, dX state, dU action, dXU = dX + dU; z = [x; u].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pigps.cost_model import CostModel
from pigps.dynamics import GaussianMixture, LinearDynamics, fit_dynamics, tuples
from pigps.lingauss import LinearGaussianController
from pigps.local import LocalStep
from pigps.samples import SampleBatch
from pigps.tasks.spec import TaskSpec


@dataclass(frozen=True)
class QuadraticCost:
    """l_t(z) ~ 0.5 z^T Cm_t z + cv_t^T z + c0_t.  Cm: [T, dXU, dXU], cv: [T, dXU], c0: [T]."""

    Cm: np.ndarray
    cv: np.ndarray
    c0: np.ndarray


def fit_quadratic_cost(
    X: np.ndarray, U: np.ndarray, costs: np.ndarray, window: int = 0, ridge: float = 1e-2
) -> QuadraticCost:
    """Per step, ridge regression of l on [z, z^2/2] (a diagonal Hessian, clamped convex)
    over the samples of steps t-window..t+window. The task's cost is a black box to us:
    this is the best quadratic model the samples support.
    """
    _N, T, _dX = X.shape
    Z = np.concatenate([X, U], axis=2)
    dXU = Z.shape[2]
    Cm = np.zeros((T, dXU, dXU))
    cv = np.zeros((T, dXU))
    c0 = np.zeros(T)
    for t in range(T):
        lo, hi = max(0, t - window), min(T, t + window + 1)
        z = Z[:, lo:hi].reshape(-1, dXU)
        y = costs[:, lo:hi].reshape(-1)
        mean, std = z.mean(axis=0), z.std(axis=0)
        # A (near-)constant input says nothing about the cost's slope or curvature.
        varied = std > 1e-6 * max(std.max(), 1e-12)
        std = np.where(varied, std, 1.0)
        zs = np.where(varied, (z - mean) / std, 0.0)
        phi = np.concatenate([zs, 0.5 * zs**2], axis=1)
        phi_mean = phi.mean(axis=0)
        A = phi - phi_mean
        coef = np.linalg.solve(A.T @ A + ridge * len(y) * np.eye(A.shape[1]), A.T @ (y - y.mean()))
        g_s = np.where(varied, coef[:dXU], 0.0)
        h_s = np.where(varied, np.maximum(coef[dXU:], 1e-6), 0.0)
        # Back to unscaled z: l = c + g_s.(z-m)/s + 0.5 h_s ((z-m)/s)^2
        h = h_s / std**2
        g = g_s / std - h * mean
        Cm[t] = np.diag(h)
        cv[t] = g
        # The intercept that fits best given the (clamped) slopes and curvatures.
        zt = Z[:, t]
        c0[t] = np.mean(costs[:, t] - 0.5 * np.sum(h * zt**2, axis=1) - zt @ g)
    return QuadraticCost(Cm, cv, c0)


def fold_next_state_cost(
    next_cost: QuadraticCost, last: QuadraticCost, dyn: LinearDynamics
) -> QuadraticCost:
    """A cost model in z_t = [x_t; u_t] from one in w_t = [x_{t+1}; u_t] (a task whose cost
    of step t is of the state the step leads to), through the fitted dynamics
    x_{t+1} = F_t z_t + f_t + noise: w = A z + b, A = [F_t; 0 I], b = [f_t; 0], so
    E[l] = 0.5 z^T A^T H A z + (A^T (H b + g))^T z + 0.5 b^T H b + g^T b + c + 0.5 tr(H_xx cov_t).
    next_cost: [T-1] steps in w; last: the last step's model in z (no x_T was recorded)
    -> [T] steps in z. Through F the curvature couples state and action, which a diagonal
    fit in z cannot.
    """
    T1, dXU, _ = next_cost.Cm.shape
    dX = dyn.F.shape[1]
    Cm = np.empty((T1 + 1, dXU, dXU))
    cv = np.empty((T1 + 1, dXU))
    c0 = np.empty(T1 + 1)
    for t in range(T1):
        A = np.zeros((dXU, dXU))
        A[:dX] = dyn.F[t]
        A[dX:, dX:] = np.eye(dXU - dX)
        b = np.concatenate([dyn.f[t], np.zeros(dXU - dX)])
        H, g = next_cost.Cm[t], next_cost.cv[t]
        Cm[t] = A.T @ H @ A
        cv[t] = A.T @ (H @ b + g)
        noise = 0.5 * np.trace(H[:dX, :dX] @ dyn.cov[t])
        c0[t] = 0.5 * b @ H @ b + g @ b + next_cost.c0[t] + noise
    Cm[T1], cv[T1], c0[T1] = last.Cm[-1], last.cv[-1], last.c0[-1]
    return QuadraticCost(0.5 * (Cm + Cm.transpose(0, 2, 1)), cv, c0)


def fit_cost(
    X: np.ndarray,
    U: np.ndarray,
    costs: np.ndarray,
    dyn: LinearDynamics,
    window: int = 0,
    cost_state: str = "current",
    ridge: float = 1e-2,
    known: CostModel | None = None,
) -> QuadraticCost:
    """The quadratic cost model of costs [N, T] in z_t = [x_t; u_t]. cost_state "current":
    fitted in z_t (`fit_quadratic_cost`); "next": the cost of step t is of x_{t+1} and
    u_t, fitted there and carried back through `dyn` (`fold_next_state_cost`). With a
    `known` cost (the task's `CostModel`), its expansion about the samples instead, of
    the state it declares; `costs`, `window` and `cost_state` then play no part."""
    if known is not None:
        return known_cost(X, U, dyn, known)
    if cost_state == "current":
        return fit_quadratic_cost(X, U, costs, window=window, ridge=ridge)
    if cost_state != "next":
        raise ValueError(f"cost_state must be 'current' or 'next', not {cost_state!r}")
    ahead = fit_quadratic_cost(X[:, 1:], U[:, :-1], costs[:, :-1], window=window, ridge=ridge)
    # The last step has no x_T: its model stays in z, fitted to the steps its window pools.
    tail = slice(-(window + 1), None)
    last = fit_quadratic_cost(X[:, tail], U[:, tail], costs[:, tail], window=window, ridge=ridge)
    return fold_next_state_cost(ahead, last, dyn)


def known_cost(
    X: np.ndarray, U: np.ndarray, dyn: LinearDynamics, model: CostModel
) -> QuadraticCost:
    """The task's own cost (`CostModel.expand`) about the samples X [N, T, dX], U [N, T,
    dU], in z_t. Of the next state: expanded at [x_{t+1}; u_t] and carried back through
    `dyn`; the last step, whose x_T was not recorded, about [x_{T-1}; u_{T-1}]."""
    if model.state == "current":
        return QuadraticCost(*model.expand(X, U))
    ahead = QuadraticCost(*model.expand(X[:, 1:], U[:, :-1]))
    last = QuadraticCost(*model.expand(X[:, -1:], U[:, -1:]))
    return fold_next_state_cost(ahead, last, dyn)


def forward(dyn: LinearDynamics, ctrl: LinearGaussianController) -> tuple[np.ndarray, np.ndarray]:
    """The trajectory distribution: mu [T, dXU], sigma [T, dXU, dXU]."""
    T, dU, dX = ctrl.K.shape
    mu = np.empty((T, dX + dU))
    sigma = np.empty((T, dX + dU, dX + dU))
    m, S = dyn.x0_mean, dyn.x0_cov
    for t in range(T):
        K = ctrl.K[t]
        mu[t] = np.concatenate([m, K @ m + ctrl.k[t]])
        SK = S @ K.T
        sigma[t, :dX, :dX], sigma[t, :dX, dX:] = S, SK
        sigma[t, dX:, :dX], sigma[t, dX:, dX:] = SK.T, K @ SK + ctrl.C[t]
        if t < T - 1:
            m = dyn.F[t] @ mu[t] + dyn.f[t]
            S = dyn.F[t] @ sigma[t] @ dyn.F[t].T + dyn.cov[t]
            S = 0.5 * (S + S.T)
    return mu, sigma


def expected_cost(cost: QuadraticCost, mu: np.ndarray, sigma: np.ndarray) -> float:
    quad = 0.5 * np.einsum("tij,tji->t", cost.Cm, sigma) + 0.5 * np.einsum(
        "ti,tij,tj->t", mu, cost.Cm, mu
    )
    return float(np.sum(quad + np.einsum("ti,ti->t", cost.cv, mu) + cost.c0))


def expected_kl(
    new: LinearGaussianController,
    old: LinearGaussianController,
    mu: np.ndarray,
    sigma: np.ndarray,
) -> np.ndarray:
    """E_x[KL(new(u|x) || old(u|x))] per step under x ~ N(mu_x, Sigma_x): [T]."""
    _T, dU, dX = new.K.shape
    P = np.linalg.inv(old.C)
    D = new.K - old.K
    d = new.k - old.k
    mx, Sx = mu[:, :dX], sigma[:, :dX, :dX]
    mean_diff = np.einsum("tux,tx->tu", D, mx) + d
    maha = np.einsum("tu,tuv,tv->t", mean_diff, P, mean_diff)
    spread = np.einsum("txy,tyx->t", D.transpose(0, 2, 1) @ (P @ D), Sx)  # tr(D^T P D Sx)
    trace = np.einsum("tij,tji->t", P, new.C)
    logdet = np.linalg.slogdet(old.C)[1] - np.linalg.slogdet(new.C)[1]
    return np.maximum(0.5 * (trace + maha + spread - dU + logdet), 0.0)


def _old_terms(old: LinearGaussianController) -> tuple[np.ndarray, np.ndarray]:
    """-log p_old(u|x) = 0.5 z^T A_t z + a_t^T z + const in z = [x; u], with P = C^-1:
    A [T, dXU, dXU] = [[K^T P K, -K^T P], [-P K, P]], a [T, dXU] = [K^T P k, -P k].
    Returns (A, a): what `backward` adds to the cost's terms at every temperature."""
    P = np.linalg.inv(old.C)
    A = np.stack(
        [
            np.block([[Ko.T @ Pt @ Ko, -Ko.T @ Pt], [-Pt @ Ko, Pt]])
            for Ko, Pt in zip(old.K, P, strict=True)
        ]
    )
    b = np.stack(
        [
            np.concatenate([Ko.T @ Pt @ ko, -Pt @ ko])
            for Ko, ko, Pt in zip(old.K, old.k, P, strict=True)
        ]
    )
    return A, b


def backward(
    dyn: LinearDynamics,
    cost: QuadraticCost,
    old: LinearGaussianController,
    eta: float,
    reg: float = 1e-8,
    old_terms: tuple[np.ndarray, np.ndarray] | None = None,
) -> LinearGaussianController:
    """The controller minimising E[cost]/eta - E[log p_old] - H under the dynamics.
    old_terms: `_old_terms(old)`, if already computed (they do not depend on eta)."""
    T, dU, dX = old.K.shape
    A, b = _old_terms(old) if old_terms is None else old_terms
    Vxx = np.zeros((dX, dX))
    Vx = np.zeros(dX)
    K = np.empty_like(old.K)
    k = np.empty_like(old.k)
    C = np.empty_like(old.C)
    for t in reversed(range(T)):
        Q = cost.Cm[t] / eta + A[t]
        q = cost.cv[t] / eta + b[t]
        if t < T - 1:
            F, f = dyn.F[t], dyn.f[t]
            Q = Q + F.T @ Vxx @ F
            q = q + F.T @ (Vx + Vxx @ f)
        Q = 0.5 * (Q + Q.T)
        Quu = Q[dX:, dX:] + reg * np.eye(dU)
        L = np.linalg.cholesky(Quu)
        inv = np.linalg.solve(L.T, np.linalg.solve(L, np.eye(dU)))
        K[t] = -inv @ Q[dX:, :dX]
        k[t] = -inv @ q[dX:]
        C[t] = 0.5 * (inv + inv.T)
        Vxx = Q[:dX, :dX] + Q[:dX, dX:] @ K[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
        Vx = q[:dX] + Q[:dX, dX:] @ k[t]
    return LinearGaussianController(K=K, k=k, C=C)


@dataclass(frozen=True)
class LQRStep:
    controller: LinearGaussianController
    eta: float
    kl: float  # mean per-step KL to the old controller (predicted under the model)
    predicted_cost: float


def kl_constrained_step(
    dyn: LinearDynamics,
    cost: QuadraticCost,
    old: LinearGaussianController,
    epsilon: float,
    log_eta_range: tuple[float, float] = (-12.0, 30.0),
    steps: int = 50,
) -> LQRStep:
    """Bisection on log eta (KL falls as eta grows) to the largest step within epsilon."""
    lo, hi = log_eta_range  # lo: greedy (KL large), hi: conservative (KL ~ 0)

    terms = _old_terms(old)

    def solve(log_eta: float) -> tuple[LinearGaussianController, float, np.ndarray, np.ndarray]:
        ctrl = backward(dyn, cost, old, float(np.exp(log_eta)), old_terms=terms)
        mu, sigma = forward(dyn, ctrl)
        return ctrl, float(expected_kl(ctrl, old, mu, sigma).mean()), mu, sigma

    best = solve(hi)
    if best[1] > epsilon:  # even the most conservative step breaks the bound
        ctrl, kl, mu, sigma = best
        return LQRStep(ctrl, float(np.exp(hi)), kl, expected_cost(cost, mu, sigma))
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        try:
            candidate = solve(mid)
        except np.linalg.LinAlgError:
            lo = mid
            continue
        if candidate[1] > epsilon:
            lo = mid
        else:
            hi, best = mid, candidate
    ctrl, kl, mu, sigma = best
    return LQRStep(ctrl, float(np.exp(hi)), kl, expected_cost(cost, mu, sigma))


def fit_models(
    batch: SampleBatch,
    costs: np.ndarray,
    history: Sequence[np.ndarray],
    prior_batches: int,
    components: int,
    seed: int,
    cost_window: int = 0,
    prior: GaussianMixture | None = None,
    cost_state: str = "current",
    known: CostModel | None = None,
) -> tuple[LinearDynamics, QuadraticCost, list[np.ndarray]]:
    """The linear dynamics (under a GMM prior fitted to this batch's and the earlier
    `history`'s tuples, the last `prior_batches` batches, or under `prior` if one is
    given) and the quadratic cost model of `costs` [N, T] (`fit_cost`, of `cost_state`
    "current" or "next"; with a `known` cost, its expansion). history: each earlier batch's
    `tuples`, oldest first -> (dynamics, cost, the history with this batch's tuples, at
    most `prior_batches` long)."""
    history = [*history, tuples(batch.X, batch.U)][-prior_batches:]
    if prior is None:
        prior = GaussianMixture(components, seed=seed).fit(np.concatenate(history))
    dyn = fit_dynamics(batch.X, batch.U, prior)
    cost = fit_cost(batch.X, batch.U, costs, dyn, cost_window, cost_state, known=known)
    return dyn, cost, history


def linearise_policy(
    X: np.ndarray, actions: np.ndarray, C: np.ndarray, window: int = 2, ridge: float = 1e-3
) -> LinearGaussianController:
    """The linear-Gaussian controller N(K_t x + k_t, C_t) nearest, in least squares, to a
    nonlinear policy whose mean actions at the sampled states X [N, T, dX] are `actions`
    [N, T, dU]; C: [T, dU, dU]. Per step, a ridge regression (in standardised states) over
    the samples of steps t-window..t+window, each step's samples about their own means
    (so the slopes come from the spread within a step, whatever the steps' feedforward):
    N samples alone rarely outnumber dX. k_t then matches step t's own mean action at its
    mean state. A state column that did not vary gets no gain: the samples say nothing of
    the policy along it.
    """
    _N, T, dX = X.shape
    dU = actions.shape[2]
    Xc = X - X.mean(axis=0)
    Ac = actions - actions.mean(axis=0)
    K = np.zeros((T, dU, dX))
    k = np.zeros((T, dU))
    for t in range(T):
        lo, hi = max(0, t - window), min(T, t + window + 1)
        x = Xc[:, lo:hi].reshape(-1, dX)
        y = Ac[:, lo:hi].reshape(-1, dU)
        std = np.sqrt(np.mean(x**2, axis=0))
        varied = std > 1e-6 * max(std.max(), 1e-12)
        scale = np.where(varied, std, 1.0)
        xs = np.where(varied, x / scale, 0.0)
        coef = np.linalg.solve(xs.T @ xs + ridge * len(x) * np.eye(dX), xs.T @ y)  # [dX, dU]
        K[t] = np.where(varied[:, None], coef / scale[:, None], 0.0).T
        k[t] = (actions[:, t] - X[:, t] @ K[t].T).mean(axis=0)
    return LinearGaussianController(K=K, k=k, C=C)


def shared_prior(
    earlier: Sequence[np.ndarray], components: int, seed: int
) -> GaussianMixture | None:
    """The dynamics prior of instances that have no history of their own (sampled from the
    global policy, each once): a GMM fitted to `earlier` iterations' tuples (each
    [M, dX + dU + dX], all their instances'); None if there are none yet."""
    if not earlier:
        return None
    return GaussianMixture(components, seed=seed).fit(np.concatenate(earlier))


def step_under_prior(
    controller: LinearGaussianController,
    batch: SampleBatch,
    costs: np.ndarray,
    prior: GaussianMixture | None,
    epsilon: float,
    cost_window: int,
    components: int,
    seed: int,
    bisection_steps: int = 20,
    cost_state: str = "current",
    known: CostModel | None = None,
) -> LQRStep:
    """A KL-constrained LQR step of at most `epsilon` from `controller`, which sampled
    `batch` (costs [N, T]), under dynamics fitted with `prior` (`shared_prior`); without
    one, with a prior fitted to this batch's own tuples."""
    dyn, cost, _ = fit_models(
        batch, costs, [], 1, components, seed, cost_window, prior, cost_state, known
    )
    return kl_constrained_step(dyn, cost, controller, epsilon, steps=bisection_steps)


@dataclass(frozen=True)
class StepBound:
    """An instance's adapted KL bound (Levine & Abbeel 2014): epsilon x `multiplier`.
    previous: the models' cost of the controller sampled before; predicted: what they
    predicted for its successor (None before the first step)."""

    multiplier: float = 1.0
    previous: float | None = None
    predicted: float | None = None

    def gains(self, current: float) -> tuple[float, float] | None:
        """(predicted, realised) improvement of the last step, `current` being the new
        models' cost of the controller it made; None before the first step."""
        if self.predicted is None or self.previous is None:
            return None
        return self.previous - self.predicted, self.previous - current


def adapted_multiplier(bound: StepBound, current: float) -> float:
    """The bound's multiplier after comparing the last step's predicted improvement with
    the one realised: `current` is the new models' cost of the controller that step made.
    A step that realised half its predicted gain keeps it, one that realised more grows
    it, one that realised nothing halves it and a worse one shrinks it further; each
    change is at most 10x either way, the multiplier stays in [0.1, 10]."""
    gains = bound.gains(current)
    if gains is None:
        return bound.multiplier
    predicted_gain, actual_gain = gains
    change = np.clip(predicted_gain / (2.0 * max(1e-4, predicted_gain - actual_gain)), 0.1, 10.0)
    return float(np.clip(bound.multiplier * change, 0.1, 10.0))


def model_based_step(
    controller: LinearGaussianController,
    batch: SampleBatch,
    costs: np.ndarray,
    history: Sequence[np.ndarray],
    epsilon: float,
    cost_window: int,
    prior_batches: int,
    components: int,
    seed: int,
    bisection_steps: int = 20,
    bound: StepBound | None = None,
    prior: GaussianMixture | None = None,
    cost_state: str = "current",
    known: CostModel | None = None,
) -> tuple[LQRStep, list[np.ndarray], StepBound | None]:
    """One local step of the earlier GPS: fit the models (`fit_models`) to the samples
    `batch` of `controller` with costs [N, T], then a KL-constrained LQR step of at most
    `epsilon` from `controller` -> (the step, the instance's new history, its new bound).
    Unlike a PI² step it changes the feedback gains K as well. With `bound` (the
    instance's `StepBound`) the step's bound is epsilon x its adapted multiplier;
    without, it is epsilon and the bound returned is None. With `prior` (`shared_prior`)
    the dynamics are fitted under it instead of under a mixture of `history`, which is
    still extended. `cost_state`, `known`: `fit_cost`'s.
    """
    dyn, cost, history = fit_models(
        batch,
        costs,
        history,
        prior_batches,
        components,
        seed,
        cost_window,
        prior,
        cost_state,
        known,
    )
    if bound is None:
        step = kl_constrained_step(dyn, cost, controller, epsilon, steps=bisection_steps)
        return step, history, None
    current = expected_cost(cost, *forward(dyn, controller))
    multiplier = adapted_multiplier(bound, current)
    step = kl_constrained_step(dyn, cost, controller, epsilon * multiplier, steps=bisection_steps)
    return step, history, StepBound(multiplier, current, step.predicted_cost)


@dataclass
class _LQRState:
    history: list[np.ndarray] = field(default_factory=list)
    bound: StepBound = field(default_factory=StepBound)


def lqr_optimiser(
    epsilon: float,
    spec: TaskSpec,
    prior_iterations: int = 3,
    components: int = 4,
    seed: int = 0,
    trace: list[dict] | None = None,
) -> LocalStep:
    """A `LocalStep` for `pigps.local.optimise_local`: fit, then one KL-constrained LQR step.

    `trace`, if given, receives per step the bound multiplier and the model's predicted
    against the actual improvement of the last step (what the adaptation reacts to).
    """
    state = _LQRState()

    def step(controller: LinearGaussianController, batch: SampleBatch) -> LinearGaussianController:
        dyn, cost, state.history = fit_models(
            batch, batch.costs, state.history, prior_iterations, components, seed
        )
        current = expected_cost(cost, *forward(dyn, controller))
        predicted_gain, actual_gain = state.bound.gains(current) or (None, None)
        multiplier = adapted_multiplier(state.bound, current)
        result = kl_constrained_step(dyn, cost, controller, epsilon * multiplier)
        if trace is not None:
            trace.append(
                {
                    "multiplier": multiplier,
                    "predicted_gain": predicted_gain,
                    "actual_gain": actual_gain,
                    "kl": result.kl,
                }
            )
        state.bound = StepBound(multiplier, current, result.predicted_cost)
        return result.controller

    return step
