"""Paper V-C: global policy sampling vs local policy sampling on random poses.

Both variants train through the distributed service (`pigps train TASK`, learner and
workers as processes over Zenoh): the same initialisation from 5 demonstrations with
local policy sampling, then either new random poses every iteration (global sampling)
or more iterations on the 5 demonstrated poses (local sampling). Every iteration's
checkpoint is then evaluated, noiselessly, on the same random test poses drawn from the
full range with an evaluation seed that training never uses.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from pydantic import ValidationError
from rich.console import Console

from lab import reports
from lab.progress import ExperimentProgress
from services.checkpoint import load_demos
from services.config import RunConfig, load_config
from services.eval_defaults import FINAL_SEED
from services.launcher import launch
from services.presets import preset

VARIANTS = {"global": "global policy sampling", "local": "local policy sampling"}


def _evaluate(args: tuple[str, int | None, int, int]) -> dict:
    import torch

    from services.evaluate import evaluate

    torch.set_num_threads(1)
    run_dir, iteration, poses, seed = args
    return evaluate(Path(run_dir), poses, seed, iteration)


def _finished(run_dir: Path, config: RunConfig) -> bool:
    latest = run_dir / "checkpoints" / "latest.json"
    return latest.exists() and json.loads(latest.read_text())["iteration"] == (
        config.algorithm.iterations
    )


def _stale(run_dir: Path, config: RunConfig) -> str | None:
    """Why an earlier run in run_dir is not this configuration's, or None if it is."""
    from workers.demos import record_demos

    saved_file = run_dir / "config.json"
    if not saved_file.exists():
        return None
    try:
        saved = RunConfig.model_validate_json(saved_file.read_text())
    except ValidationError as exc:  # e.g. an option this version no longer has
        return f"its configuration is not this version's ({exc.error_count()} errors)"
    # The Zenoh endpoints differ run to run (a free port each); the rest must agree, the
    # task options with their defaults (a run from before an option existed left it out),
    # and a camera run's pre-training.
    if (saved.task, saved.task_options, saved.algorithm, saved.vision) != (
        config.task,
        config.task_options,
        config.algorithm,
        config.vision,
    ):
        return "its configuration differs"
    demos = load_demos(run_dir)
    if demos is not None:
        poses, controllers, _ = record_demos(
            config.task, config.task_options, config.algorithm.initial_variance
        )
        same = np.allclose(demos[0], poses) and all(
            np.allclose(a.k, b.k) and np.allclose(a.K, b.K)
            for a, b in zip(demos[1], controllers, strict=True)
        )
        if not same:
            return "the demonstrations have changed since"
    return None


def run(
    task: str,
    seeds: list[int],
    out: Path,
    poses: int,
    eval_seed: int,
    workers: int,
    overrides: list[str],
    final_poses: int = 0,
    final_seed: int = FINAL_SEED,
) -> dict:
    """Train (or reuse the finished runs in `out`) and evaluate every checkpoint on
    `poses` test poses; with `final_poses`, each final policy also on that many other
    poses (seed `final_seed`, which must differ from `eval_seed`): 30 poses resolve
    success rates only to about +-9 points. Raises ValueError on equal seeds.
    """
    check_final_seed(final_poses, final_seed, eval_seed)
    runs = train_runs(task, seeds, out, workers, overrides)
    evaluate_runs(runs, poses, eval_seed, workers, final_poses, final_seed)
    result = {
        "task": task,
        "poses": poses,
        "eval_seed": eval_seed,
        "runs": runs,
        "overrides": overrides,
        "task_options": load_config(
            overrides=overrides, base=preset(task)
        ).task_options.model_dump(),
    }
    if final_poses:
        result.update(final_poses=final_poses, final_seed=final_seed)
    return result


def check_final_seed(final_poses: int, final_seed: int, eval_seed: int) -> None:
    """The final policies' other poses must not be the test poses again: ValueError if so."""
    if final_poses and final_seed == eval_seed:
        raise ValueError(f"the final poses' seed must differ from the test poses' ({eval_seed})")


def train_runs(
    task: str, seeds: list[int], out: Path, workers: int, overrides: list[str]
) -> dict[str, list[dict]]:
    """Each variant's run per seed, trained through the service unless finished in `out`
    -> {variant: [{run_dir, seed, metrics}]} (see `train_run`)."""
    console = Console(stderr=True)
    runs: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for seed in seeds:
        for variant in VARIANTS:
            run_dir = out / f"{task}-{variant}-seed{seed}"
            overrides_of_run = [
                f"run_id={task}-{variant}-{seed}",
                f"algorithm.seed={seed}",
                f"algorithm.after_init={variant}",
                *overrides,
            ]
            what = f"{task}, {VARIANTS[variant]}, seed {seed}"
            metrics = train_run(task, run_dir, overrides_of_run, workers, console, what)
            runs[variant].append({"run_dir": str(run_dir), "seed": seed, "metrics": metrics})
    return runs


def train_run(
    task: str, run_dir: Path, overrides: list[str], workers: int, console: Console, what: str
) -> list[dict]:
    """Train the task's preset with `overrides` into run_dir through the service, unless a
    finished run of this configuration is there -> its metrics.csv rows.

    A run in run_dir is reused only if it was trained with this configuration and these
    demonstrations; a stale one is deleted and trained again.
    """
    config = load_config(overrides=overrides, base=preset(task))
    reason = _stale(run_dir, config)
    if reason is not None:
        console.print(f"[yellow]retraining {run_dir}: {reason}")
        shutil.rmtree(run_dir)
    if not _finished(run_dir, config):
        console.print(f"[bold]training {what}")
        code = launch(config, run_dir, workers, log_level="WARNING", console=console)
        if code != 0:
            raise RuntimeError(f"training {run_dir} failed with exit code {code}")
    with (run_dir / "metrics.csv").open() as fh:
        return list(csv.DictReader(fh))


def evaluate_runs(
    runs: dict[str, list[dict]],
    poses: int,
    eval_seed: int,
    workers: int,
    final_poses: int,
    final_seed: int,
) -> None:
    """Add to each run its checkpoints' success on `poses` test poses (`eval_success`, one
    per iteration) and, with `final_poses`, its final policy's on those (`final_success`)."""
    every = [r for variant in VARIANTS for r in runs[variant]]
    jobs = [
        (r["run_dir"], it, poses, eval_seed)
        for r in every
        for it in range(1, len(r["metrics"]) + 1)
    ]
    finals = [(r["run_dir"], None, final_poses, final_seed) for r in every] if final_poses else []
    console = Console(stderr=True)
    what = f"{len(jobs)} checkpoints on {poses} test poses" + (
        f", the final ones on {final_poses} more" if finals else ""
    )
    console.print(f"evaluating {what}")
    ctx = multiprocessing.get_context("spawn")
    with (
        ProcessPoolExecutor(workers, mp_context=ctx) as pool,
        ExperimentProgress(console=console) as bar,
    ):
        task_bar = bar.add_task("evaluations", total=len(jobs) + len(finals))
        evals = []
        for e in pool.map(_evaluate, jobs + finals):
            evals.append(e)
            bar.advance(task_bar)
    by_run: dict[str, list[float]] = {r["run_dir"]: [] for r in every}
    for job, e in zip(jobs, evals[: len(jobs)], strict=True):
        by_run[job[0]].append(e["success_rate"])
    final_by_run = {
        job[0]: e["success_rate"] for job, e in zip(finals, evals[len(jobs) :], strict=True)
    }
    for r in every:
        r["eval_success"] = by_run[r["run_dir"]]
        if finals:
            r["final_success"] = final_by_run[r["run_dir"]]


# What a camera policy sees besides the robot's state (task option camera_input).
CAMERA_INPUTS = {
    "features": "the camera's feature points, never the pose",
    "features+pose": "the camera's feature points and the pose the pre-trained pose head "
    "reads from the first image, never the true pose",
    "pose": "the pose the pre-trained pose head reads from the first camera image, "
    "never the true pose",
}


def _camera_input(result: dict) -> str | None:
    """What the report's camera policy sees, in words; None for a state-based one.
    (Results from before `task_options` was recorded saw the feature points.)"""
    options = result.get("task_options")
    if options is None:
        camera = "task_options.observation=vision" in (result.get("overrides") or [])
        return CAMERA_INPUTS["features"] if camera else None
    if options.get("observation") != "vision":
        return None
    return CAMERA_INPUTS[options.get("camera_input", "features")]


def report_data(result: dict, command: str, name: str) -> dict:
    """The numbers of the report, from the runs' metrics and evaluations."""
    task, runs = result["task"], result["runs"]
    variants = []
    for v in VARIANTS:
        e = np.array([r["eval_success"] for r in runs[v]])
        mean = e.mean(axis=0)
        best = int(np.argmax(mean))
        metrics = [row for r in runs[v] for row in r["metrics"]]
        row = {
            "label": VARIANTS[v],
            "seeds": len(e),
            "after_init": float(e[:, 1].mean()),
            "final_mean": float(e[:, -1].mean()),
            "final_std": float(e[:, -1].std()),
            "best_mean": float(mean[best]),
            "best_iteration": best + 1,
            "per_iteration": mean.tolist(),
            "samples": float(
                np.mean([sum(int(float(m["samples"])) for m in r["metrics"]) for r in runs[v]])
            ),
            "wall_s": float(
                np.mean([sum(float(m["wall_s"]) for m in r["metrics"]) for r in runs[v]])
            ),
            "split": {
                k: sum(float(m[k]) for m in metrics)
                for k in ("wall_s", "rollout_s", "pi2_s", "fit_s", "learner_idle_s")
            },
        }
        if "final_poses" in result:
            other = np.array([r["final_success"] for r in runs[v]])
            row.update(
                other=other.tolist(), other_mean=float(other.mean()), other_std=float(other.std())
            )
        variants.append(row)
    columns = [
        "variant",
        "seeds",
        "test success after initialisation",
        "final test success",
        "best mean",
        "mean per iteration",
        "samples",
        "wall-clock",
    ]
    if "final_poses" in result:
        columns.insert(4, f"final, on {result['final_poses']} other poses (per seed)")
    return {
        "task": task,
        "command": command,
        "seeds": sorted({r["seed"] for v in VARIANTS for r in runs[v]}),
        "poses": result["poses"],
        "eval_seed": result["eval_seed"],
        "final_poses": result.get("final_poses", 0),
        "final_seed": result.get("final_seed"),
        "overrides": result.get("overrides") or [],
        "camera": _camera_input(result),
        "columns": columns,
        "variants": variants,
        "figures": {"training": f"{name}_training.png", "eval": f"{name}_eval.png"},
    }


def write_report(result: dict, docs: Path, command: str, name: str, data_dir: Path) -> Path:
    """The figures and docs/NAME.md, rendered from `report_data` (saved in DATA_DIR)."""
    from lab.plots import plot_curves

    data = report_data(result, command, name)
    runs = result["runs"]
    train = {
        VARIANTS[v]: np.array([[float(m["success_rate"]) for m in r["metrics"]] for r in runs[v]])
        for v in VARIANTS
    }
    evals = {VARIANTS[v]: np.array([r["eval_success"] for r in runs[v]]) for v in VARIANTS}
    local_final = float(evals[VARIANTS["local"]][:, -1].mean())
    figures = docs / "figures"
    global_train = {VARIANTS["global"]: train[VARIANTS["global"]]}
    plot_curves(
        figures / data["figures"]["training"],
        global_train,
        title=f"{data['task']}: success of the training samples",
        xlabel="iteration",
        ylabel="success rate",
        dashed={"local sampling, final (test poses)": local_final},
    )
    plot_curves(
        figures / data["figures"]["eval"],
        evals,
        title=f"{data['task']}: noiseless policy on {result['poses']} test poses",
        xlabel="iteration",
        ylabel="success rate",
        dashed_curves=frozenset({VARIANTS["local"]}),
    )
    return reports.write_report("generalization.md.j2", data, docs, name, data_dir)
