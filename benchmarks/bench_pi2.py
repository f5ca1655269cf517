"""PI² step (N=10, T=100, dU=7): the vectorised dual against a scipy solve per time step.

Run: python -m benchmarks.bench_pi2 [--repeats 20]
Prints the median time of each and their ratio, measured in the same run.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import logsumexp

from benchmarks.timing import median_seconds
from pigps.pi2 import cost_to_go, pi2_step, weighted_moments


def scipy_pi2_step(kbar: np.ndarray, costs: np.ndarray, epsilon: float, floor: float):
    """The baseline: the same dual, one bounded scalar solve per time step."""
    S = cost_to_go(costs)
    n, horizon = S.shape
    weights = np.empty_like(S)
    for t in range(horizon):
        s = S[:, t] - S[:, t].min()

        def dual(log_eta: float, s=s) -> float:
            eta = np.exp(log_eta)
            return eta * epsilon + eta * (logsumexp(-s / eta) - np.log(n))

        log_eta = minimize_scalar(dual, bounds=(-20.0, 20.0), method="bounded").x
        logits = -s / np.exp(log_eta)
        weights[:, t] = np.exp(logits - logsumexp(logits))
    return weighted_moments(kbar, weights, floor)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    N, T, dU = 10, 100, 7
    kbar = rng.normal(size=(N, T, dU))
    costs = rng.uniform(0.0, 10.0, size=(N, T))
    ours = median_seconds(lambda: pi2_step(kbar, costs, 1.0, 1e-6), args.repeats)
    base = median_seconds(lambda: scipy_pi2_step(kbar, costs, 1.0, 1e-6), args.repeats)
    k_ours = pi2_step(kbar, costs, 1.0, 1e-6).k
    k_base, _ = scipy_pi2_step(kbar, costs, 1.0, 1e-6)
    print(f"vectorised PI² step: {ours * 1e3:.2f} ms (median of {args.repeats})")
    print(f"scipy per-step dual: {base * 1e3:.2f} ms")
    print(f"speed-up: {base / ours:.1f}x   max |k difference|: {np.abs(k_ours - k_base).max():.2e}")


if __name__ == "__main__":
    main()
