"""scripts/pose_errors.py: a pre-training run's held-out errors, point by point."""

import subprocess
import sys
from pathlib import Path

from services.config import resolve_config
from services.pretrain import pretrain_run

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "pose_errors.py"
SMALL = ["vision.object_images=150", "vision.task_images=50", "vision.epochs=1"]


def _errors(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300
    )


def test_a_pretrain_run_is_read_with_its_task_and_overrides(tmp_path):
    config = resolve_config(overrides=SMALL, task="bottle")
    summary = pretrain_run(config, tmp_path / "run", tmp_path / "data", workers=1)
    sets = [x for o in SMALL for x in ("--set", o)]
    out = _errors(
        str(tmp_path / "run"), "--task", "bottle", *sets, "--data-dir", str(tmp_path / "data")
    )
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(": ", 1) for line in out.stdout.splitlines()[1:])
    assert out.stdout.startswith("20 held-out images of bottle-64x80-")
    # The same held-out images and layers as pre-training's own summary.
    assert float(lines["object, mean of the three"].split()[0]) == round(
        100 * summary["object_error_m"], 2
    )
    assert "deg off (a constant guess:" in lines["yaw from the predicted points"]
    # Without its task, a directory with no config is refused with the reason.
    refused = _errors(str(tmp_path / "run"), "--data-dir", str(tmp_path / "data"))
    assert refused.returncode != 0 and "give the pretrain run's --task" in refused.stderr
