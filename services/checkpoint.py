"""Checkpoints: safetensors of the algorithm's flat arrays plus a JSON pointer. No pickle."""

from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from pigps.lingauss import LinearGaussianController, controllers_from_arrays
from pigps.mdgps import IterationReport

LATEST = "latest.json"
DEMOS = "demos.safetensors"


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


def save_checkpoint(run_dir: Path, arrays: dict[str, np.ndarray], iteration: int,
                    resume_only: tuple[str, ...] = ()) -> Path:  # fmt: skip
    """Write checkpoints/iter_NNNN.safetensors, then point latest.json at it (atomically).

    Arrays whose names start with a `resume_only` prefix (the replay buffer) matter only
    to resume from the latest checkpoint: once the new one is in place, the previous one
    is rewritten without them, so a run keeps every iteration's policy without storing
    its replay buffer once per iteration.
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
    return path


def load_latest(run_dir: Path) -> dict[str, np.ndarray] | None:
    """The newest checkpoint's arrays, or None if the run has none yet."""
    pointer = run_dir / "checkpoints" / LATEST
    if not pointer.exists():
        return None
    meta = json.loads(pointer.read_text())
    return load_file(str(run_dir / "checkpoints" / meta["file"]))


def append_metrics(run_dir: Path, report: IterationReport, extra: dict[str, float]) -> None:
    """One CSV row per iteration in metrics.csv (header written once)."""
    path = run_dir / "metrics.csv"
    row = {**asdict(report), **extra}
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def report_from_row(row: dict[str, str]) -> IterationReport:
    values = {}
    for f in fields(IterationReport):
        kind = {"int": int, "float": float}.get(str(f.type), str)
        values[f.name] = kind(float(row[f.name])) if kind is int else kind(row[f.name])
    return IterationReport(**values)


def truncate_metrics(run_dir: Path, iterations: int) -> list[IterationReport]:
    """Keep the rows of the first `iterations` iterations; return them as reports."""
    rows = [r for r in read_metrics(run_dir) if int(float(r["iteration"])) < iterations]
    path = run_dir / "metrics.csv"
    if rows:
        with path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    elif path.exists():
        path.unlink()
    return [report_from_row(r) for r in rows]
