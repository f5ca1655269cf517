"""What a linear pose head could reach from perfect feature points: the object's points
projected into the camera at random poses of the range, mapped back to the world by
least squares.

Run: python scripts/pose_floor.py [--task bottle] [--height 64 --width 80] [--poses 4000]

Printed, on the last quarter of the poses (fitted on the rest): how many pixels apart the
object's first two points are in the image (for the bottle, its centre and the point
3 cm along its long side, which carries the yaw), and the mean error (cm) of each of the
three points when the head sees (a) the first point's pixel alone, as it would if the
yaw were not seen, and (b) all three points' pixels.
"""

from __future__ import annotations

import argparse

import numpy as np

from pigps.tasks.arm import SPECS
from workers.camera import Camera
from workers.tasks import make_simulator


def projected(task: str, height: int, width: int, poses: int, seed: int):
    """-> world points [poses, 9] and their pixels [poses, 6] at uniform random poses."""
    sim = make_simulator(task, {"camera_height": height, "camera_width": width})
    camera = Camera(sim.model, height, width)
    space = SPECS[task].instances
    low, high = np.asarray(space.low), np.asarray(space.high)
    rng = np.random.default_rng(seed)
    world, pixels = [], []
    for _ in range(poses):
        params = low + rng.random(len(low)) * (high - low)
        sim.apply_instance(params)
        data = sim.new_data(params)
        points = sim.object_points(data)
        world.append(points.ravel())
        pixels.append(camera.project(data, points)[0].ravel())
    camera.close()
    return np.array(world), np.array(pixels)


def linear_errors(pixels: np.ndarray, world: np.ndarray) -> np.ndarray:
    """pixels [N, k], world [N, 9] -> the held-out mean error (m) of each of the 3 points
    under the least-squares affine map fitted on the first three quarters."""
    A = np.c_[pixels, np.ones(len(pixels))]
    cut = 3 * len(A) // 4
    W, *_ = np.linalg.lstsq(A[:cut], world[:cut], rcond=None)
    miss = (A[cut:] @ W - world[cut:]).reshape(-1, 3, 3)
    return np.linalg.norm(miss, axis=-1).mean(axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="bottle", choices=sorted(SPECS))
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument("--poses", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    world, pixels = projected(args.task, args.height, args.width, args.poses, args.seed)
    apart = np.linalg.norm(pixels[:, 2:4] - pixels[:, :2], axis=1).mean()
    print(f"{args.task} at {args.height}x{args.width}, {args.poses} poses")
    print(f"first two points {apart:.2f} px apart in the image")
    for name, columns in (("first point's pixel alone", slice(0, 2)), ("all three", slice(None))):
        errors = 100 * linear_errors(pixels[:, columns], world)
        per_point = ", ".join(f"{e:.2f}" for e in errors)
        print(f"{name}: points {per_point} cm, mean {errors.mean():.2f} cm")


if __name__ == "__main__":
    main()
