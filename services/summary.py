"""What the product tells a person: status and evaluation text, a run's closing summary."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from proto.messages import Status
from services.eval_defaults import EVAL_POSES, EVAL_SEED


def counts_text(counts: dict[str, int]) -> str:
    """{"fell over": 1, "never lifted": 3} -> "never lifted 3, fell over 1"."""
    return ", ".join(f"{k} {n}" for k, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def status_text(st: Status) -> str:
    """`pigps status`'s answer."""
    success = "-" if st.last_success_rate is None else f"{st.last_success_rate:.1%}"
    return (
        f"run {st.run_id} ({st.task}): iteration {st.iteration}/{st.iterations} [{st.phase}]\n"
        f"jobs: {st.jobs_pending} pending, {st.jobs_in_flight} in flight, {st.jobs_done} done\n"
        f"workers: {', '.join(st.live_workers[:20]) or 'none'}"
        + (f" and {st.workers_total - 20} more" if st.workers_total > 20 else "")
        + "\n"
        f"last success rate: {success}; {st.samples_total} samples, {st.samples_per_s:.1f}/s\n"
        f"rejected messages: {st.rejected or 'none'}"
        + (f"\nwarning: {st.warning}" if st.warning else "")
        + (
            f"\nquarantined (an audit proved them wrong): {', '.join(st.quarantined)}"
            if st.quarantined
            else ""
        )
    )


def eval_file_name(
    poses: int, seed: int, iteration: int | None, demonstrated: bool, scenes: str = "as-trained"
) -> str:
    """One file per evaluation setting, so an evaluation on other poses keeps the default's."""
    if demonstrated:
        stem = "eval_demonstrated"
    elif (poses, seed) == (EVAL_POSES, EVAL_SEED):
        stem = "eval"
    else:
        stem = f"eval_{poses}poses_seed{seed}"
    if scenes != "as-trained":
        stem += f"_{scenes}"
    return f"{stem}.json" if iteration is None else f"{stem}_{iteration:04d}.json"


def instance_word(result: dict) -> str:
    """What an `evaluate` result's instances are called: poses, or instances where they
    are not poses (a gym task's reset seeds, which have no parameters to order)."""
    return "poses" if result["by_parameter"] is not None else "instances"


def evaluation_text(result: dict, where: str, path: Path, by_parameter: bool = True) -> str:
    """An `evaluate` result: success, failures by outcome and, on random poses, by pose
    parameter (services.evaluate.format_by_parameter)."""
    from services.evaluate import format_at_edges, format_by_parameter

    lines = [
        f"success {result['success_rate']:.1%} on {result['poses']} {where}; "
        f"mean cost {result['mean_cost']:.3f}; wrote {path}"
    ]
    if result["failures"]:
        lines.append("failures by outcome: " + counts_text(result["failures"]))
    if result.get("pose_errors"):
        lines.append(pose_error_text(result["success"], result["pose_errors"]))
    if by_parameter and result["by_parameter"]:  # None: the instances are not poses
        lines.append("success by pose parameter (equal thirds of its range, poses in brackets):")
        lines.append(format_by_parameter(result["by_parameter"]))
        if result.get("at_edges"):  # absent from evaluations written before it
            lines.append(format_at_edges(result["at_edges"]))
    return "\n".join(lines)


def pose_error_text(success: list[bool], errors: list[float]) -> str:
    """The pose head's mean error on the first image, on the successes and the failures."""
    ok, errors_cm = np.asarray(success, bool), 100 * np.asarray(errors)
    parts = [
        f"{what} {errors_cm[mask].mean():.2f} cm ({mask.sum()} poses)"
        for what, mask in (("successes", ok), ("failures", ~ok))
        if mask.any()
    ]
    return "object points seen in the first image, mean error: " + ", ".join(parts)


def plot_training(run_dir: Path) -> Path:
    """RUN_DIR/training.png: the sampled policy's success and mean cost per iteration."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt

    with (run_dir / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    iterations = [int(r["iteration"]) + 1 for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(5.5, 5), dpi=110, sharex=True)
    top.plot(iterations, [float(r["success_rate"]) for r in rows], marker="o")
    top.set(ylabel="success of the samples", ylim=(-0.05, 1.05), title=run_dir.name)
    bottom.plot(iterations, [float(r["mean_cost"]) for r in rows], marker="o")
    bottom.set(xlabel="iteration", ylabel="mean cost", yscale="log")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = run_dir / "training.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def summarise_run(run_dir: Path, poses: int = EVAL_POSES, seed: int = EVAL_SEED) -> str:
    """After `pigps train`: the final policy on the test poses (writes eval.json, or the
    command that measures it where the task has no test poses) and where the files are."""
    from services.evaluate import evaluate

    figure = plot_training(run_dir)
    result = evaluate(run_dir, poses, seed)
    path = run_dir / eval_file_name(poses, seed, None, False)
    path.write_text(json.dumps(result, indent=2))
    word = instance_word(result)
    return "\n".join(
        [
            "final policy, noiseless: "
            + evaluation_text(result, f"test {word} (seed {seed})", path, by_parameter=False),
            f"training curve: {figure}",
            f"per iteration: {run_dir / 'metrics.csv'}; "
            f"per {word[:-1]}: {run_dir / 'instances.csv'}",
            f"where it fails{', by pose' if result['by_parameter'] else ''}: pigps eval {run_dir}",
        ]
    )
