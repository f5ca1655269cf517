"""The imitation ceiling: how far the global policy generalises when a teacher labels every pose.

PI-GPS (paper V-C) starts from 5 demonstrations and must find the behaviour on every
other pose itself, with PI² on the samples of random poses. This experiment instead fits
the same network, with the same supervised fit (the task's preset), to the scripted
teacher on P random training poses: noisy rollouts of each pose's demonstration
controller, labelled with the controller's mean action at every visited state. The
policy is then evaluated, noiselessly, on the generalisation experiment's test poses.

It is not the paper's method (it needs a teacher on every pose). It separates the two
halves of the generalisation gap: what the network and its fit can represent, given
good data, and what the data PI-GPS collects is missing.
"""

from __future__ import annotations

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lab import reports
from lab.progress import ExperimentProgress
from pigps.mdgps import derive_seed

if TYPE_CHECKING:
    from workers.arm_env import ArmTask

_POSE_STREAM = 11  # training poses; the test poses come from services.evaluate's stream
_NOISE_STREAM = 12


@dataclass(frozen=True)
class ImitationSpec:
    task: str
    train_poses: int
    samples: int
    seed: int
    test_poses: int
    eval_seed: int
    overrides: tuple[str, ...] = ()  # KEY=VALUE onto the task's preset (its policy and fit)


def teacher_data(
    sim: ArmTask, poses: np.ndarray, samples: int, variance: float, smoothing: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rollouts of each pose's demonstration controller, labelled with its mean actions.

    poses: [P, dP] -> O: [P N T, dO], targets: [P N T, dU], t: [P N T] (the time steps).
    """
    from pigps.actors import controller_actor
    from pigps.samples import standard_noise

    spec = sim.spec
    O, targets, t = [], [], []
    for i, pose in enumerate(poses):
        teacher = sim.demonstration(pose, variance)
        noise = standard_noise(
            derive_seed(_NOISE_STREAM, seed, i), samples, spec.T, spec.dU, smoothing
        )
        batch = sim.rollout(pose, controller_actor(teacher), noise)
        O.append(batch.O.reshape(samples * spec.T, -1))
        targets.append(teacher.mean_actions(batch.X).reshape(samples * spec.T, spec.dU))
        t.append(np.tile(np.arange(spec.T), samples))
    return np.concatenate(O), np.concatenate(targets), np.concatenate(t)


def run_one(spec: ImitationSpec) -> dict:
    """Fit the preset's network to the teacher on spec.train_poses poses; evaluate it."""
    import torch

    from pigps.driver import evaluate_policy
    from pigps.policy import GlobalPolicy
    from services.config import load_config
    from services.evaluate import evaluation_poses
    from services.presets import preset
    from workers.tasks import make_simulator

    torch.set_num_threads(1)
    config = load_config(overrides=list(spec.overrides), base=preset(spec.task))
    alg, pc = config.algorithm, config.algorithm.policy
    sim = make_simulator(spec.task, config.task_options)
    space = sim.spec.instances
    poses = space.sample(
        np.random.default_rng(derive_seed(_POSE_STREAM, spec.seed)), spec.train_poses
    )
    O, targets, t = teacher_data(
        sim, poses, spec.samples, alg.initial_variance, alg.noise_smoothing, spec.seed
    )
    policy = GlobalPolicy.for_task(sim.spec, pc.hidden, pc.time_input, seed=spec.seed)
    M, dU = targets.shape
    fit = policy.fit(
        O,
        targets,
        np.broadcast_to(np.eye(dU), (M, dU, dU)),
        np.ones(M),
        t=t,
        lr=pc.lr_init,
        steps=pc.steps,
        batch_size=pc.batch_size,
        seed=spec.seed,
    )
    test = evaluation_poses(space, spec.test_poses, spec.eval_seed)
    test_success, _ = evaluate_policy(sim, policy, test)
    train_success, _ = evaluate_policy(sim, policy, poses[: min(len(poses), spec.test_poses)])
    return {
        "spec": asdict(spec),
        "test_success": float(test_success.mean()),
        "train_success": float(train_success.mean()),
        "fit_initial_loss": fit.initial_loss,
        "fit_final_loss": fit.final_loss,
        "rows": M,
    }


def run_grid(specs: list[ImitationSpec], workers: int) -> list[dict]:
    ctx = multiprocessing.get_context("spawn")
    results = []
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool, ExperimentProgress() as progress:
        bar = progress.add_task("imitation fits", total=len(specs))
        for result in pool.map(run_one, specs):
            results.append(result)
            progress.advance(bar)
    return results


def _by_size(results: list[dict]) -> tuple[list[int], list[int], np.ndarray, np.ndarray]:
    """-> training-pose counts, seeds, test and training success: [seeds, counts]."""
    sizes = sorted({r["spec"]["train_poses"] for r in results})
    seeds = sorted({r["spec"]["seed"] for r in results})
    by = {(r["spec"]["train_poses"], r["spec"]["seed"]): r for r in results}
    test = np.array([[by[p, s]["test_success"] for p in sizes] for s in seeds])
    train = np.array([[by[p, s]["train_success"] for p in sizes] for s in seeds])
    return sizes, seeds, test, train


def report_data(results: list[dict], command: str, name: str) -> dict:
    """The numbers of the report: success on test and training poses per training-set size."""
    sizes, seeds, test, train = _by_size(results)
    first = results[0]["spec"]
    loss = {
        p: [r["fit_final_loss"] for r in results if r["spec"]["train_poses"] == p] for p in sizes
    }
    return {
        "command": command,
        "task": first["task"],
        "samples": first["samples"],
        "test_poses": first["test_poses"],
        "eval_seed": first["eval_seed"],
        "seeds": seeds,
        "overrides": list(first.get("overrides") or []),
        "rows": [
            {
                "train_poses": p,
                "test_mean": float(test[:, j].mean()),
                "test_std": float(test[:, j].std()),
                "train_mean": float(train[:, j].mean()),
                "fit_loss": float(np.mean(loss[p])),
            }
            for j, p in enumerate(sizes)
        ],
        "figure": f"{name}.png",
    }


def write_report(results: list[dict], out: Path, docs: Path, command: str, name: str) -> Path:
    """The fits' results in OUT, the figure and docs/NAME.md (data in OUT too)."""
    from lab.plots import plot_curves

    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(results, indent=1))
    data = report_data(results, command, name)
    sizes, _, test, train = _by_size(results)
    plot_curves(
        docs / "figures" / data["figure"],
        {"test poses": test, "training poses": train},
        x=np.array(sizes),
        title=f"{data['task']}: teacher imitation",
        xlabel="training poses (teacher-labelled)",
        ylabel="success rate",
    )
    return reports.write_report("imitation.md.j2", data, docs, name, out)
