"""What a run was made with: `environment.json` in its run directory.

A run repeats exactly on one machine, but not necessarily on another CPU or with other
library builds (docs/bottle_variants.md), so the learner records its software and CPU
each time it starts: a resumed run may go on elsewhere.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import torch
from threadpoolctl import threadpool_info

from pigps.vision import resolved_precision

ENVIRONMENT = "environment.json"
PACKAGES = ("pigps", "numpy", "torch", "mujoco", "eclipse-zenoh", "scipy")


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _git(directory: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args], cwd=directory, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def source_state(directory: Path, tracked: str) -> tuple[str | None, list[str] | None]:
    """(commit, tracked files changed since it) of the git checkout holding `directory`,
    if it tracks the file `tracked` there (an installed copy inside some other
    repository does not); (None, None) otherwise. The changed paths are relative to the
    checkout's root: a run made on uncommitted code says so."""
    if _git(directory, "ls-files", "--error-unmatch", tracked) is None:
        return None, None
    commit = _git(directory, "rev-parse", "HEAD") or None
    diff = _git(directory, "diff", "--name-only", "HEAD")
    changes = None if diff is None else diff.splitlines()
    return commit, changes


def processor(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """The CPU's model name and, on x86, its family and model numbers (which choose the
    code paths of BLAS, torch and MuJoCo), and the cores this process may use."""
    fields: dict[str, str] = {}
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if not key.strip():
                break  # the first processor's block is enough
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    usable = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return {
        "model": fields.get("model name") or platform.processor() or None,
        "family": fields.get("cpu family"),
        "model_number": fields.get("model"),
        "cores": len(usable) if usable is not None else os.cpu_count(),
    }


def thread_pools() -> list[dict]:
    """The BLAS and OpenMP libraries loaded: which build, which CPU kernel (OpenBLAS picks
    one per processor), how many threads."""
    keys = ("internal_api", "version", "architecture", "threading_layer", "num_threads")
    return [{k: pool.get(k) for k in keys} for pool in threadpool_info()]


def environment() -> dict:
    """This process's Python, platform, processor, torch CPU capability and whether it
    computes bfloat16 natively, thread pools, source and package versions."""
    here = Path(__file__)
    commit, changes = source_state(here.parent, here.name)
    return {
        "recorded": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": torch.backends.cpu.get_cpu_capability(),
        # What the "auto" number formats (fit_dtype, vision_precision) resolve to here.
        "native_bfloat16": resolved_precision("auto", torch.device("cpu")) == "bfloat16",
        "processor": processor(),
        "thread_pools": thread_pools(),
        "source_commit": commit,
        "source_changes": changes,
        "packages": {p: _version(p) for p in PACKAGES},
    }


def record_environment(run_dir: Path) -> list[dict]:
    """Append this process's environment to the run's list; returns the list."""
    path = run_dir / ENVIRONMENT
    entries = json.loads(path.read_text()) if path.exists() else []
    entries.append(environment())
    path.write_text(json.dumps(entries, indent=2))
    return entries
