"""What a run was made with: `environment.json` in its run directory.

A run repeats exactly on one machine, but not necessarily on another CPU or with other
library builds (docs/bottle_variants.md), so the learner records its software and CPU
each time it starts: a resumed run may go on elsewhere.
"""

from __future__ import annotations

import json
import platform
import subprocess
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import torch

ENVIRONMENT = "environment.json"
PACKAGES = ("pigps", "numpy", "torch", "mujoco", "eclipse-zenoh", "scipy")


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _source_commit() -> str | None:
    """The git commit of this source tree, if it is a checkout that tracks this file (an
    installed copy inside some other repository is not)."""
    if _git("ls-files", "--error-unmatch", Path(__file__).name) is None:
        return None
    return _git("rev-parse", "HEAD") or None


def environment() -> dict:
    """This process's Python, platform, torch CPU capability and package versions."""
    return {
        "recorded": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": torch.backends.cpu.get_cpu_capability(),
        "source_commit": _source_commit(),
        "packages": {p: _version(p) for p in PACKAGES},
    }


def record_environment(run_dir: Path) -> list[dict]:
    """Append this process's environment to the run's list; returns the list."""
    path = run_dir / ENVIRONMENT
    entries = json.loads(path.read_text()) if path.exists() else []
    entries.append(environment())
    path.write_text(json.dumps(entries, indent=2))
    return entries
