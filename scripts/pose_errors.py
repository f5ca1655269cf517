"""A run's pre-trained pose head on its held-out images, point by point.

Run: python scripts/pose_errors.py RUN_DIR [--data-dir runs/datasets]
     python scripts/pose_errors.py RUN_DIR --task bottle [--set KEY=VALUE ...]

RUN_DIR is a camera run of `pigps train` (its config.json and pretrain/), or the run
directory of `pigps pretrain TASK --set ...`, given the same task and overrides (it keeps
no config); its images are read from the cache pre-training keeps in --data-dir, and the
held-out tenth is the one pre-training held out. Printed: the mean error (cm) of each
of the object's three points and of the hand's, and how far (degrees) the yaw read from
the predicted object points (`pose_from_points`) is from the true one, next to the yaw
error of a constant guess (the held-out images' mean yaw), which sees nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file

from pigps.vision import features
from services.config import resolve_config
from services.evaluate import run_config
from services.pretrain import dataset_dir, dataset_key, split, vision_seed
from workers.eyes import load_vision
from workers.tasks import make_simulator, state_only


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--data-dir", type=Path, default=Path("runs/datasets"))
    parser.add_argument("--task", help="A `pigps pretrain` run directory's task.")
    parser.add_argument(
        "--set", action="append", default=[], help="... and its overrides, KEY=VALUE."
    )
    args = parser.parse_args()
    if (args.run_dir / "config.json").exists():
        if args.task or args.set:
            parser.error("a `pigps train` run has its own config: no --task or --set")
        config = run_config(args.run_dir)
    elif args.task:
        config = resolve_config(None, args.set, args.task)
    else:
        parser.error(f"{args.run_dir} has no config.json: give the pretrain run's --task")
    where = dataset_dir(args.data_dir, dataset_key(config))
    if not (where / "images.safetensors").exists():
        raise SystemExit(f"no cached images for this run in {where}")
    data = load_file(str(where / "images.safetensors"))
    _, held = split(len(data["images"]), config.vision.held_out, vision_seed(config))
    net, head = load_vision(load_file(str(args.run_dir / "pretrain" / "vision.safetensors")))
    with torch.no_grad():
        predicted = head(torch.from_numpy(features(net, data["images"][held]))).numpy()
    predicted = predicted.astype(np.float64).reshape(-1, 6, 3)
    true = data["labels"][held].astype(np.float64).reshape(-1, 6, 3)
    error = 100 * np.linalg.norm(predicted - true, axis=-1)  # [B, 6] cm
    task = make_simulator(config.task, state_only(config.task_options))

    def yaw_of(points: np.ndarray) -> np.ndarray:  # [B, 6, 3] -> [B]
        return np.array([task.pose_from_points(p[:3])[2] for p in points])

    yaw = np.stack([yaw_of(predicted), yaw_of(true)], axis=1)
    wrapped = np.angle(np.exp(1j * (yaw[:, 0] - yaw[:, 1])))
    blind = np.angle(np.exp(1j * (yaw[:, 1].mean() - yaw[:, 1])))
    print(f"{len(held)} held-out images of {where.name}")
    print("object points (cm):", ", ".join(f"{e:.2f}" for e in error[:, :3].mean(axis=0)))
    print(f"object, mean of the three: {error[:, :3].mean():.2f} cm")
    print(f"hand, mean of the three: {error[:, 3:].mean():.2f} cm")
    print(
        f"yaw from the predicted points: {np.degrees(np.abs(wrapped)).mean():.1f} deg off "
        f"(a constant guess: {np.degrees(np.abs(blind)).mean():.1f} deg)"
    )


if __name__ == "__main__":
    main()
