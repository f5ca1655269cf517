"""Paper V-B (Simulation): PI-GPS vs PI-GPS-W vs REPS on the 2-D point mass.

Each method is tuned by a small grid search (KL bound x learning rate), every grid
point run on several seeds, 30 samples per iteration on a single instance. The
figures pick, per method, the grid point with the lowest mean cost at the last
iteration, and the one with the lowest mean cost over all iterations.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lab import reports
from lab.progress import ExperimentProgress
from pigps.config import AlgorithmConfig, PolicyConfig
from pigps.driver import evaluate_policy, train_in_process
from pigps.mdgps import MDGPS
from pigps.tasks.pointmass import PointMass

METHODS = {"pigps": "PI-GPS", "pigps_w": "PI-GPS-W", "reps": "REPS"}
EPSILONS = (0.5, 1.0, 2.0)
LEARNING_RATES = (1e-3, 3e-3)
# The paper's 2 x 40 ReLU network, and its control: a linear policy (no hidden layer).
POLICIES = {"network": (40, 40), "linear": ()}
# The reference implementation's point-mass PI-GPS example (cbfinn/gps): exploration noise
# smoothed over time with a Gaussian filter of 3 steps, the PI² covariance damped by 2.
NOISE_SMOOTHING = 3.0
COVARIANCE_DAMPING = 2.0


@dataclass(frozen=True)
class RunSpec:
    method: str
    epsilon: float
    lr: float
    seed: int
    iterations: int
    samples: int
    fit_steps: int
    policy: str = "network"
    noise_smoothing: float = NOISE_SMOOTHING
    covariance_damping: float = COVARIANCE_DAMPING


def _config(spec: RunSpec) -> AlgorithmConfig:
    return AlgorithmConfig(
        method=spec.method,
        epsilon=spec.epsilon,
        n_samples=spec.samples,
        init_iterations=0,
        iterations=spec.iterations,
        after_init="global_fixed",
        seed=spec.seed,
        noise_smoothing=spec.noise_smoothing,
        covariance_damping=spec.covariance_damping,
        policy=PolicyConfig(hidden=POLICIES[spec.policy], steps=spec.fit_steps, lr_global=spec.lr),
    )


def run_one(spec: RunSpec) -> dict:
    """One training run; per iteration the mean sample cost, the noiseless policy's cost
    and the share of the distance to its targets that the fit closed."""
    import torch

    torch.set_num_threads(1)
    sim = PointMass()
    goal = sim.spec.instances.center[None]
    algo = MDGPS(_config(spec), sim.spec, goal, [sim.initial_controller(1.0)])
    policy_costs: list[float] = []

    def after(_report) -> None:
        policy_costs.append(float(evaluate_policy(sim, algo.policy, goal)[1][0]))

    reports = train_in_process(algo, sim, on_iteration=after)
    return {
        "spec": asdict(spec),
        "sample_cost": [r.mean_cost for r in reports],
        "policy_cost": policy_costs,
        "success": [r.success_rate for r in reports],
        "fit_closed": [r.fit_closed for r in reports],
    }


def optimal_cost() -> tuple[float, np.ndarray]:
    """The point mass's lowest total cost and the actions that reach it, U: [T, 2].

    From rest the state is linear in the actions and every cost term is quadratic, so
    the optimum is a least-squares problem: each residual row is one weighted term."""
    sim = PointMass()
    cfg, T, goal = sim.config, sim.spec.T, sim.spec.instances.center
    dt = cfg.dt
    # position after step t = dt^2 * sum_{s<=t} (t - s + 1) u_s; velocity = dt * sum u_s
    lag = np.arange(T)[:, None] - np.arange(T)[None, :]
    pos = np.where(lag >= 0, dt**2 * (lag + 1), 0.0)  # [T, T]
    vel = np.full(T, dt)
    rows, rhs = [], []
    for d in range(2):  # the two axes are independent
        e = np.zeros((T, 2 * T))
        e[:, d::2] = pos
        rows.append(np.sqrt(dt * cfg.distance_weight) * e)
        rhs.append(np.sqrt(dt * cfg.distance_weight) * np.full(T, goal[d]))
        end = np.zeros((2, 2 * T))
        end[0, d::2], end[1, d::2] = pos[-1], vel
        rows.append(np.sqrt(cfg.terminal_weight) * end)
        rhs.append(np.sqrt(cfg.terminal_weight) * np.array([goal[d], 0.0]))
    rows.append(np.sqrt(dt * cfg.control_weight) * np.eye(2 * T))
    rhs.append(np.zeros(2 * T))
    u, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    U = u.reshape(T, 2)
    batch = sim.rollout(
        goal, lambda t, x, o, e: np.broadcast_to(U[t], x[:, :2].shape), np.zeros((1, T, 2))
    )
    return float(batch.costs.sum()), U


def grid(
    seeds: list[int],
    iterations: int,
    samples: int,
    fit_steps: int,
    policies: list[str] | None = None,
    noise_smoothing: float = NOISE_SMOOTHING,
    covariance_damping: float = COVARIANCE_DAMPING,
) -> list[RunSpec]:
    """Every method x KL bound x learning rate x seed, for each policy of POLICIES."""
    return [
        RunSpec(m, e, lr, s, iterations, samples, fit_steps, p, noise_smoothing, covariance_damping)
        for p in policies or list(POLICIES)
        for m, e, lr, s in itertools.product(METHODS, EPSILONS, LEARNING_RATES, seeds)
    ]


def run_grid(specs: list[RunSpec], workers: int) -> list[dict]:
    ctx = multiprocessing.get_context("spawn")
    results = []
    with ExperimentProgress() as progress, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        task = progress.add_task("point-mass grid", total=len(specs))
        for result in pool.map(run_one, specs):
            results.append(result)
            progress.advance(task)
    return results


def select(results: list[dict]) -> dict[str, dict[str, dict[str, dict]]]:
    """Per policy, method and criterion, the grid point chosen and its [seeds, iterations]
    curves: {policy: {method: {criterion: {"epsilon", "lr", "sample_cost", ...}}}}."""
    by_point: dict[tuple, list[dict]] = {}
    for r in results:
        s = r["spec"]
        key = (s.get("policy", "network"), s["method"], s["epsilon"], s["lr"])
        by_point.setdefault(key, []).append(r)
    criteria = {
        "final": lambda st: st["sample_cost"][:, -1].mean(),
        "all": lambda st: st["sample_cost"].mean(),
    }
    chosen: dict[str, dict[str, dict[str, dict]]] = {}
    for policy in dict.fromkeys(k[0] for k in by_point):
        chosen[policy] = {}
        for method in METHODS:
            points = {k: v for k, v in by_point.items() if k[:2] == (policy, method)}
            if not points:
                continue
            stats = {
                k: {
                    name: np.array([r[name] for r in v], dtype=np.float64)
                    for name in ("sample_cost", "policy_cost", "fit_closed")
                }
                for k, v in points.items()
            }
            chosen[policy][method] = {}
            for name, score in criteria.items():
                best = min(stats, key=lambda k, score=score: score(stats[k]))
                chosen[policy][method][name] = {"epsilon": best[2], "lr": best[3], **stats[best]}
    return chosen


TITLES = {
    "final": "chosen by the last iteration's cost",
    "all": "chosen by the mean cost over iterations",
}
POLICY_TITLES = {"network": "2 x 40 ReLU network", "linear": "Linear policy"}


def report_data(results: list[dict], command: str, raw: Path, name: str) -> dict:
    """The numbers of the report: per policy, method and criterion, the chosen grid
    point's costs, cost jumps and how much of the way to its targets each fit went."""
    chosen = select(results)
    spec = results[0]["spec"]
    tables = []
    for policy, methods in chosen.items():
        rows = []
        for m, by_criterion in methods.items():
            for criterion in TITLES:
                c = by_criterion[criterion]
                sc, pc = c["sample_cost"], c["policy_cost"]
                rows.append(
                    {
                        "method": METHODS[m],
                        "criterion": criterion,
                        "epsilon": c["epsilon"],
                        "lr": c["lr"],
                        "sample_cost_last": float(sc[:, -1].mean()),
                        "sample_cost_last_std": float(sc[:, -1].std()),
                        "sample_cost_mean": float(sc.mean()),
                        "policy_cost_last": float(pc[:, -1].mean()),
                        "policy_cost_last_std": float(pc[:, -1].std()),
                        "jumps": int(np.sum(np.diff(sc, axis=1) > 0.5 * sc[:, :-1])),
                        "fit_closed": float(np.nanmedian(c["fit_closed"])),
                    }
                )
        final = [r for r in rows if r["criterion"] == "final"]
        every = [r for r in rows if r["criterion"] == "all"]
        tables.append(
            {
                "policy": policy,
                "title": POLICY_TITLES[policy],
                "rows": rows,
                # The two panels' questions: who ends lowest, who is lowest on the way.
                "order_final": [
                    r["method"] for r in sorted(final, key=lambda r: r["sample_cost_last"])
                ],
                "order_all": [
                    r["method"] for r in sorted(every, key=lambda r: r["sample_cost_mean"])
                ],
                "figures": {k: f"{name}_{policy}_{k}.png" for k in TITLES},
            }
        )
    return {
        "command": command,
        "seeds": sorted({r["spec"]["seed"] for r in results}),
        "iterations": spec["iterations"],
        "samples": spec["samples"],
        "fit_steps": spec["fit_steps"],
        "noise_smoothing": spec.get("noise_smoothing", 0.0),
        "covariance_damping": spec.get("covariance_damping", 0.0),
        "epsilons": list(EPSILONS),
        "learning_rates": [f"{lr:g}" for lr in LEARNING_RATES],
        "tables": tables,
        "optimum": optimal_cost()[0],
        "raw": str(raw),
    }


def write_report(
    results: list[dict], out: Path, docs: Path, command: str, name: str = "pointmass"
) -> Path:
    """Every run's curves in OUT, the figures and docs/NAME.md (data in OUT too)."""
    from lab.plots import plot_curves

    out.mkdir(parents=True, exist_ok=True)
    raw = out / f"{name}_runs.json"
    raw.write_text(json.dumps(results))
    data = report_data(results, command, raw, name)
    chosen = select(results)
    samples = data["samples"]
    for table in data["tables"]:
        methods = chosen[table["policy"]]
        for criterion, title in TITLES.items():
            curves = {METHODS[m]: methods[m][criterion]["sample_cost"] for m in methods}
            n_iter = next(iter(curves.values())).shape[1]
            plot_curves(
                docs / "figures" / table["figures"][criterion],
                curves,
                x=np.arange(1, n_iter + 1) * samples,
                title=f"{table['title']}, {title}",
                xlabel="samples",
                ylabel="mean trajectory cost",
                logy=True,
            )
    return reports.write_report("pointmass.md.j2", data, docs, name, out)
