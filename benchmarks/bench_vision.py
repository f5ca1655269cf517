"""A camera job against a state job: one 10-sample door job (100 steps) on one core.

Run: python -m benchmarks.bench_vision [--samples 10 --repeats 7 --height 64 --width 80]

Both jobs roll out the same noisy global policy (the door preset's 2 x 128 network) on
the same pose; the camera job renders the 10 samples every control step and runs the
vision layers on the batch (pigps.vision, random weights: the speed does not depend on
them). Printed: the seconds of each job (the median of the repeats, the two jobs run
alternately, after one of each to warm up), the camera job's split into physics,
rendering, the vision layers and the policy, the ratio camera / state, with the vision
layers in float32 (the default) and, where the processor has it natively, in bfloat16
(task option `vision_precision`), and observing only the pose head's estimate from the
first image (task option `camera_input = "pose"`, the door preset's); labelled
pre-training images rendered per second on one core; the bytes of one job on the wire
with the feature points (as sent) against raw images. With --digest: only the
observation digests of a few camera jobs (`observation_digests`), to compare checkouts:
`PYTHONPATH=OTHER_CHECKOUT python benchmarks/bench_vision.py --digest` runs this
script on the other checkout's code.
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import time

import numpy as np
import torch

import workers  # noqa: F401 - the GL backend, before mujoco
from pigps.actors import policy_actor
from pigps.policy import GlobalPolicy
from pigps.vision import POSE_DIM, FeatureNet, inference_dtype
from proto.arrays import WireArray
from proto.codec import encode
from proto.messages import TrajectoryBatch
from workers.bottle import BottleTask
from workers.camera import Camera
from workers.door import DoorTask
from workers.eyes import Eyes
from workers.pose_data import render_batch


def _timed_actor(actor, spent: list[float]):
    def act(t, X, O, noise):
        start = time.perf_counter()
        u = actor(t, X, O, noise)
        spent[0] += time.perf_counter() - start
        return u

    return act


def job_seconds(task: DoorTask, samples: int, repeats: int) -> tuple[float, dict]:
    """Mean seconds of one job over the repeats, and its mean split."""
    policy = GlobalPolicy.for_task(task.spec, (128, 128), False)
    pose = task.spec.instances.center
    noise = np.random.default_rng(0).standard_normal((samples, task.T, task.spec.dU))
    task.rollout(pose, policy_actor(policy, 1.0), noise)  # warm up (first GL and CNN calls)
    totals = {"render": 0.0, "vision layers": 0.0, "policy": 0.0, "physics and the rest": 0.0}
    elapsed, batch = 0.0, None
    for _ in range(repeats):
        spent = [0.0]
        if task.eyes is not None:
            task.eyes.timing.render_s = task.eyes.timing.cnn_s = 0.0
        start = time.perf_counter()
        batch = task.rollout(pose, _timed_actor(policy_actor(policy, 1.0), spent), noise)
        seconds = time.perf_counter() - start
        render = task.eyes.timing.render_s if task.eyes else 0.0
        cnn = task.eyes.timing.cnn_s if task.eyes else 0.0
        elapsed += seconds
        totals["render"] += render
        totals["vision layers"] += cnn
        totals["policy"] += spent[0]
        totals["physics and the rest"] += seconds - render - cnn - spent[0]
    split = {part: value / repeats for part, value in totals.items()}
    return elapsed / repeats, {"split": split, "batch": batch}


def wire_bytes(batch, raw_images: bool, height: int, width: int) -> int:
    n, T = batch.X.shape[:2]
    O = np.zeros((n, T, height * width * 3), np.uint8) if raw_images else batch.O
    message = TrajectoryBatch(
        run_id="bench",
        job_id="it0:inst0",
        iteration=0,
        instance=0,
        X=WireArray.of(batch.X),
        U=WireArray.of(batch.U),
        O=WireArray.of(O),
        costs=WireArray.of(batch.costs),
        success=WireArray.of(batch.success),
    )
    return len(encode(message))


def observation_digests(height: int, width: int) -> dict[str, str]:
    """sha256 of the observations of 4-sample camera jobs (door and bottle, plain and
    randomised scenes) through seeded layers moved off their initial weights: equal
    digests from two checkouts mean that their camera pipelines agree bit for bit."""
    digests = {}
    for name, make in (("door", DoorTask), ("bottle", BottleTask)):
        for randomised in (False, True):
            task = make()
            net = FeatureNet(seed=2)
            with torch.no_grad():
                generator = torch.Generator().manual_seed(0)
                for p in net.parameters():
                    p.add_(0.1 * torch.randn(p.shape, generator=generator))
            head = torch.nn.Linear(64, POSE_DIM)
            task.use_vision(Eyes(task, net, height, width, head))
            task.visual_randomisation = randomised
            policy = GlobalPolicy.for_task(task.spec, (128, 128), False)
            noise = np.random.default_rng(0).standard_normal((4, task.T, task.spec.dU))
            batch = task.rollout(task.spec.instances.center, policy_actor(policy, 1.0), noise)
            key = f"{name}, {'randomised' if randomised else 'plain'} scene"
            digests[key] = hashlib.sha256(np.ascontiguousarray(batch.O).tobytes()).hexdigest()
    return digests


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument(
        "--digest", action="store_true", help="print the camera jobs' observation digests only"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)  # as a worker runs it: one core
    if args.digest:
        for key, digest in observation_digests(args.height, args.width).items():
            print(f"{key:<28} {digest}")
        return

    state_task = DoorTask()
    precisions = ["float32"]
    if inference_dtype("auto") == torch.bfloat16:
        precisions.append("bfloat16")
    camera_tasks = {}
    for precision in precisions:
        camera_tasks[precision] = task = DoorTask()
        task.use_vision(Eyes(task, FeatureNet(), args.height, args.width, precision=precision))
    # The door preset's camera input: the pose head's estimate, from the first image only.
    camera_tasks["pose only"] = task = DoorTask()
    head = torch.nn.Linear(64, POSE_DIM)
    task.use_vision(Eyes(task, FeatureNet(), args.height, args.width, head, camera_input="pose"))
    # The jobs alternate, `repeats` times: this machine's speed drifts by tens of per
    # cent over a minute, which a ratio of jobs run far apart would carry.
    state_runs, camera_runs = [], {p: [] for p in camera_tasks}
    for _ in range(args.repeats):
        state_runs.append(job_seconds(state_task, args.samples, 1))
        for precision, task in camera_tasks.items():
            camera_runs[precision].append(job_seconds(task, args.samples, 1))
    state_s = statistics.median(r[0] for r in state_runs)
    print(
        f"{args.samples}-sample door job, {args.height}x{args.width}, one core "
        f"(medians of {args.repeats}):"
    )
    print(f"  state-based          {state_s:6.2f} s")
    for precision, runs in camera_runs.items():
        camera_s = statistics.median(r[0] for r in runs)
        ratios = [c[0] / st[0] for st, c in zip(state_runs, runs, strict=True)]
        print(
            f"  camera, {precision:<9}    {camera_s:6.2f} s  ({camera_s / state_s:.1f}x; "
            f"{min(ratios):.1f}x-{max(ratios):.1f}x pair by pair)"
        )
        for part in runs[0][1]["split"]:
            seconds = statistics.median(r[1]["split"][part] for r in runs)
            print(f"    {part:<22} {seconds:6.2f} s")
    camera = camera_runs["float32"][-1][1]

    with Camera(state_task.model, args.height, args.width) as cam:
        start = time.perf_counter()
        images, _ = render_batch(state_task, cam, "objects", 0, 200)
        objects_rate = len(images) / (time.perf_counter() - start)
        start = time.perf_counter()
        images, _ = render_batch(state_task, cam, "task", 0, 200)
        task_rate = len(images) / (time.perf_counter() - start)
    print(
        f"labelled images per second, one core: {objects_rate:.0f} (objects), "
        f"{task_rate:.0f} (task)"
    )

    batch = camera["batch"]
    features = wire_bytes(batch, False, args.height, args.width)
    raw = wire_bytes(batch, True, args.height, args.width)
    print(
        f"bytes of one job on the wire: {features / 1e6:.2f} MB with feature points "
        f"(float64), {raw / 1e6:.1f} MB with raw images ({raw / features:.0f}x)"
    )


if __name__ == "__main__":
    main()
