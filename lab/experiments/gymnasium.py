"""PI-GPS on Gymnasium's MuJoCo environments against Stable-Baselines3 at equal samples.

PI-GPS trains through the distributed service (`pigps train gym:ENV`, learner and
workers as processes over Zenoh) with as many iterations as the budget of environment
steps allows; SAC and PPO (Stable-Baselines3, its default hyperparameters, one torch
thread) learn for the same budget. Every method is evaluated at the same points of its
budget with the same code (`GymSimulator.rollout`, no noise; SB3's deterministic
actions) on the same random instances: reset seeds drawn from the evaluation stream of
the `others` split (FINAL_SEED), which training never draws from.

Stable-Baselines3 is a benchmark-only dependency: `pip install -e .[bench]`.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console

from lab import reports
from lab.progress import ExperimentProgress
from services.eval_defaults import SPLITS

METHODS = {"pigps": "PI-GPS", "sac": "SAC", "ppo": "PPO"}
BUDGETS = {"Reacher-v5": 100_000, "Pusher-v5": 300_000}  # environment steps (issue 32)
CURVE_POINTS = 10  # evaluations along each SB3 run's budget


def evaluation_instances(poses: int | None = None) -> np.ndarray:
    """The report's instances: reset seeds of the `others` split -> [P, 1]."""
    from services.evaluate import evaluation_poses
    from workers.gym_tasks import SEED_SPACE

    split = SPLITS["others"]
    return evaluation_poses(SEED_SPACE, poses or split.poses, split.seed)


def _returns(sim, actor, instances: np.ndarray) -> tuple[float, float]:
    """Mean return and success rate of a noiseless `actor` on `instances`."""
    quiet = np.zeros((1, sim.spec.T, sim.spec.dU))
    batches = [sim.rollout(p, actor, quiet) for p in instances]
    returns = [-float(b.costs.sum()) for b in batches]
    return float(np.mean(returns)), float(np.mean([b.success[0] for b in batches]))


def steps_per_iteration(env_id: str, overrides: list[str]) -> int:
    from services.config import resolve_config

    config = resolve_config(None, overrides, f"gym:{env_id}")
    a, task = config.algorithm, config.task_definition()
    fixed = len(task.fixed_instances)
    if a.init_iterations >= a.iterations or a.after_init == "local":
        return fixed * a.n_samples * task.spec.T  # the fixed instances' controllers, one step
    if a.after_init == "global_fixed":
        sampled = fixed * a.pi2_rounds
    else:
        sampled = a.instances_per_iteration * a.pi2_rounds
    if a.init_iterations > 0 and fixed != sampled:
        raise ValueError(
            f"{fixed} rollouts of {a.n_samples} an initialising iteration, then {sampled}: "
            "a budget's iterations would differ in size; make them equal"
        )
    return sampled * a.n_samples * task.spec.T


def pigps_label(env_id: str, overrides: list[str]) -> str:
    """What the pigps method is with these overrides: PI-GPS, or GPS with the LQR step."""
    from services.config import resolve_config

    config = resolve_config(None, overrides, f"gym:{env_id}")
    return "GPS, LQR local steps" if config.algorithm.local_step == "lqr" else METHODS["pigps"]


def pigps_run(
    env_id: str, seed: int, budget: int, out: Path, workers: int, overrides: list[str]
) -> dict:
    """Train PI-GPS for `budget` environment steps and evaluate each iteration's policy."""
    from lab.experiments.generalization import train_run
    from pigps.actors import policy_actor
    from services.evaluate import load_policy, run_simulator

    task = f"gym:{env_id}"
    per_iteration = steps_per_iteration(env_id, overrides)
    iterations = budget // per_iteration
    if iterations < 1:
        raise ValueError(f"a budget of {budget} steps is less than one iteration's {per_iteration}")
    label = pigps_label(env_id, overrides)
    run_dir = out / f"{env_id}-pigps-seed{seed}"
    run_overrides = [
        f"run_id=gym-{env_id}-pigps-{seed}",
        f"algorithm.seed={seed}",
        f"algorithm.iterations={iterations}",
        *overrides,
    ]
    console = Console(stderr=True)
    metrics = train_run(
        task, run_dir, run_overrides, workers, console, f"{task} {label} seed {seed}"
    )
    instances = evaluation_instances()
    curve = []
    for i in range(1, iterations + 1):  # checkpoint i: after i iterations
        config, policy = load_policy(run_dir, i)
        ret, success = _returns(
            run_simulator(run_dir, config), policy_actor(policy, 0.0), instances
        )
        curve.append({"steps": i * per_iteration, "return": ret, "success": success})
    wall = sum(float(m["wall_s"]) for m in metrics)
    return {
        "method": "pigps",
        "label": label,
        "seed": seed,
        "curve": curve,
        "wall_s": wall,
        "run_dir": str(run_dir),
    }


class _SB3Actor:
    def __init__(self, model):
        self.model = model

    def __call__(self, t: int, X_t: np.ndarray, O_t: np.ndarray, noise_t: np.ndarray) -> np.ndarray:
        return np.asarray(self.model.predict(O_t, deterministic=True)[0], dtype=np.float64)


def sb3_run(args: tuple[str, str, int, int, str]) -> dict:
    """One SB3 run (method, env, seed, budget, out dir), evaluated CURVE_POINTS times;
    cached in out as JSON."""
    method, env_id, seed, budget, out = args
    path = Path(out) / f"{env_id}-{method}-seed{seed}-{budget}.json"
    if path.exists():
        return json.loads(path.read_text())
    try:
        import stable_baselines3
    except ImportError:
        raise RuntimeError(
            "the baselines need Stable-Baselines3: pip install -e .[bench]"
        ) from None
    import gymnasium as gym
    import torch

    import workers  # noqa: F401 - the environment's GL settings
    from workers.gym_tasks import GymSimulator

    torch.set_num_threads(1)
    algorithm = {"sac": stable_baselines3.SAC, "ppo": stable_baselines3.PPO}[method]
    model = algorithm("MlpPolicy", gym.make(env_id), seed=seed, device="cpu", verbose=0)
    sim, instances = GymSimulator(env_id), evaluation_instances()
    curve, start = [], time.monotonic()
    trained_s = 0.0
    for k in range(1, CURVE_POINTS + 1):
        t0 = time.monotonic()
        model.learn(budget * k // CURVE_POINTS - model.num_timesteps, reset_num_timesteps=False)
        trained_s += time.monotonic() - t0
        ret, success = _returns(sim, _SB3Actor(model), instances)
        curve.append({"steps": int(model.num_timesteps), "return": ret, "success": success})
    result = {
        "method": method,
        "seed": seed,
        "curve": curve,
        "wall_s": trained_s,
        "total_s": time.monotonic() - start,
        "sb3": stable_baselines3.__version__,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    return result


def run(
    env_id: str,
    methods: list[str],
    seeds: list[int],
    budget: int,
    out: Path,
    workers: int,
    overrides: list[str],
    baseline_seeds: dict[str, list[int]] | None = None,
) -> dict:
    """Every method on every seed (an SB3 baseline on its `baseline_seeds`, default the
    same) -> {"env", "budget", "seeds", "runs": [...]}."""
    runs = []
    if "pigps" in methods:
        runs += [pigps_run(env_id, s, budget, out, workers, overrides) for s in seeds]
    chosen = {m: (baseline_seeds or {}).get(m, seeds) for m in methods if m != "pigps"}
    jobs = [(m, env_id, s, budget, str(out)) for m, ms in chosen.items() for s in ms]
    if jobs:
        console = Console(stderr=True)
        console.print(f"SB3: {', '.join(f'{m} seed {s}' for m, _, s, _, _ in jobs)}")
        ctx = multiprocessing.get_context("spawn")
        with (
            ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx) as pool,
            ExperimentProgress(console=console) as bar,
        ):
            done = bar.add_task(f"SB3 runs of {budget:,} steps", total=len(jobs))
            for r in pool.map(sb3_run, jobs):
                runs.append(r)
                bar.advance(done)
    return {"env": env_id, "budget": budget, "seeds": seeds, "overrides": overrides, "runs": runs}


def summarise(result: dict) -> list[dict]:
    """Per method: the final return and success, mean and spread over seeds."""
    rows = []
    for method, label in METHODS.items():
        runs = [r for r in result["runs"] if r["method"] == method]
        if not runs:
            continue
        label = runs[0].get("label", label)
        final = [r["curve"][-1] for r in runs]
        returns = np.array([f["return"] for f in final])
        rows.append(
            {
                "method": label,
                "seeds": len(runs),
                "steps": int(np.mean([f["steps"] for f in final])),
                "return": float(returns.mean()),
                "return_sd": float(returns.std(ddof=1)) if len(runs) > 1 else 0.0,
                "per_seed": returns.tolist(),
                "success": float(np.mean([f["success"] for f in final])),
                "wall_min": float(np.mean([r["wall_s"] for r in runs]) / 60),
            }
        )
    return rows


def figure(result: dict, path: Path, zero: float | None = None) -> None:
    """Return vs environment steps, each method's mean over seeds (seeds thin), and
    the return of zero actions (dotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (method, label), colour in zip(METHODS.items(), ("C0", "C1", "C2"), strict=True):
        runs = [r for r in result["runs"] if r["method"] == method]
        if not runs:
            continue
        label = runs[0].get("label", label)
        for r in runs:
            steps = [p["steps"] for p in r["curve"]]
            ax.plot(steps, [p["return"] for p in r["curve"]], color=colour, alpha=0.25, lw=0.8)
        n = min(len(r["curve"]) for r in runs)
        steps = np.mean([[p["steps"] for p in r["curve"][:n]] for r in runs], axis=0)
        mean = np.mean([[p["return"] for p in r["curve"][:n]] for r in runs], axis=0)
        ax.plot(steps, mean, color=colour, lw=2, label=f"{label} ({len(runs)} seeds)")
    if zero is not None:
        ax.axhline(zero, color="grey", ls=":", lw=1, label="zero actions")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"mean return, {len(evaluation_instances())} evaluation instances")
    ax.set_title(result["env"])
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def zero_actions(env_id: str) -> dict:
    """The reference of doing nothing: zero actions on the evaluation instances."""
    from workers.gym_tasks import GymSimulator

    sim = GymSimulator(env_id)
    ret, success = _returns(
        sim, lambda t, X, O, e: np.zeros((len(X), sim.spec.dU)), evaluation_instances()
    )
    return {"return": ret, "success": success}


def write_report(result: dict, out: Path, docs: Path, command: str, name: str) -> Path:
    zero = zero_actions(result["env"])
    figure(result, docs / "figures" / f"{name}.png", zero["return"])
    data = {
        "zero": zero,
        **result,
        "command": command,
        "name": name,
        "rows": summarise(result),
        "split": SPLITS["others"]._asdict(),
        "per_iteration": steps_per_iteration(result["env"], result["overrides"])
        if any(r["method"] == "pigps" for r in result["runs"])
        else None,
        "pigps_label": pigps_label(result["env"], result["overrides"]),
    }
    return reports.write_report("gymnasium.md.j2", data, docs, name, out)
