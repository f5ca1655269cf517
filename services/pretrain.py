"""Pre-training a run's vision layers (paper IV-D): labelled camera images, rendered by
the workers as image jobs (services.collect) and cached by what makes them, then the
paper's CNN fitted to the object's and the hand's poses; the weights, the per-epoch
held-out error and a figure go to RUN_DIR/pretrain/.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from pigps.mdgps import derive_seed
from services.collect import camera_samples, collect_with_workers
from services.config import RunConfig, VisionConfig

log = logging.getLogger("pigps.pretrain")

BATCH = 100  # images per image job (1.5 MB at 64x80)
_KIND_STREAM = {"objects": 21, "task": 22}


def vision_seed(config: RunConfig) -> int:
    """The seed of the run's images, their split and its vision layers."""
    seed = config.vision.seed
    return config.algorithm.seed if seed is None else seed


def dataset_key(config: RunConfig) -> dict:
    """What the images depend on: the task and its options, the camera (its pose in the
    model and the image size), the counts and the seed."""
    from workers.tasks import make_simulator, state_only

    sim = make_simulator(config.task, state_only(config.task_options))
    model = sim.model
    cam = model.camera("shoulder").id
    camera = np.concatenate([model.cam_pos[cam], model.cam_quat[cam], [model.cam_fovy[cam]]])
    v = config.vision
    options = state_only(config.task_options).model_dump()
    # How features are computed and used, and the cost, not the images.
    options.pop("final_l1_weight", None)
    options.pop("reach_weight", None)
    options.pop("vision_precision", None)
    options.pop("first_image", None)
    options.pop("camera_input", None)
    options.pop("camera_steps", None)
    if not options.get("bottle_label", False):  # the images of before the option had none
        options.pop("bottle_label", None)
    if not options.get("bottle_two_tone", False):
        options.pop("bottle_two_tone", None)
    if not options.get("camera_samples", 0):  # nor multisampling
        options.pop("camera_samples", None)
    return {
        "format": 1,
        "task": config.task,
        "task_options": options,
        "camera": [round(float(c), 9) for c in camera],
        "height": config.task_options.camera_height,
        "width": config.task_options.camera_width,
        "object_images": v.object_images,
        "task_images": v.task_images,
        "seed": vision_seed(config),
    }


def dataset_dir(data_root: Path, key: dict) -> Path:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return data_root / f"{key['task']}-{key['height']}x{key['width']}-{digest}"


def _render(job: tuple) -> tuple[np.ndarray, np.ndarray]:
    """One job's images rendered here, as a worker renders them (the reference)."""
    from workers.camera import Camera
    from workers.pose_data import render_batch
    from workers.tasks import make_simulator, read_options, state_only

    task, options, kind, seed, count, height, width = job
    chosen = state_only(read_options(task, options))
    sim = make_simulator(task, chosen)
    with Camera(sim.model, height, width, samples=camera_samples(chosen)) as camera:
        return render_batch(sim, camera, kind, seed, count)


def render_jobs(key: dict) -> list[tuple]:
    """The image jobs that make the dataset of `key`, each a deterministic batch:
    (task, options, kind, seed, count, height, width)."""
    jobs = []
    for kind, total in (("objects", key["object_images"]), ("task", key["task_images"])):
        for i, start in enumerate(range(0, total, BATCH)):
            seed = derive_seed(key["seed"], _KIND_STREAM[kind], i)
            count = min(BATCH, total - start)
            jobs.append(
                (key["task"], key["task_options"], kind, seed, count, key["height"], key["width"])
            )
    return jobs


def load_or_collect(
    config: RunConfig,
    data_root: Path,
    workers: int,
    on_batch: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, np.ndarray], Path, bool]:
    """The labelled images of `config` -> ({images [N, H, W, 3] uint8, labels [N, 18],
    kind [N] (0 objects, 1 task)}, the dataset's directory, whether it was reused).

    Rendered by `workers` worker processes as image jobs over Zenoh
    (`services.collect`) unless DATA_ROOT holds the same dataset; on_batch(done, total)
    as batches arrive."""
    key = dataset_key(config)
    where = dataset_dir(data_root, key)
    if (where / "key.json").exists() and json.loads((where / "key.json").read_text()) == key:
        return load_file(str(where / "images.safetensors")), where, True
    jobs = render_jobs(key)
    if not jobs:
        raise ValueError("vision.object_images and vision.task_images are both 0: no images")
    where.mkdir(parents=True, exist_ok=True)
    images, labels = collect_with_workers(config, jobs, workers, where, on_batch)
    kinds = [
        np.full(len(im), 0 if job[2] == "objects" else 1, np.uint8)
        for job, im in zip(jobs, images, strict=True)
    ]
    data = {
        "images": np.concatenate(images),
        "labels": np.concatenate(labels),
        "kind": np.concatenate(kinds),
    }
    save_file(data, str(where / "images.safetensors"))
    counts = {"objects": int((data["kind"] == 0).sum()), "task": int((data["kind"] == 1).sum())}
    (where / "key.json").write_text(json.dumps(key, indent=1))
    (where / "counts.json").write_text(json.dumps(counts))
    return data, where, False


def split(n: int, held_out: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the training and the held-out images (a seeded permutation)."""
    order = np.random.default_rng(derive_seed(seed, 23)).permutation(n)
    cut = max(1, round(n * held_out))
    return np.sort(order[cut:]), np.sort(order[:cut])


# Vision settings added after layers were first cached, with the default that keeps
# the earlier arithmetic: left out of the key at that default, so older layers still match.
_LATER_SETTINGS = {"offset_weight": 0.0, "dtype": "float32"}


def layers_name(v: VisionConfig) -> str:
    """The cache entry of the layers that these settings (seed included) train: the same
    images and settings give the same layers, so a later run copies them."""
    at_default = {k for k, d in _LATER_SETTINGS.items() if getattr(v, k) == d}
    # Retries change nothing unless the first try diverges, and a diverged try leaves no
    # layers to cache: they are never part of the key.
    settings = v.model_dump_json(exclude=at_default | {"divergence_retries"})
    return "trained-" + hashlib.sha256(settings.encode()).hexdigest()[:16]


def pretrain_run(
    config: RunConfig,
    run_dir: Path,
    data_root: Path,
    workers: int = 2,
    on_batch: Callable[[int, int], None] | None = None,
    on_epoch: Callable[[int, float, float, float], None] | None = None,
) -> dict:
    """Images (cached in DATA_ROOT), pre-training, and RUN_DIR/pretrain/: vision.safetensors
    (the network and the pose head; the network's digest in its metadata), metrics.csv
    (per epoch: training loss, held-out mean error of the object's and the hand's three
    points, metres) and heldout.png -> a summary."""
    import shutil

    import torch

    from pigps.vision import FeatureNet, PretrainDiverged, default_device, resolved_precision

    data, where, reused = load_or_collect(config, data_root, workers, on_batch)
    seed = vision_seed(config)
    device = default_device()
    # The layers are keyed by the arithmetic that trains them, not by "auto".
    arithmetic = resolved_precision(config.vision.dtype, device)
    v = config.vision.model_copy(update={"seed": seed, "dtype": arithmetic})
    out = run_dir / "pretrain"
    trained = where / layers_name(v)
    if (trained / "summary.json").exists():
        shutil.copytree(trained, out, dirs_exist_ok=True)
        summary = json.loads((trained / "summary.json").read_text())
        return {
            **summary,
            "reused_layers": True,
            "figure": str(out / "heldout.png"),
            "metrics": str(out / "metrics.csv"),
        }
    train_idx, held_idx = split(len(data["images"]), v.held_out, seed)
    torch.set_num_threads(v.threads)
    out.mkdir(parents=True, exist_ok=True)
    metrics = out / "metrics.csv"
    diverged: list[dict] = []
    lr = v.lr
    while True:
        net = FeatureNet(seed=seed).to(device)
        try:
            head, report = _pretrain_logged(
                net, data, train_idx, held_idx, v, lr, seed, metrics, on_epoch
            )
            break
        except PretrainDiverged as exc:
            diverged.append({"lr": lr, "error": str(exc)})
            if len(diverged) > v.divergence_retries:
                tries = "; ".join(f"at {d['lr']:g}: {d['error']}" for d in diverged)
                raise PretrainDiverged(
                    f"pre-training diverged on every try, {len(diverged)} ({tries})"
                ) from exc
            log.warning("%s; training again from the start at half of it", exc)
            lr /= 2
    net = net.cpu().freeze()
    head = head.cpu()
    arrays = {f"net/{k}": a for k, a in net.to_arrays().items()}
    arrays["head/weight"] = head.weight.detach().numpy().copy()
    arrays["head/bias"] = head.bias.detach().numpy().copy()
    save_file(arrays, str(out / "vision.safetensors"), metadata={"digest": net.digest()})
    by_kind = held_out_by_kind(net, head, data, held_idx)
    figure = plot_held_out(config, net, head, data["images"][held_idx], data["labels"][held_idx])
    figure_path = out / "heldout.png"
    figure.savefig(figure_path)
    import matplotlib.pyplot as plt

    plt.close(figure)
    summary = {
        "images": len(data["images"]),
        "held_out": len(held_idx),
        "dataset": str(where),
        "reused": reused,
        "object_error_m": report.object_error[-1],
        "hand_error_m": report.hand_error[-1],
        "by_kind": by_kind,
        "digest": net.digest(),
        # The layers are a function of the seed and of this (the order of the sums).
        "torch_threads": torch.get_num_threads(),
        "dtype": arithmetic,  # what trained them (vision.dtype = auto resolves per device)
        "lr": lr,  # vision.lr unless a try diverged
        "diverged": diverged,  # the tries that did, each its learning rate and error
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    shutil.copytree(out, trained, dirs_exist_ok=True)
    return {**summary, "reused_layers": False, "figure": str(figure_path), "metrics": str(metrics)}


def _pretrain_logged(
    net,
    data: dict,
    train_idx,
    held_idx,
    v: VisionConfig,
    lr: float,
    seed: int,
    metrics: Path,
    on_epoch: Callable[[int, float, float, float], None] | None,
):
    """One try of `pigps.vision.pretrain` at `lr`, its epochs written to `metrics` (a try
    starts the file afresh) -> (head, report); PretrainDiverged if it diverges."""
    from pigps.vision import pretrain

    with metrics.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["epoch", "train_loss", "object_error_m", "hand_error_m"])

        def epoch_done(epoch: int, loss: float, obj: float, hand: float) -> None:
            writer.writerow([epoch, loss, obj, hand])
            fh.flush()
            if on_epoch is not None:
                on_epoch(epoch, loss, obj, hand)

        return pretrain(
            net,
            data["images"][train_idx],
            data["labels"][train_idx],
            held_out=(data["images"][held_idx], data["labels"][held_idx]),
            epochs=v.epochs,
            batch_size=v.batch_size,
            lr=lr,
            offset_weight=v.offset_weight,
            dtype=v.dtype,
            seed=seed,
            on_epoch=epoch_done,
        )


def held_out_by_kind(net, head, data: dict[str, np.ndarray], held_idx: np.ndarray) -> dict:
    """The held-out errors (metres) of the object's and the hand's points on each kind of
    image: {"objects": {...}, "task": {...}}. The object images (the arm posed at random,
    the object at rest) are the closer to what the policy's first image shows."""
    import torch

    from pigps.vision import features, point_errors

    with torch.no_grad():
        predicted = head(torch.from_numpy(features(net, data["images"][held_idx]))).numpy()
    kinds = data["kind"][held_idx]
    out = {}
    for code, name in ((0, "objects"), (1, "task")):
        mask = kinds == code
        if mask.any():
            obj, hand = point_errors(predicted[mask], data["labels"][held_idx][mask])
            out[name] = {"images": int(mask.sum()), "object_error_m": obj, "hand_error_m": hand}
    return out


def plot_held_out(config: RunConfig, net, head, images: np.ndarray, labels: np.ndarray, n: int = 6):
    """Held-out images with the true (circles) and predicted (crosses) points of the
    object (blue) and the hand (orange), projected by the camera -> a matplotlib figure."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt
    import mujoco
    import torch

    from pigps.vision import features
    from workers.camera import Camera
    from workers.tasks import make_simulator, state_only

    sim = make_simulator(config.task, state_only(config.task_options))
    data = mujoco.MjData(sim.model)
    mujoco.mj_forward(sim.model, data)  # the camera is fixed in the world: any state projects
    with torch.no_grad():
        predicted = head(torch.from_numpy(features(net, images[:n]))).numpy()
    n = min(n, len(images))
    fig, axes = plt.subplots(1, n, figsize=(2.2 * n, 2.2), dpi=110, squeeze=False)
    options = config.task_options
    with Camera(
        sim.model, options.camera_height, options.camera_width, samples=camera_samples(options)
    ) as camera:
        for ax, image, true, guess in zip(axes[0], images[:n], labels[:n], predicted, strict=True):
            ax.imshow(image)
            for points, marker in ((true, "o"), (guess, "x")):
                px, _ = camera.project(data, points.reshape(6, 3))
                ax.scatter(px[:3, 0], px[:3, 1], marker=marker, s=18, color="tab:blue")
                ax.scatter(px[3:, 0], px[3:, 1], marker=marker, s=18, color="tab:orange")
            ax.set_axis_off()
    fig.suptitle("held-out images: true (o) and predicted (x) points, object / hand", fontsize=8)
    fig.tight_layout()
    return fig
