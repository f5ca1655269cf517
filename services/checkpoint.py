"""Checkpoints: safetensors of the algorithm's flat arrays plus a JSON pointer. No pickle."""

from __future__ import annotations

import csv
import json
import os
from dataclasses import MISSING, asdict, fields
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from pigps.lingauss import LinearGaussianController, controllers_from_arrays
from pigps.mdgps import InstanceUpdate, IterationReport

LATEST = "latest.json"
DEMOS = "demos.safetensors"
METRICS = "metrics.csv"
INSTANCES = "instances.csv"


def load_demos(run_dir: Path) -> tuple[np.ndarray, list[LinearGaussianController]] | None:
    """The run's recorded demonstrations (`pigps demos`), or None if it has none."""
    path = run_dir / DEMOS
    if not path.exists():
        return None
    return controllers_from_arrays(load_file(str(path)))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_suffix(".tmp")
    save_file({k: np.array(v, order="C") for k, v in arrays.items()}, str(tmp))
    os.replace(tmp, path)


def save_checkpoint(
    run_dir: Path,
    arrays: dict[str, np.ndarray],
    iteration: int,
    resume_only: tuple[str, ...] = (),
    keep_last: int | None = None,
    keep_every: int = 0,
) -> Path:
    """Write checkpoints/iter_NNNN.safetensors, then point latest.json at it (atomically).

    Arrays whose names start with a `resume_only` prefix (the replay buffer) matter only
    to resume from the latest checkpoint: once the new one is in place, the previous one
    is rewritten without them, so a run keeps every iteration's policy without storing
    its replay buffer once per iteration.

    Retention: with `keep_last` K, only the K newest checkpoints stay, and those of every
    `keep_every`-th iteration (0: none); None keeps every one.
    """
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    pointer = ckpt_dir / LATEST
    previous = json.loads(pointer.read_text())["file"] if pointer.exists() else None
    path = ckpt_dir / f"iter_{iteration:04d}.safetensors"
    _save_arrays(path, arrays)
    _atomic_write(pointer, json.dumps({"iteration": iteration, "file": path.name}))
    if resume_only and previous is not None and previous != path.name:
        old_path = ckpt_dir / previous
        old = load_file(str(old_path))
        if any(k.startswith(resume_only) for k in old):
            _save_arrays(old_path, {k: v for k, v in old.items() if not k.startswith(resume_only)})
    if keep_last is not None:
        _prune(ckpt_dir, keep_last, keep_every)
    return path


def _prune(ckpt_dir: Path, keep_last: int, keep_every: int) -> None:
    """Delete the checkpoints retention does not keep (the newest always stays)."""
    files = sorted(ckpt_dir.glob("iter_*.safetensors"))
    newest = {f.name for f in files[-max(keep_last, 1) :]}
    for f in files:
        iteration = int(f.stem.removeprefix("iter_"))
        if f.name not in newest and not (keep_every > 0 and iteration % keep_every == 0):
            f.unlink()


def load_latest(run_dir: Path) -> dict[str, np.ndarray] | None:
    """The newest checkpoint's arrays, or None if the run has none yet."""
    pointer = run_dir / "checkpoints" / LATEST
    if not pointer.exists():
        return None
    meta = json.loads(pointer.read_text())
    return load_file(str(run_dir / "checkpoints" / meta["file"]))


def _append_rows(path: Path, rows: list[dict]) -> None:
    """Append rows to a CSV file (header written once, from the first row). A run that
    a newer version resumes may log more columns: the file is then rewritten with them
    added to its header (empty in its earlier rows)."""
    if not rows:
        return
    old_header: list[str] = []
    if path.exists():
        with path.open(newline="") as fh:
            old_header = next(csv.reader(fh), [])
    added = [c for c in rows[0] if c not in old_header]
    if not old_header:  # a new (or empty) file
        mode, header = "w", list(rows[0])
    elif added:
        mode, header, rows = "w", old_header + added, [*_read_rows(path), *rows]
    else:
        mode, header = "a", old_header
    with path.open(mode, newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=header, restval="")
        if mode == "w":
            writer.writeheader()
        writer.writerows(rows)


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _truncate_rows(path: Path, iterations: int) -> list[dict[str, str]]:
    """Keep the rows of the first `iterations` iterations (column `iteration`)."""
    rows = [r for r in _read_rows(path) if int(float(r["iteration"])) < iterations]
    if rows:
        with path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    elif path.exists():
        path.unlink()
    return rows


def append_metrics(run_dir: Path, report: IterationReport, extra: dict[str, float]) -> None:
    """One CSV row per iteration in metrics.csv."""
    _append_rows(run_dir / METRICS, [{**asdict(report), **extra}])


def append_instances(run_dir: Path, rows: list[dict]) -> None:
    """One CSV row per instance and iteration in instances.csv (`instance_rows`)."""
    _append_rows(run_dir / INSTANCES, rows)


def instance_rows(
    iteration: int,
    names: tuple[str, ...],
    updates: list[tuple[np.ndarray, InstanceUpdate]],
    pi2_round: int = 0,
) -> list[dict]:
    """instances.csv's rows of one PI² round of one iteration: each instance's parameters
    and PI² step."""
    rows = []
    for params, u in updates:
        rows.append(
            {
                "iteration": iteration,
                "instance": u.instance,
                "round": pi2_round,
                **{name: float(v) for name, v in zip(names, params, strict=True)},
                "success_rate": u.success_rate,
                "mean_cost": u.mean_cost,
                "mean_kl": float(u.kl.mean()),
                "mean_eta": float(u.eta.mean()),
                "clamped_steps": u.clamped_steps,
            }
        )
    return rows


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    return _read_rows(run_dir / METRICS)


def read_instances(run_dir: Path) -> list[dict[str, str]]:
    return _read_rows(run_dir / INSTANCES)


def report_from_row(row: dict[str, str]) -> IterationReport:
    values = {}
    for f in fields(IterationReport):
        if f.name not in row and f.default is not MISSING:
            continue  # a column added since the run was made
        kind = {"int": int, "float": float}.get(str(f.type), str)
        values[f.name] = kind(float(row[f.name])) if kind is int else kind(row[f.name])
    return IterationReport(**values)


def truncate_logs(run_dir: Path, iterations: int) -> list[IterationReport]:
    """Keep the metrics and instance rows of the first `iterations` iterations (those
    written after the checkpoint belong to an iteration that will be redone); return
    the metrics as reports."""
    _truncate_rows(run_dir / INSTANCES, iterations)
    return [report_from_row(r) for r in _truncate_rows(run_dir / METRICS, iterations)]


def read_arrays(path: Path, prefix: str) -> dict[str, np.ndarray]:
    """The arrays of a checkpoint named `prefix`..., without it (the rest, such as the
    replay buffer, is not read)."""
    with safe_open(str(path), "np") as f:
        names = [k for k in f.keys() if k.startswith(prefix)]  # noqa: SIM118 - a safetensors handle
        return {k[len(prefix) :]: f.get_tensor(k) for k in names}


VISION = "pretrain/vision.safetensors"  # written by services.pretrain


def load_vision_weights(run_dir: Path) -> tuple[dict[str, np.ndarray], str] | None:
    """The run's frozen vision layers and pose head ("net/...", "head/...") and their
    digest, checked against the weights; None if the run has none. ValueError if the
    file's digest is not its weights' (a corrupt or edited file)."""
    from pigps.vision import FeatureNet

    path = run_dir / VISION
    if not path.exists():
        return None
    with safe_open(str(path), "np") as f:
        arrays = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - a safetensors handle
        stated = (f.metadata() or {}).get("digest", "")
    net = FeatureNet()
    net.load_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("net/")})
    if net.digest() != stated:
        raise ValueError(f"{path}: its weights' digest is not the one it states")
    return arrays, stated
