"""Where a `gym:Pusher-v5` run's return goes: reaching the object, pushing it, effort.

Run: python scripts/pusher_breakdown.py RUN_DIR [--episodes 30] [--iteration K]
     python scripts/pusher_breakdown.py --ppo STEPS [--seed S] [--episodes 30]

RUN_DIR is a run of `pigps train gym:Pusher-v5`. Printed, noiseless, for the global
policy and for zero actions on the first --episodes validation instances (`pigps eval`'s
validation split, which only chooses settings) and for each fixed instance's local
controller on its own instance: the mean return and its three parts (Pusher's
reward_dist, the object's distance to the goal; reward_near, half the fingertip's
distance to the object; reward_ctrl, the effort), the closest the fingertip came to the
object, how far the object moved, its distance to the goal at the start and the end,
and the local controllers' mean noise variance per action dimension.

With --ppo, instead of a run: Stable-Baselines3's PPO with its defaults, trained for STEPS
environment steps from --seed as `pigps experiment gym` trains it (one torch thread, the
same chunks; `pip install -e .[bench]`), then its deterministic policy on the same
instances.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from safetensors.numpy import load_file

from pigps.lingauss import LinearGaussianController
from pigps.policy import one_torch_thread
from services.eval_defaults import SPLITS
from services.evaluate import checkpoint_path, evaluation_poses, load_policy
from workers.gym_tasks import SEED_SPACE, reset_seed

PARTS = ("reward_dist", "reward_near", "reward_ctrl")


def episode(env: gym.Env, seed: int, act) -> dict[str, float]:
    """One noiseless episode from reset(seed); act(t, obs) -> action."""
    obs, _ = env.reset(seed=seed)
    sim = env.unwrapped
    start = sim.get_body_com("object").copy()
    goal = sim.get_body_com("goal").copy()
    out = dict.fromkeys(PARTS, 0.0) | {"return": 0.0, "closest": np.inf}
    low, high = env.action_space.low, env.action_space.high
    for t in range(sim.spec.max_episode_steps or 100):
        obs, reward, _, truncated, info = env.step(np.clip(act(t, obs), low, high))
        out["return"] += reward
        for part in PARTS:
            out[part] += info[part]
        tip = np.linalg.norm(sim.get_body_com("object") - sim.get_body_com("tips_arm"))
        out["closest"] = min(out["closest"], tip)
        if truncated:
            break
    end = sim.get_body_com("object")
    out |= {
        "moved": float(np.linalg.norm(end - start)),
        "start": float(np.linalg.norm(start - goal)),
        "end": float(np.linalg.norm(end - goal)),
    }
    return out


def summary(name: str, rows: list[dict[str, float]]) -> str:
    m = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    return (
        f"{name} ({len(rows)} episodes): return {m['return']:.2f} = dist {m['reward_dist']:.2f}"
        f" + near {m['reward_near']:.2f} + ctrl {m['reward_ctrl']:.2f}; fingertip came within"
        f" {100 * m['closest']:.1f} cm of the object, which moved {100 * m['moved']:.1f} cm:"
        f" {100 * m['start']:.1f} -> {100 * m['end']:.1f} cm from the goal"
    )


def validation_seeds(n: int) -> list[int]:
    split = SPLITS["validation"]
    return [reset_seed(p) for p in evaluation_poses(SEED_SPACE, split.poses, split.seed)][:n]


def ppo_breakdown(steps: int, seed: int, episodes: int) -> None:
    try:
        import stable_baselines3
    except ImportError:
        raise SystemExit("--ppo needs Stable-Baselines3: pip install -e .[bench]") from None
    import torch
    from rich.progress import track

    from lab.experiments.gymnasium import CURVE_POINTS

    torch.set_num_threads(1)
    model = stable_baselines3.PPO(
        "MlpPolicy", gym.make("Pusher-v5"), seed=seed, device="cpu", verbose=0
    )
    # In the report's chunks (`lab.experiments.gymnasium.sb3_run` evaluates between them):
    # PPO collects whole rollouts, so one learn(steps) would train differently.
    for k in track(range(1, CURVE_POINTS + 1), description=f"PPO, {steps:,} steps"):
        model.learn(steps * k // CURVE_POINTS - model.num_timesteps, reset_num_timesteps=False)
    env = gym.make("Pusher-v5")
    rows = [
        episode(env, s, lambda t, o: model.predict(o, deterministic=True)[0])
        for s in validation_seeds(episodes)
    ]
    print(summary(f"PPO, {steps:,} steps, seed {seed}, validation instances", rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, nargs="?")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--iteration", type=int, default=None)
    parser.add_argument("--ppo", type=int, default=None, metavar="STEPS")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not 1 <= args.episodes <= SPLITS["validation"].poses:
        parser.error(f"--episodes must be 1-{SPLITS['validation'].poses}, the validation split")
    if args.ppo is not None and args.ppo < 1:
        parser.error("--ppo STEPS must be at least 1")
    if args.ppo is not None:
        ppo_breakdown(args.ppo, args.seed, args.episodes)
        return
    if args.run_dir is None:
        parser.error("give a RUN_DIR or --ppo STEPS")
    try:
        config, policy = load_policy(args.run_dir, args.iteration)
    except FileNotFoundError as exc:
        raise SystemExit(str(exc)) from None
    if config.task != "gym:Pusher-v5":
        raise SystemExit(f"{args.run_dir} is a {config.task} run, not gym:Pusher-v5")
    arrays = load_file(str(checkpoint_path(args.run_dir, args.iteration)))
    env = gym.make("Pusher-v5")
    seeds = validation_seeds(args.episodes)
    with one_torch_thread():
        rows = [
            episode(env, s, lambda t, o: policy.mean_actions(o[None].astype(np.float64), t)[0])
            for s in seeds
        ]
    print(summary("global policy, validation instances", rows))
    still = np.zeros(env.action_space.shape)
    zero = [episode(env, s, lambda t, o: still) for s in seeds]
    print(summary("zero actions, the same instances", zero))
    log = np.genfromtxt(args.run_dir / "instances.csv", delimiter=",", names=True, ndmin=1)
    first = log[log["iteration"] == log["iteration"].min()]  # the fixed instances' seeds
    local, variance = [], []
    noiseless = np.zeros((1, *env.action_space.shape))
    for i, seed in zip(first["instance"].astype(int), first["reset_seed"], strict=True):
        prefix = f"local/{i}/"
        c = LinearGaussianController.from_arrays(
            {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
        )
        local.append(episode(env, int(seed), lambda t, o, c=c: c.act(t, o[None], noiseless)[0]))
        variance.append(np.trace(c.C, axis1=1, axis2=2).mean() / c.C.shape[1])
    print(summary("local controllers, their own instances", local))
    print(f"local controllers' noise variance: {np.mean(variance):.4f} per action dimension")


if __name__ == "__main__":
    main()
