"""Where a run's global-sampling improvements go: PI²'s steps against the fit; and
which test poses several runs fail.

For every global-sampling iteration, on that iteration's training poses and without
noise: the policy that was sampled (`sampled`: on poses it has not been trained on),
that policy shifted by each pose's PI² feedforward terms (`stepped`: what the fit was
asked to imitate), the policy the fit produced (`fitted`) and the run's last policy
(`final`). A pose PI² could not improve shows in `stepped`; an improvement the fit did
not take up as `stepped` succeeding where `fitted` fails; one forgotten later as
`fitted` succeeding where `final` fails.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
from safetensors import safe_open

from pigps.actors import controller_actor, policy_actor
from pigps.interfaces import Actor
from pigps.policy import GlobalPolicy
from services.checkpoint import INSTANCES, read_arrays, read_instances
from services.evaluate import checkpoint_path, load_policy, run_config

POLICIES = ("sampled", "stepped", "fitted", "final")


def shifted_actor(policy: GlobalPolicy, feedforward: np.ndarray) -> Actor:
    """The noiseless policy plus PI²'s feedforward terms: u_t = f(o_t) + k_t.
    feedforward: [T, dU]."""

    def act(t: int, x: np.ndarray, o: np.ndarray, noise: np.ndarray) -> np.ndarray:
        return policy.mean_actions(o, t) + feedforward[t]

    return act


def _global_iterations(run_dir: Path) -> dict[int, int]:
    """{checkpoint j: its pose count} for the checkpoints that hold the PI² steps of
    global iteration j - 1 and whose sampled policy (checkpoint j - 1) exists."""
    found = {}
    for path in sorted((run_dir / "checkpoints").glob("iter_*.safetensors")):
        j = int(path.stem.split("_")[1])
        with safe_open(str(path), "np") as f:
            if "steps/params" not in f.keys():  # noqa: SIM118 - a safetensors handle
                continue
            count = f.get_slice("steps/params").get_shape()[0]
        if path.with_name(f"iter_{j - 1:04d}.safetensors").exists():
            found[j] = count
    return found


def step_outcomes(run_dir: Path, on_pose: Callable[[], None] | None = None) -> dict:
    """Each global iteration's poses rolled out by its sampled, stepped and fitted
    policies and the final one -> {"task", "iterations": [{iteration, poses, <policy>_success,
    <policy>_cost}], "totals": {<policy>: success rate}}. `on_pose` is called after
    each pose (progress)."""
    from workers.tasks import make_simulator

    config, final = load_policy(run_dir)
    sim = make_simulator(config.task, config.task_options)
    quiet = np.zeros((1, sim.spec.T, sim.spec.dU))
    policies: dict[int, GlobalPolicy] = {}  # one iteration's fitted is the next's sampled

    def policy(j: int) -> GlobalPolicy:
        if j not in policies:
            policies.clear()
            policies[j] = load_policy(run_dir, j)[1]
        return policies[j]

    iterations = []
    for j in _global_iterations(run_dir):
        steps = read_arrays(checkpoint_path(run_dir, j), "steps/")
        poses, feedforward = steps["params"], steps["feedforward"]
        sampled, fitted = policy(j - 1), policy(j)
        row: dict = {"iteration": j - 1, "poses": poses.tolist()}
        outcomes: dict[str, list] = {f"{p}_{m}": [] for p in POLICIES for m in ("success", "cost")}
        for pose, k in zip(poses, feedforward, strict=True):
            actors = {
                "sampled": policy_actor(sampled, 0.0),
                "stepped": shifted_actor(sampled, k),
                "fitted": policy_actor(fitted, 0.0),
                "final": policy_actor(final, 0.0),
            }
            for name, actor in actors.items():
                batch = sim.rollout(pose, actor, quiet)
                outcomes[f"{name}_success"].append(bool(batch.success[0]))
                outcomes[f"{name}_cost"].append(float(batch.costs.sum()))
            if on_pose is not None:
                on_pose()
        iterations.append({**row, **outcomes})
    if not iterations:
        raise ValueError(
            f"{run_dir} has no global-sampling iteration with its PI² steps checkpointed "
            "(runs before this version did not keep them)"
        )
    totals = {
        p: float(np.mean([s for it in iterations for s in it[f"{p}_success"]])) for p in POLICIES
    }
    return {
        "run_dir": str(run_dir),
        "task": config.task,
        "iterations": iterations,
        "totals": totals,
    }


def format_outcomes(result: dict) -> str:
    """One line per iteration: each pose as four marks (sampled, stepped, fitted, final)."""
    lines = ["iteration  per pose: sampled stepped fitted final (x success, . failure)"]
    for it in result["iterations"]:
        marks = [
            "".join("x" if it[f"{p}_success"][i] else "." for p in POLICIES)
            for i in range(len(it["poses"]))
        ]
        lines.append(f"{it['iteration']:>9}  {' '.join(marks)}")
    totals = result["totals"]
    lines.append("success over all: " + ", ".join(f"{p} {totals[p]:.0%}" for p in POLICIES))
    return "\n".join(lines)


def pose_count(run_dir: Path) -> int:
    """How many poses `step_outcomes` rolls out (for a progress bar)."""
    return sum(_global_iterations(run_dir).values())


def round_gains(run_dir: Path) -> dict[int, dict[str, int]]:
    """What the later PI² rounds of an `algorithm.pi2_rounds` run changed, pose by pose,
    from instances.csv: {round r >= 1: {poses, cheaper, more_successful, less_successful}},
    round r's samples against round 0's (the global policy's own). ValueError if the run
    has no later round."""
    if not (run_dir / INSTANCES).exists():
        raise FileNotFoundError(
            f"{run_dir} has no {INSTANCES}: not a run directory, or no iteration finished yet"
        )
    rows = read_instances(run_dir)
    first = {(r["iteration"], r["instance"]): r for r in rows if int(r.get("round") or 0) == 0}
    gains: dict[int, dict[str, int]] = {}
    for r in rows:
        later = int(r.get("round") or 0)
        if later == 0:
            continue
        base = first[r["iteration"], r["instance"]]
        cost, success = float(r["mean_cost"]), float(r["success_rate"])
        g = gains.setdefault(
            later, dict.fromkeys(("poses", "cheaper", "more_successful", "less_successful"), 0)
        )
        g["poses"] += 1
        g["cheaper"] += cost < float(base["mean_cost"])
        g["more_successful"] += success > float(base["success_rate"])
        g["less_successful"] += success < float(base["success_rate"])
    if not gains:
        raise ValueError(f"{run_dir} has no PI² round after the first (algorithm.pi2_rounds 1)")
    return gains


def hardest_poses(evaluations: list[dict]) -> list[dict]:
    """The test poses of several runs' `pigps eval` results (the same poses in each),
    hardest first -> [{pose, successes, runs, failures: {outcome: count}}]; ties keep the
    evaluation's order; `failures` counts how the failed runs ended (arm tasks). ValueError
    if the evaluations are not on the same poses."""
    if not evaluations:
        raise ValueError("no evaluation given")
    poses = np.asarray(evaluations[0]["instances"], dtype=float)
    for e in evaluations[1:]:
        other = np.asarray(e["instances"], dtype=float)
        if other.shape != poses.shape or not np.allclose(other, poses):
            raise ValueError(
                f"{e.get('run_dir')} was evaluated on other poses than "
                f"{evaluations[0].get('run_dir')}"
            )
    success = np.array([e["success"] for e in evaluations], dtype=bool)  # [runs, poses]
    rows = []
    for i, pose in enumerate(poses):
        ended = [
            e["outcomes"][i]
            for e, ok in zip(evaluations, success[:, i], strict=True)
            if e.get("outcomes") and not ok
        ]
        rows.append(
            {
                "pose": pose.tolist(),
                "successes": int(success[:, i].sum()),
                "runs": len(evaluations),
                "failures": dict(Counter(ended)),
            }
        )
    order = sorted(range(len(rows)), key=lambda i: rows[i]["successes"])
    return [rows[i] for i in order]


def teacher_success(
    run_dir: Path, poses: np.ndarray, on_pose: Callable[[], None] | None = None
) -> list[bool]:
    """The task's noiseless scripted demonstration, with the run's task options, on each
    pose: can the task be done there at all? A pose its inverse kinematics cannot reach
    fails. poses: [M, dP]; `on_pose` is called after each (progress). ValueError for a
    task without a scripted teacher."""
    from workers.tasks import make_simulator

    config = run_config(run_dir)
    sim = make_simulator(config.task, config.task_options)
    if not hasattr(sim, "demonstration"):
        raise ValueError(f"task {config.task!r} has no scripted teacher")
    quiet = np.zeros((1, sim.spec.T, sim.spec.dU))
    placed = []
    for pose in np.atleast_2d(poses):
        try:
            demo = sim.demonstration(pose, 1e-6)
        except ValueError:  # its inverse kinematics cannot reach the pose
            placed.append(False)
        else:
            placed.append(bool(sim.rollout(pose, controller_actor(demo), quiet).success[0]))
        if on_pose is not None:
            on_pose()
    return placed
