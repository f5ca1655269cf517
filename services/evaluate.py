"""Evaluate and replay a run's global policy (needs the simulator: imports workers)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from pigps.interfaces import Simulator
from pigps.mdgps import derive_seed
from pigps.policy import GlobalPolicy
from services.checkpoint import load_vision_weights, read_arrays
from services.config import RunConfig, load_config
from services.eval_defaults import EVAL_SEED

EVAL_STREAM = 7  # seeds of evaluation poses: a stream training never draws from
# What a camera run's evaluation scenes look like: as the run trained, the task's plain
# colours and light, or visual randomisation's (workers.visuals, drawn per pose).
SCENES = ("as-trained", "plain", "randomised")


def checkpoint_path(run_dir: Path, iteration: int | None = None) -> Path:
    ckpts = run_dir / "checkpoints"
    if iteration is None:
        pointer = ckpts / "latest.json"
        if not pointer.exists():
            raise FileNotFoundError(f"{run_dir} has no checkpoint yet")
        return ckpts / json.loads(pointer.read_text())["file"]
    path = ckpts / f"iter_{iteration:04d}.safetensors"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    return path


def run_config(run_dir: Path) -> RunConfig:
    """The run's config.json; FileNotFoundError if run_dir is not a run directory."""
    config_file = run_dir / "config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    return load_config(config_file)


def load_policy(run_dir: Path, iteration: int | None = None) -> tuple[RunConfig, GlobalPolicy]:
    """The run's config and the global policy of a checkpoint (default: the latest)."""
    config = run_config(run_dir)
    policy = config.new_policy()
    policy.load_arrays(read_arrays(checkpoint_path(run_dir, iteration), "policy/"))
    return config, policy


def evaluation_poses(space, n: int, seed: int = EVAL_SEED) -> np.ndarray:
    return space.sample(np.random.default_rng(derive_seed(EVAL_STREAM, seed)), n)


def success_by_parameter(
    instances: np.ndarray, success: np.ndarray, space, bins: int = 3
) -> dict[str, list[dict]]:
    """Where the policy fails: the success rate over equal-width bins of each parameter.

    instances: [P, dP] poses, success: [P] bool, space: their InstanceSpace (names and
    bounds) -> {name: [{"low", "high", "poses", "success_rate" (None if no pose)}]}.
    """
    instances = np.atleast_2d(np.asarray(instances, dtype=np.float64))
    success = np.asarray(success, dtype=bool)
    if bins < 1 or instances.shape != (len(success), len(space.names)):
        raise ValueError(f"{bins} bins of poses {instances.shape} with success {success.shape}")
    table = {}
    for j, name in enumerate(space.names):
        edges = np.linspace(space.low[j], space.high[j], bins + 1)
        which = np.clip(np.searchsorted(edges, instances[:, j], side="right") - 1, 0, bins - 1)
        table[name] = [
            {
                "low": float(edges[b]),
                "high": float(edges[b + 1]),
                "poses": int(np.sum(which == b)),
                "success_rate": float(success[which == b].mean()) if np.any(which == b) else None,
            }
            for b in range(bins)
        ]
    return table


def success_at_edges(
    instances: np.ndarray, success: np.ndarray, space, within: float = 0.1
) -> dict[str, dict]:
    """Success near the range's faces against inside it: a pose is at an edge if any of its
    parameters lies within `within` of its range from the range's low or high end.

    instances: [P, dP] poses, success: [P] bool -> {"within": within, "edge": {"poses",
    "success_rate"}, "inside": {...}} (success_rate None where there is no pose).
    """
    instances = np.atleast_2d(np.asarray(instances, dtype=np.float64))
    success = np.asarray(success, dtype=bool)
    if not 0 < within < 0.5 or instances.shape != (len(success), len(space.names)):
        raise ValueError(
            f"edges within {within} of poses {instances.shape}, success {success.shape}"
        )
    span = space.high - space.low
    u = np.divide(instances - space.low, span, out=np.full(instances.shape, 0.5), where=span > 0)
    edge = (np.minimum(u, 1.0 - u) < within).any(axis=1)

    def cell(mask: np.ndarray) -> dict:
        rate = float(success[mask].mean()) if mask.any() else None
        return {"poses": int(mask.sum()), "success_rate": rate}

    return {"within": within, "edge": cell(edge), "inside": cell(~edge)}


def format_at_edges(table: dict[str, dict]) -> str:
    """`success within 10% of the range's edges (any parameter) 65% (48), inside 94% (52)`."""

    def rate(c: dict) -> str:
        return (
            "-" if c["success_rate"] is None else f"{c['success_rate']:.0%}"
        ) + f" ({c['poses']})"

    return (
        f"success within {table['within']:.0%} of the range's edges (any parameter) "
        f"{rate(table['edge'])}, inside {rate(table['inside'])}"
    )


def format_by_parameter(table: dict[str, list[dict]]) -> str:
    """One line per parameter: `yaw  -1.05..-0.35 42% (26)  ...` (no pose in a bin: -)."""
    lines = []
    for name, cells in table.items():
        parts = [
            f"{c['low']:.2f}..{c['high']:.2f} "
            + ("-" if c["success_rate"] is None else f"{c['success_rate']:.0%}")
            + f" ({c['poses']})"
            for c in cells
        ]
        lines.append(f"  {name:<6} " + "   ".join(parts))
    return "\n".join(lines)


def demonstrated_poses(run_dir: Path, iteration: int | None = None) -> np.ndarray:
    """The run's fixed (demonstrated) instances, as its checkpoint records them: [I, dP]."""
    arrays = read_arrays(checkpoint_path(run_dir, iteration), "fixed_instances")
    return np.atleast_2d(arrays[""])


def run_simulator(run_dir: Path, config: RunConfig, policy: GlobalPolicy | None = None):
    """The run's simulator; a camera run's observes through its pre-trained vision layers,
    or through `policy`'s own where it trained them (end-to-end)."""
    from workers.jobs import see_policy_vision
    from workers.tasks import make_simulator

    vision = load_vision_weights(run_dir)
    sim = make_simulator(config.task, config.task_options, vision[0] if vision else None)
    if policy is not None:
        see_policy_vision(sim, policy)
    return sim


def evaluate(
    run_dir: Path,
    poses: int,
    seed: int = EVAL_SEED,
    iteration: int | None = None,
    demonstrated: bool = False,
    scenes: str = "as-trained",
) -> dict:
    """The noiseless global policy on `poses` random poses of the full range, or on the
    run's demonstrated poses (does the policy reproduce what it was initialised from?).
    For the arm tasks, also how each rollout ended (`outcomes`) and the failures counted
    by outcome (`failures`, e.g. {"fell over": 3}); None for the point mass. For a camera
    run, also how far (m) the pose head put the object's points, from the first image, from
    where they were (`pose_errors`, per pose): failures of seeing or of acting?
    `scenes` (SCENES): a camera run evaluated on plain or randomised scenes, not as it
    trained; ValueError for a run without a camera."""
    from workers.tasks import close_simulator

    if scenes not in SCENES:
        raise ValueError(f"unknown scenes {scenes!r}; known: {', '.join(SCENES)}")
    config, policy = load_policy(run_dir, iteration)
    sim = run_simulator(run_dir, config, policy)
    try:
        return _evaluate(run_dir, sim, policy, poses, seed, iteration, demonstrated, scenes)
    finally:
        close_simulator(sim)


def _evaluate(
    run_dir: Path,
    sim: Simulator,
    policy: GlobalPolicy,
    poses: int,
    seed: int,
    iteration: int | None,
    demonstrated: bool,
    scenes: str,
) -> dict:
    from pigps.driver import evaluate_policy
    from pigps.policy import one_torch_thread

    if scenes != "as-trained":
        if getattr(sim, "eyes", None) is None:
            raise ValueError(f"--scenes {scenes}: {run_dir} is not a camera run")
        sim.visual_randomisation = scenes == "randomised"
    if demonstrated:
        test = demonstrated_poses(run_dir, iteration)
    else:
        test = evaluation_poses(sim.spec.instances, poses, seed)
    # One pose at a time: after each rollout the arm tasks say how it ended.
    results, outcomes, pose_errors = [], [], []
    # On one torch thread, as workers and the experiments' evaluations run: a door
    # rollout is not the same at two (pigps.policy.one_torch_thread).
    with one_torch_thread():
        for pose in test:
            results.append(evaluate_policy(sim, policy, pose[None]))
            outcomes.extend(getattr(sim, "last_outcomes", []))
            errors = getattr(sim, "last_pose_errors", None)
            if errors is not None:
                pose_errors.extend(errors.tolist())
    success = np.concatenate([r[0] for r in results])
    cost = np.concatenate([r[1] for r in results])
    space = sim.spec.instances
    by_parameter = success_by_parameter(test, success, space) if space.ordered else None
    at_edges = success_at_edges(test, success, space) if space.ordered else None
    failed = [o for o, ok in zip(outcomes, success, strict=False) if not ok]
    return {
        "run_dir": str(run_dir),
        "iteration": iteration,
        "poses": len(test),
        "demonstrated": demonstrated,
        "seed": None if demonstrated else seed,
        "randomised_scenes": bool(getattr(sim, "eyes", None) and sim.visual_randomisation),
        "success_rate": float(success.mean()),
        "mean_cost": float(cost.mean()),
        "success": success.tolist(),
        "costs": cost.tolist(),
        "instances": test.tolist(),
        "by_parameter": by_parameter,
        "at_edges": at_edges,
        "outcomes": outcomes or None,
        "failures": dict(Counter(failed)) if outcomes else None,
        "pose_errors": pose_errors or None,
    }


def replay(
    run_dir: Path,
    pose: np.ndarray | None,
    out: Path,
    iteration: int | None = None,
    camera: str = "overview",
) -> tuple[Path, bool]:
    """Render the noiseless policy on `pose` (default: the task's nominal pose) to a GIF."""
    from pigps.actors import policy_actor
    from workers.render import render_rollout
    from workers.tasks import close_simulator

    config, policy = load_policy(run_dir, iteration)
    sim = run_simulator(run_dir, config, policy)
    try:
        if not hasattr(sim, "model"):
            raise ValueError(f"task {config.task} has no MuJoCo scene to render")
        pose = sim.nominal if pose is None else np.asarray(pose, dtype=np.float64)
        if not sim.spec.instances.contains(pose):
            space = sim.spec.instances
            raise ValueError(
                f"pose {pose.tolist()} is outside {space.low.tolist()}..{space.high.tolist()}"
            )
        return render_rollout(sim, pose, policy_actor(policy, 0.0), out, camera=camera)
    finally:
        close_simulator(sim)


def parse_pose(text: str) -> list[float]:
    """'0.5,0,0.1' -> [0.5, 0.0, 0.1]; ValueError unless three comma-separated numbers."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"pose must be x,y,yaw, got {text!r}") from None
    if len(values) != 3:
        raise ValueError(f"pose must be x,y,yaw, got {text!r}")
    return values
