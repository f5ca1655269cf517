"""Why a camera policy holds the bottle still: its actions with and without the image.

Run: python scripts/probe_hold.py RUN_DIR EVAL_JSON [--steps 80,100,120] [--poses 6]

EVAL_JSON is a `pigps eval RUN_DIR ...` result of the same run (its poses and how each
rollout ended). For up to `--poses` poses that ended "still held" and as many that ended
"placed", the noiseless policy is rolled out again (printed: the first step its finger
force closes the hand, and the first step the bottle is 2 cm above where it started,
from the rollout's actions replayed); at each of `--steps` it is asked for
its action on the state it reached twice: as it is, and with the current image's 64
feature points at the fit's normalisation mean (what the policy saw on average). Printed:
the shoulder's torque (joint 2; negative lifts the hand) both ways, per pose and step,
and its mean over the still-held and over the placed poses. A policy that lifts once the
feature points stop telling it where the bottle is keyed on the image, not the time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pigps.actors import policy_actor
from pigps.policy import one_torch_thread
from services.evaluate import load_policy, run_simulator
from workers.tasks import close_simulator

SHOULDER = 1  # the action's index of joint 2
FINGER = 7  # the finger force's (positive closes)
FEATURES = 64  # the current image's feature points lead a camera observation


def first_lift(sim, pose: np.ndarray, U: np.ndarray, height: float = 0.02) -> int | None:
    """The first step after which the bottle is `height` above its start, replaying one
    rollout's actions U: [T, dU] one control step each; None if never."""
    data = sim.new_data(pose)
    start = data.xpos[sim.bottle][2]
    for t, u in enumerate(U):
        sim.step(data, u)
        if data.xpos[sim.bottle][2] > start + height:
            return t
    return None


def probe(run_dir: Path, evaluation: dict, steps: list[int], poses: int) -> dict[str, list]:
    """-> {"still held" | "placed": [(pose index, step, torque as is, torque at the mean)]};
    prints each pose's closing and lifting steps."""
    config, policy = load_policy(run_dir)
    if config.task != "bottle":
        raise SystemExit(f"{run_dir} is a {config.task} run: the probe is of the bottle's lift")
    if config.task_options.observation != "vision" or config.task_options.camera_input == "pose":
        raise SystemExit(f"{run_dir} is not a camera run that sees feature points")
    sim = run_simulator(run_dir, config, policy)
    found: dict[str, list] = {"still held": [], "placed": []}
    try:
        with one_torch_thread():
            for outcome, rows in found.items():
                chosen = [i for i, o in enumerate(evaluation["outcomes"]) if o == outcome]
                for i in chosen[:poses]:
                    pose = np.asarray(evaluation["instances"][i])
                    noise = np.zeros((1, sim.T, sim.spec.dU))
                    batch = sim.rollout(pose, policy_actor(policy, 0.0), noise)
                    closes = np.flatnonzero(batch.U[0, :, FINGER] > 0)
                    print(
                        f"  {outcome:10s} pose {i:3d}: the hand closes at step "
                        f"{closes[0] if len(closes) else None}, the bottle 2 cm up at step "
                        f"{first_lift(sim, pose, batch.U[0])}"
                    )
                    for t in steps:
                        o = batch.O[0, t].copy()
                        as_is = policy.mean_actions(o[None], np.array([t]))[0, SHOULDER]
                        o[:FEATURES] = policy.obs_mean[:FEATURES]
                        blind = policy.mean_actions(o[None], np.array([t]))[0, SHOULDER]
                        rows.append((i, t, float(as_is), float(blind)))
    finally:
        close_simulator(sim)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("evaluation", type=Path)
    parser.add_argument("--steps", default="80,100,120")
    parser.add_argument("--poses", type=int, default=6)
    args = parser.parse_args()
    evaluation = json.loads(args.evaluation.read_text())
    if not evaluation.get("outcomes"):
        raise SystemExit(f"{args.evaluation} says nothing of how rollouts ended (an arm task's)")
    steps = [int(s) for s in args.steps.split(",")]
    if not all(0 <= t < 200 for t in steps) or args.poses < 1:
        raise SystemExit("--steps are steps of the bottle's 200 (0-199); --poses at least 1")
    found = probe(args.run_dir, evaluation, steps, args.poses)
    print("shoulder torque (joint 2, N m; negative lifts): as the policy sees the image / with")
    print("the current image's feature points at the fit's mean")
    for outcome, rows in found.items():
        for i, t, as_is, blind in rows:
            print(f"  {outcome:10s} pose {i:3d} step {t:3d}: {as_is:6.2f} / {blind:6.2f}")
        if rows:
            a, b = np.mean([r[2] for r in rows]), np.mean([r[3] for r in rows])
            poses = len({r[0] for r in rows})
            print(f"  {outcome}: mean {a:.2f} / {b:.2f} over {len(rows)} states of {poses} poses")


if __name__ == "__main__":
    main()
