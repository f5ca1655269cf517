import json

import numpy as np
from safetensors.numpy import load_file

from services.checkpoint import load_latest, save_checkpoint


def _arrays(iteration: int) -> dict[str, np.ndarray]:
    return {
        "policy/w": np.full(3, float(iteration)),
        "replay/0/0/O": np.full((4, 2), float(iteration)),
        "iteration": np.array(iteration),
    }


def test_only_the_latest_checkpoint_keeps_the_resume_only_arrays(tmp_path):
    for iteration in (1, 2, 3):
        save_checkpoint(tmp_path, _arrays(iteration), iteration, resume_only=("replay/",))
    ckpts = tmp_path / "checkpoints"
    for iteration in (1, 2):
        earlier = load_file(str(ckpts / f"iter_{iteration:04d}.safetensors"))
        assert sorted(earlier) == ["iteration", "policy/w"]
        np.testing.assert_array_equal(earlier["policy/w"], np.full(3, float(iteration)))
    latest = load_latest(tmp_path)
    assert latest is not None and "replay/0/0/O" in latest
    np.testing.assert_array_equal(latest["replay/0/0/O"], np.full((4, 2), 3.0))
    assert json.loads((ckpts / "latest.json").read_text())["iteration"] == 3
    assert not list(ckpts.glob("*.tmp"))


def test_without_resume_only_every_checkpoint_keeps_everything(tmp_path):
    for iteration in (1, 2):
        save_checkpoint(tmp_path, _arrays(iteration), iteration)
    first = load_file(str(tmp_path / "checkpoints" / "iter_0001.safetensors"))
    assert "replay/0/0/O" in first


def test_rewriting_the_latest_iteration_keeps_its_arrays(tmp_path):
    # A redone iteration (resume after a crash) overwrites the same file: nothing is stripped.
    save_checkpoint(tmp_path, _arrays(1), 1, resume_only=("replay/",))
    save_checkpoint(tmp_path, _arrays(1), 1, resume_only=("replay/",))
    latest = load_latest(tmp_path)
    assert latest is not None and "replay/0/0/O" in latest
