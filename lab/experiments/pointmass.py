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


def write_report(results: list[dict], out: Path, docs: Path, command: str) -> Path:
    from lab.plots import plot_curves

    out.mkdir(parents=True, exist_ok=True)
    (out / "pointmass_runs.json").write_text(json.dumps(results))
    chosen = select(results)
    figures = docs / "figures"
    titles = {
        "final": "Runs chosen by lowest mean cost at the last iteration",
        "all": "Runs chosen by lowest mean cost over all iterations",
    }
    samples = results[0]["spec"]["samples"]
    for criterion, title in titles.items():
        curves = {METHODS[m]: chosen[m][criterion]["sample_cost"] for m in METHODS}
        n_iter = next(iter(curves.values())).shape[1]
        plot_curves(
            figures / f"pointmass_{criterion}.png",
            curves,
            x=np.arange(1, n_iter + 1) * samples,
            title=title,
            xlabel="samples",
            ylabel="mean trajectory cost",
            logy=True,
        )
    seeds = sorted({r["spec"]["seed"] for r in results})
    rows = []
    for m in METHODS:
        for criterion in titles:
            c = chosen[m][criterion]
            sc, pc = c["sample_cost"], c["policy_cost"]
            rows.append(
                f"| {METHODS[m]} | {criterion} | {c['epsilon']} | {c['lr']:g} | "
                f"{sc[:, -1].mean():.2f} ± {sc[:, -1].std():.2f} | {sc.mean():.2f} | "
                f"{pc[:, -1].mean():.2f} ± {pc[:, -1].std():.2f} | "
                f"{int(np.sum(np.diff(sc, axis=1) > 0.5 * sc[:, 1:]))} |"
            )
    n_iter = results[0]["spec"]["iterations"]
    columns = [
        "method", "chosen by", "epsilon", "lr", "sample cost, last iteration",
        "sample cost, mean over iterations", "noiseless policy cost, last", "cost jumps (>50%)",
    ]  # fmt: skip
    header = "| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|"
    text = f"""# Point mass: PI-GPS vs PI-GPS-W vs REPS (paper V-B, Simulation)

Produced by `{command}`:

```
{command}
```

Seeds {seeds}; {n_iter} iterations of {samples} samples on one instance (goal at the
centre of the goal range); grid: KL bound epsilon in {list(EPSILONS)} x learning rate in
{[f"{lr:g}" for lr in LEARNING_RATES]}; network 2 x 40 ReLU; initial variance 1.0.
All three methods sample the noisy global policy (`after_init = "global_fixed"`):

- **PI-GPS**: per-time-step PI² step against the global policy, the network fit to the
  optimised local controls, precision-weighted.
- **PI-GPS-W**: the same PI² step, but the network fit to the raw sampled controls
  weighted by the per-sample probabilities P_it.
- **REPS**: no local policy; one temperature per trajectory (episodic KL bound), the
  network fit to the samples reweighted by those probabilities.

{header}
{chr(10).join(rows)}

Mean ± std over seeds. "Cost jumps" counts iteration-to-iteration increases of more
than 50% across the chosen runs: a measure of the instability the paper describes.

![chosen at the last iteration](figures/pointmass_final.png)
![chosen over all iterations](figures/pointmass_all.png)

Raw curves of every grid point: `{out / "pointmass_runs.json"}` (not committed;
rerun the command).
"""
    report = docs / "pointmass.md"
    report.write_text(text)
    return report
