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
from rich.progress import Progress

from lab import reports
from pigps.config import AlgorithmConfig, PolicyConfig
from pigps.driver import evaluate_policy, train_in_process
from pigps.mdgps import MDGPS
from pigps.tasks.pointmass import PointMass

METHODS = {"pigps": "PI-GPS", "pigps_w": "PI-GPS-W", "reps": "REPS"}
EPSILONS = (0.5, 1.0, 2.0)
LEARNING_RATES = (1e-3, 3e-3)


@dataclass(frozen=True)
class RunSpec:
    method: str
    epsilon: float
    lr: float
    seed: int
    iterations: int
    samples: int
    fit_steps: int


def _config(spec: RunSpec) -> AlgorithmConfig:
    return AlgorithmConfig(
        method=spec.method,
        epsilon=spec.epsilon,
        n_samples=spec.samples,
        init_iterations=0,
        iterations=spec.iterations,
        after_init="global_fixed",
        seed=spec.seed,
        policy=PolicyConfig(steps=spec.fit_steps, lr_global=spec.lr),
    )


def run_one(spec: RunSpec) -> dict:
    """One training run; per iteration the mean sample cost and the noiseless policy's cost."""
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
    }


def grid(seeds: list[int], iterations: int, samples: int, fit_steps: int) -> list[RunSpec]:
    return [
        RunSpec(m, e, lr, s, iterations, samples, fit_steps)
        for m, e, lr, s in itertools.product(METHODS, EPSILONS, LEARNING_RATES, seeds)
    ]


def run_grid(specs: list[RunSpec], workers: int) -> list[dict]:
    ctx = multiprocessing.get_context("spawn")
    results = []
    with Progress() as progress, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        task = progress.add_task("point-mass grid", total=len(specs))
        for result in pool.map(run_one, specs):
            results.append(result)
            progress.advance(task)
    return results


def select(results: list[dict]) -> dict[str, dict[str, dict]]:
    """Per method and criterion, the grid point chosen and its [seeds, iterations] curves."""
    by_point: dict[tuple, list[dict]] = {}
    for r in results:
        s = r["spec"]
        by_point.setdefault((s["method"], s["epsilon"], s["lr"]), []).append(r)
    chosen: dict[str, dict[str, dict]] = {}
    for method in METHODS:
        points = {k: v for k, v in by_point.items() if k[0] == method}
        stats = {
            k: {
                "sample_cost": np.array([r["sample_cost"] for r in v]),
                "policy_cost": np.array([r["policy_cost"] for r in v]),
            }
            for k, v in points.items()
        }
        criteria = {
            "final": lambda st: st["sample_cost"][:, -1].mean(),
            "all": lambda st: st["sample_cost"].mean(),
        }
        chosen[method] = {}
        for name, score in criteria.items():
            best = min(stats, key=lambda k, score=score: score(stats[k]))
            chosen[method][name] = {"epsilon": best[1], "lr": best[2], **stats[best]}
    return chosen


TITLES = {
    "final": "Runs chosen by lowest mean cost at the last iteration",
    "all": "Runs chosen by lowest mean cost over all iterations",
}


def report_data(results: list[dict], command: str, raw: Path) -> dict:
    """The numbers of the report: per method and criterion, the chosen grid point's costs."""
    chosen = select(results)
    rows = []
    for m in METHODS:
        for criterion in TITLES:
            c = chosen[m][criterion]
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
                    "jumps": int(np.sum(np.diff(sc, axis=1) > 0.5 * sc[:, 1:])),
                }
            )
    return {
        "command": command,
        "seeds": sorted({r["spec"]["seed"] for r in results}),
        "iterations": results[0]["spec"]["iterations"],
        "samples": results[0]["spec"]["samples"],
        "epsilons": list(EPSILONS),
        "learning_rates": [f"{lr:g}" for lr in LEARNING_RATES],
        "chosen": rows,
        "raw": str(raw),
    }


def write_report(results: list[dict], out: Path, docs: Path, command: str) -> Path:
    """Every run's curves in OUT, the figures and docs/pointmass.md (data in OUT too)."""
    from lab.plots import plot_curves

    out.mkdir(parents=True, exist_ok=True)
    raw = out / "pointmass_runs.json"
    raw.write_text(json.dumps(results))
    chosen = select(results)
    samples = results[0]["spec"]["samples"]
    for criterion, title in TITLES.items():
        curves = {METHODS[m]: chosen[m][criterion]["sample_cost"] for m in METHODS}
        n_iter = next(iter(curves.values())).shape[1]
        plot_curves(
            docs / "figures" / f"pointmass_{criterion}.png",
            curves,
            x=np.arange(1, n_iter + 1) * samples,
            title=title,
            xlabel="samples",
            ylabel="mean trajectory cost",
            logy=True,
        )
    data = report_data(results, command, raw)
    return reports.write_report("pointmass.md.j2", data, docs, "pointmass", out)
