"""Variants of a preset, chosen on validation poses and reported on test poses.

The convention of `services/eval_defaults.py` as an experiment: each variant (the preset
with a few overrides) is trained on each seed through the service; every final policy is
evaluated without noise on the validation poses, which alone choose, and on the two test
sets, which only report. The preset wins ties: a change is adopted only if it beats the
preset on the validation poses.
"""

from __future__ import annotations

import multiprocessing
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console

from lab import reports
from lab.experiments.generalization import _evaluate, train_run
from lab.progress import ExperimentProgress
from proto.keys import name_from
from services.eval_defaults import SPLITS

BASE = "preset"
_NAME = re.compile(r"[a-z0-9][a-z0-9_.-]*")


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: tuple[str, ...]


def parse_variant(text: str) -> Variant:
    """'NAME: KEY=VALUE [KEY=VALUE ...]' -> Variant; ValueError on anything else."""
    name, colon, rest = text.partition(":")
    name, overrides = name.strip(), tuple(rest.split())
    if not colon or not _NAME.fullmatch(name) or name == BASE:
        raise ValueError(
            f"a variant is 'NAME: KEY=VALUE ...' with NAME in [a-z0-9_.-] and not "
            f"{BASE!r}, got {text!r}"
        )
    if not overrides or any("=" not in o for o in overrides):
        raise ValueError(f"variant {name!r} needs KEY=VALUE overrides, got {rest.strip()!r}")
    return Variant(name, overrides)


def run(
    task: str,
    variants: list[Variant],
    seeds: list[int],
    out: Path,
    workers: int,
    common: list[str],
    choose_by: str = "success",
) -> dict:
    """Train the preset and each variant on each seed (finished runs in `out` are
    reused) and evaluate every final policy on each split of SPLITS; `choose_by`
    success (the success rate), return (minus the mean cost: tasks whose success
    says little, or that count none) or fastest (`_fastest`: speed variants).

    -> {"task", "seeds", "common", "splits": {split: [poses, seed]},
        "variants": [{"name", "overrides", "runs": [{"seed", "run_dir", "wall_s", "fit_s",
        SPLIT: success rate, ...}]}]}, the preset first.
    """
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise ValueError(f"variant names must differ, got {names}")
    console = Console(stderr=True)
    everything = [Variant(BASE, ()), *variants]
    rows = []
    for v in everything:
        runs = []
        for seed in seeds:
            run_dir = out / f"{v.name}-seed{seed}"
            run_id = name_from(f"{task}-{v.name}-{seed}")
            overrides = [f"run_id={run_id}", f"algorithm.seed={seed}"]
            overrides += [*common, *v.overrides]
            what = f"{task} {v.name}, seed {seed}"
            metrics = train_run(task, run_dir, overrides, workers, console, what)
            wall = sum(float(m["wall_s"]) for m in metrics)
            fits = sum(float(m["fit_s"]) for m in metrics)
            runs.append({"seed": seed, "run_dir": str(run_dir), "wall_s": wall, "fit_s": fits})
        rows.append({"name": v.name, "overrides": list(v.overrides), "runs": runs})
    _evaluate_finals([r for row in rows for r in row["runs"]], workers, console)
    return {
        "task": task,
        "seeds": seeds,
        "common": common,
        "splits": {k: [s.poses, s.seed] for k, s in SPLITS.items()},
        "variants": rows,
        "choose_by": choose_by,
    }


def _evaluate_finals(runs: list[dict], workers: int, console: Console) -> None:
    jobs = [(r["run_dir"], None, s.poses, s.seed) for r in runs for s in SPLITS.values()]
    console.print(f"evaluating {len(runs)} final policies on {', '.join(SPLITS)} poses")
    ctx = multiprocessing.get_context("spawn")
    with (
        ProcessPoolExecutor(workers, mp_context=ctx) as pool,
        ExperimentProgress(console=console) as bar,
    ):
        task_bar = bar.add_task("evaluations", total=len(jobs))
        results = []
        for e in pool.map(_evaluate, jobs):
            results.append(e)
            bar.advance(task_bar)
    per_run = iter(results)
    for r in runs:
        for split in SPLITS:
            e = next(per_run)
            returns = [-c for c in e["costs"]]
            r.update({split: e["success_rate"], f"{split}_returns": returns})
            r[f"{split}_return"] = float(np.mean(returns))


CRITERIA = ("success", "return", "fastest")


def _value(run: dict, split: str, by: str) -> float:
    """A run's score on a split: its success rate (by success or fastest), or its mean
    return (minus the cost)."""
    return run[f"{split}_return"] if by == "return" else run[split]


def _success_se(p: float, q: float, n: int) -> float:
    """The standard error of the difference of two success rates of n evaluations each."""
    return float(np.sqrt((p * (1 - p) + q * (1 - q)) / n))


def _fastest(result: dict) -> str:
    """The variant of the shortest mean wall-clock among those whose mean validation
    success is not below the preset's by more than one standard error of the difference
    (speed variants: no slower row may cost success); the preset wins ties."""
    poses = result["splits"]["validation"][0] * len(result["seeds"])
    mean = {
        row["name"]: (
            float(np.mean([r["validation"] for r in row["runs"]])),
            float(np.mean([r["wall_s"] for r in row["runs"]])),
        )
        for row in result["variants"]
    }
    base = mean[BASE][0]
    best = BASE
    for name, (success, wall) in mean.items():
        if success >= base - _success_se(success, base, poses) and wall < mean[best][1]:
            best = name
    return best


def choose(result: dict) -> str:
    """The variant with the highest mean validation success (or return, as the result's
    `choose_by` says; or with `fastest`, `_fastest`); the preset wins ties."""
    by = result.get("choose_by", "success")
    if by == "fastest":
        return _fastest(result)
    best, best_value = BASE, -np.inf
    for row in result["variants"]:
        value = float(np.mean([_value(r, "validation", by) for r in row["runs"]]))
        if value > best_value + 1e-12:
            best, best_value = row["name"], value
    return best


def report_data(result: dict, command: str) -> dict:
    """The report's numbers: each variant's mean per split, its validation difference to
    the preset with the binomial standard error of that difference, and the choice."""
    poses = result["splits"]["validation"][0] * len(result["seeds"])
    by = result.get("choose_by", "success")
    chosen = choose(result)
    base = base_returns = None
    rows = []
    for row in result["variants"]:
        means = {
            k: float(np.mean([_value(r, k, by) for r in row["runs"]])) for k in result["splits"]
        }
        returns = [x for r in row["runs"] for x in r.get("validation_returns", [])]
        if base is None:
            base, base_returns = means["validation"], returns
        p, q = means["validation"], base
        if by != "return":
            se = _success_se(p, q, poses)
        else:  # the standard error of a difference of two means over the pooled poses
            se = float(np.sqrt((np.var(returns, ddof=1) + np.var(base_returns, ddof=1)) / poses))
        rows.append(
            {
                **row,
                "means": means,
                "per_seed": {k: [_value(r, k, by) for r in row["runs"]] for k in result["splits"]},
                "difference": p - q,
                "standard_error": se,
                "chosen": row["name"] == chosen,
                "wall_s": float(np.mean([r["wall_s"] for r in row["runs"]])),
                "fit_s": float(np.mean([r.get("fit_s", np.nan) for r in row["runs"]])),
            }
        )
    return {
        **result,
        "command": command,
        "rows": rows,
        "chosen": chosen,
        "pooled": poses,
        "by": by,
    }


def write_report(result: dict, docs: Path, command: str, name: str, data_dir: Path) -> Path:
    """docs/NAME.md rendered from `report_data` (saved in DATA_DIR)."""
    return reports.write_report(
        "variants.md.j2", report_data(result, command), docs, name, data_dir
    )
