"""One learner process a run directory: RUN_DIR/learner.lock."""

from __future__ import annotations

from pathlib import Path

from filelock import FileLock, Timeout

LOCK = "learner.lock"  # held by the learner serving a run directory, released when it ends


class RunDirInUse(RuntimeError):
    """Another learner process serves this run directory."""


def lock_run_dir(run_dir: Path) -> FileLock:
    """RUN_DIR/learner.lock, held (the OS drops it with the process); RunDirInUse if
    another process holds it: two learners would resume from the same checkpoint and
    write over each other's files."""
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = FileLock(run_dir / LOCK, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise RunDirInUse(
            f"run directory {run_dir} is in use by another learner ({run_dir / LOCK} is "
            "locked): stop that one first, or give this one another --run-dir"
        ) from None
    return lock
