"""PI² with a per-time-step KL-constrained temperature (paper III-B, IV-A).

Everything here is a pure function of arrays. Shapes use N samples, T time steps,
dU action dimensions.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

# Bracket of the bisection, in units of the per-step cost range (costs are shifted and
# scaled to [0, 1] first, so the bracket is independent of the cost's magnitude).
_LOG_ETA_LO = np.log(1e-6)
_LOG_ETA_HI = np.log(1e6)
_BISECTION_STEPS = 36  # bracket width 27.6 / 2**36: ~4e-10 in log eta
_LOG_ETA_TOL = 27.6 / 2**36  # the same resolution where the bracket must be wider
# Below the bracket's end, eta = (smallest positive cost gap) x e^-40: the next sample's
# weight is then e^-40 of the best's, as greedy as float64 tells apart.
_GREEDY_LOGIT = 40.0
_LOG_ETA_MIN = np.log(1e-300)
MIN_EPSILON = 1e-10  # below, the bisection's resolution no longer keeps KL <= epsilon
_FLAT = 64 * np.finfo(np.float64).eps  # cost differences this small relative to the costs


class PI2Warning(UserWarning):
    """The KL bound cannot bind: the update is as greedy as the bracket allows."""


@dataclass(frozen=True)
class Temperatures:
    """Solution of the dual at every time step.

    eta: [T] temperatures, positive and finite.
    weights: [N, T] sample probabilities P_it; each column sums to one.
    kl: [T] achieved KL(P_t || uniform), the sample estimate of KL(new || old).
    clamped: [T] True where epsilon was not reachable and eta sits at the bracket's end.
    """

    eta: np.ndarray
    weights: np.ndarray
    kl: np.ndarray
    clamped: np.ndarray


@dataclass(frozen=True)
class PI2Result:
    """One PI² step on one instance.

    k: [T, dU] new feedforward terms.
    C: [T, dU, dU] new covariances (floored).
    temperatures: the dual's solution that produced the weights.
    """

    k: np.ndarray
    C: np.ndarray
    temperatures: Temperatures


def cost_to_go(costs: np.ndarray) -> np.ndarray:
    """S_it = sum_{j >= t} l_ij.  costs: [N, T] -> [N, T]."""
    costs = np.asarray(costs, dtype=np.float64)
    return np.flip(np.cumsum(np.flip(costs, axis=-1), axis=-1), axis=-1)


def _check_finite(values: np.ndarray, what: str) -> None:
    """ValueError naming the first non-finite value's sample and time step."""
    bad = ~np.isfinite(values)
    if bad.any():
        i, t = np.argwhere(bad)[0]
        raise ValueError(
            f"{what} must be finite: {int(bad.sum())} non-finite values "
            f"(first at sample {i}, time step {t})"
        )


def _check_costs(S: np.ndarray) -> None:
    if S.ndim != 2:
        raise ValueError(f"cost-to-go must be [N, T], got shape {S.shape}")
    if S.shape[0] < 2:
        raise ValueError(f"PI² needs at least 2 samples, got {S.shape[0]}")
    _check_finite(S, "cost-to-go values")


def _weights_and_kl(d: np.ndarray, log_eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d: [N, T] shifted costs with a zero in every column, log_eta: [T] -> weights, kl [T].

    Because min_i d_it = 0, the largest logit is exactly 0: exp cannot overflow and
    Z_t = sum_i exp(-d_it/eta_t) >= 1, so no max-shift is needed. With w = e / Z,
    KL(w || uniform) = log N - E_w[d]/eta - log Z.
    """
    inv_eta = np.exp(-log_eta)
    e = np.exp(-d * inv_eta)
    Z = e.sum(axis=0)
    w = e / Z
    kl = np.log(d.shape[0]) - inv_eta * np.sum(w * d, axis=0) - np.log(Z)
    return w, np.maximum(kl, 0.0)


def solve_temperatures(S: np.ndarray, epsilon: float) -> Temperatures:
    """Minimise g(eta_t) = eta_t*eps + eta_t*log mean_i exp(-S_it/eta_t) for all t at once.

    g'(eta) = eps - KL(P_t || uniform), and that KL falls monotonically in eta, so the
    optimum is the eta at which the weights' KL equals epsilon. A vectorised bisection
    on log eta finds it, keeping the side whose KL is <= epsilon, so the returned
    weights never exceed the bound. Where the bracket's low end is not greedy enough
    (a cost outlier squeezes the others into a sliver of the range) that column's
    bracket is lowered until the greediest weights exceed epsilon; `clamped` is then
    True only where epsilon is beyond any weights' reach (log N less the log of the
    number of samples tied at the lowest cost). A step whose costs differ by no more
    than float64 resolves at their magnitude is flat: uniform weights.

    S: [N, T] cost-to-go; epsilon >= MIN_EPSILON. ValueError on non-finite costs, costs
    whose range overflows float64, or an epsilon out of range.
    """
    S = np.asarray(S, dtype=np.float64)
    _check_costs(S)
    if not (np.isfinite(epsilon) and epsilon >= MIN_EPSILON):
        raise ValueError(f"epsilon must be finite and >= {MIN_EPSILON:g}, got {epsilon}")
    n, horizon = S.shape
    if epsilon >= np.log(n):
        warnings.warn(
            f"epsilon={epsilon:.3g} >= log N={np.log(n):.3g}: a sample-based KL can never "
            "reach it, so the bound does not bind and the update is nearly greedy",
            PI2Warning,
            stacklevel=2,
        )

    with np.errstate(over="ignore"):
        d = S - S.min(axis=0, keepdims=True)
    if not np.isfinite(d).all():
        t = int(np.argwhere(~np.isfinite(d))[0][1])
        raise ValueError(
            f"the cost-to-go values of time step {t} span more than float64 holds "
            f"({S[:, t].min():.3g} to {S[:, t].max():.3g})"
        )
    scale = d.max(axis=0)
    flat = scale <= _FLAT * np.abs(S).max(axis=0)
    d = d / np.where(flat, 1.0, scale)[None, :]
    d[:, flat] = 0.0

    lo = np.full(horizon, _LOG_ETA_LO)  # KL(lo) >= eps unless clamped
    hi = np.full(horizon, _LOG_ETA_HI)  # KL(hi) <= eps
    _, kl_lo = _weights_and_kl(d, lo)
    clamped = (kl_lo <= epsilon) & ~flat
    log_eta = np.where(clamped, _LOG_ETA_LO, _bisect(d, lo, hi, epsilon, _BISECTION_STEPS))
    if clamped.any():  # a greedier bracket for these columns alone; the others are as before
        cols = np.flatnonzero(clamped)
        sub = d[:, cols]
        gap = np.where(sub > 0, sub, np.inf).min(axis=0)  # the smallest positive gap
        deep = np.log(np.where(np.isfinite(gap), gap, 1.0)) - np.log(_GREEDY_LOGIT)
        # Not below 1e-300 (in units of the range): 1/eta must stay finite, and gaps
        # smaller than that are ties in all but name.
        deep = np.clip(deep, _LOG_ETA_MIN, _LOG_ETA_LO)
        _, kl_deep = _weights_and_kl(sub, deep)
        reachable = kl_deep > epsilon
        if reachable.any():
            r = cols[reachable]
            width = float(np.max(_LOG_ETA_HI - deep[reachable]))
            steps = int(np.ceil(np.log2(width / _LOG_ETA_TOL)))
            log_eta[r] = _bisect(d[:, r], deep[reachable], hi[r], epsilon, steps)
            clamped[r] = False
        log_eta[cols[~reachable]] = deep[~reachable]
    weights, kl = _weights_and_kl(d, log_eta)
    eta = np.exp(log_eta) * np.where(flat, 1.0, scale)
    return Temperatures(eta=eta, weights=weights, kl=kl, clamped=clamped)


def _bisect(
    d: np.ndarray, lo: np.ndarray, hi: np.ndarray, epsilon: float, steps: int
) -> np.ndarray:
    """log eta per column with KL <= epsilon, within the bracket [lo, hi] ([T] each)
    where KL(lo) > epsilon >= KL(hi): the high side of the final bracket."""
    neg_d, log_n = -d, np.log(d.shape[0])
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        above = _kl_unclipped(d, neg_d, mid, log_n) > epsilon
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    return hi


def _kl_unclipped(
    d: np.ndarray, neg_d: np.ndarray, log_eta: np.ndarray, log_n: np.ndarray
) -> np.ndarray:
    """`_weights_and_kl`'s kl before its clip at 0, the same floats, in one buffer: the
    bisection's inner loop, which only compares it with epsilon > 0. neg_d: -d."""
    inv_eta = np.exp(-log_eta)
    e = np.multiply(neg_d, inv_eta)
    np.exp(e, out=e)
    Z = e.sum(axis=0)
    np.divide(e, Z, out=e)
    np.multiply(e, d, out=e)
    return log_n - inv_eta * np.sum(e, axis=0) - np.log(Z)


def floor_covariance(C: np.ndarray, floor: float) -> np.ndarray:
    """Raise every eigenvalue to at least `floor` so exploration never collapses.

    C: [..., d, d] symmetric -> [..., d, d] symmetric positive definite.
    """
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    w, V = np.linalg.eigh(C)
    w = np.maximum(w, floor)
    return np.einsum("...ij,...j,...kj->...ik", V, w, V)


# Largest factor the unbiased estimate may inflate a covariance by (weights near one-hot).
_MAX_UNBIAS = 1e3


def weighted_moments(
    kbar: np.ndarray,
    weights: np.ndarray,
    cov_floor: float,
    unbiased: bool = False,
    about: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean and covariance of the sampled feedforward controls.

    kbar: [N, T, dU], weights: [N, T] (columns sum to one) -> k: [T, dU], C: [T, dU, dU].
    unbiased: divide C by 1 - sum_i w_it^2. The plain weighted covariance of samples from
    C_old has expectation (1 - sum w^2) C_old even when the weights carry no information
    (N/(N-1) for uniform weights; ~0.7 for N = 10 at a KL bound of 1), so repeated
    updates shrink the noise whatever the costs say.
    about: [T, dU] the mean the samples were drawn about; C is then taken about it, not
    about the new mean (PI²-CMA, Stulp and Sigaud 2012, as CMA-ES's rank-mu update).
    Weights that carry no information then leave E[C] = C_old however concentrated they
    are, and a greedy step (weights on one sample) keeps the spread of the step it took
    instead of collapsing to the floor. Incompatible with `unbiased`.
    """
    k = np.einsum("nt,ntu->tu", weights, kbar)
    if about is not None and unbiased:
        raise ValueError("the covariance about the old mean is unbiased already")
    diff = kbar - (k if about is None else np.asarray(about, dtype=np.float64))[None]
    C = np.einsum("nt,ntu,ntv->tuv", weights, diff, diff)
    if unbiased:
        C = C / np.maximum(1.0 - np.sum(weights**2, axis=0), 1.0 / _MAX_UNBIAS)[:, None, None]
    return k, floor_covariance(C, cov_floor)


def damp_covariance(C_ml: np.ndarray, C_old: np.ndarray, damping: float) -> np.ndarray:
    """Keep the old covariance's shape and shrink (or grow) it by a damped scalar.

    C_new_t = m_t^(1/damping) C_old_t with m_t = tr(C_old_t^-1 C_ml_t) / dU, the
    maximum-likelihood scale of C_old_t for the weighted samples. A weighted covariance
    of N samples concentrated on a few of them is rank-deficient when those few are
    fewer than dU: taken as it is, it stops exploring in the missing directions and
    its inverse (the supervised fit's precision) is meaningless there. The damped
    scale keeps every direction explored and shrinks the noise gradually (damping > 1
    slows the shrinking; the reference implementation uses 2).
    C_ml, C_old: [T, dU, dU] -> [T, dU, dU].
    """
    if not damping > 0:
        raise ValueError(f"damping must be positive, got {damping}")
    dU = C_old.shape[-1]
    m = np.einsum("tuv,tvu->t", np.linalg.inv(C_old), C_ml) / dU
    return np.maximum(m, 1e-300)[:, None, None] ** (1.0 / damping) * C_old


def pi2_step(
    kbar: np.ndarray,
    costs: np.ndarray,
    epsilon: float,
    cov_floor: float,
    C_old: np.ndarray | None = None,
    damping: float = 0.0,
    unbiased: bool = False,
    k_old: np.ndarray | None = None,
) -> PI2Result:
    """One KL-constrained PI² update of the feedforward terms and covariances.

    kbar: [N, T, dU] sampled feedforward controls (u - K x for a local controller,
        u - mean of the global policy when the old policy is the global one).
    costs: [N, T] per-step costs l_it (already augmented by any KL penalty).
    C_old: [T, dU, dU] the sampling covariances; with damping > 0 the new covariance
        is C_old scaled (`damp_covariance`), with damping 0 the weighted
        maximum-likelihood estimate, floored at cov_floor.
    unbiased: correct the weighted covariance for the weights' concentration
        (`weighted_moments`) before damping.
    k_old: [T, dU] the mean kbar was sampled about; given, the covariance is taken about
        it instead of the new mean (`weighted_moments`' `about`).
    """
    kbar = np.asarray(kbar, dtype=np.float64)
    costs = np.asarray(costs, dtype=np.float64)
    if kbar.ndim != 3 or kbar.shape[:2] != costs.shape:
        raise ValueError(f"kbar [N, T, dU] {kbar.shape} does not match costs [N, T] {costs.shape}")
    if not np.isfinite(kbar).all():
        raise ValueError("sampled controls must be finite")
    _check_finite(costs, "costs")  # named where they are bad, before the cost-to-go smears them
    if not (np.isfinite(cov_floor) and cov_floor >= 0):
        raise ValueError(f"cov_floor must be finite and >= 0, got {cov_floor}")
    if not (np.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping must be finite and >= 0, got {damping}")
    if k_old is not None and np.shape(k_old) != kbar.shape[1:]:
        raise ValueError(f"k_old {np.shape(k_old)} does not match kbar's [T, dU] {kbar.shape[1:]}")
    temps = solve_temperatures(cost_to_go(costs), epsilon)
    k, C = weighted_moments(kbar, temps.weights, cov_floor, unbiased, k_old)
    if damping > 0:
        if C_old is None or C_old.shape != C.shape:
            raise ValueError(f"covariance damping needs C_old of shape {C.shape}")
        C = floor_covariance(damp_covariance(C, C_old, damping), cov_floor)
    return PI2Result(k=k, C=C, temperatures=temps)
