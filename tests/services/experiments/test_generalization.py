"""Reusing finished runs: only those trained with this configuration and demonstrations."""

from pathlib import Path

import numpy as np

from services.config import load_config, save_config
from services.experiments.generalization import _stale
from services.presets import preset
from workers.demos import DEMOS_FILE, record_demos, save_demos


def _door(*overrides: str):
    return load_config(overrides=["task_options.demos=2", *overrides], base=preset("door"))


def _trained(run_dir: Path, config, shift: float = 0.0) -> None:
    save_config(config, run_dir)
    poses, controllers, _ = record_demos("door", dict(config.task_options), 3.0)
    controllers[0] = controllers[0].with_feedforward(controllers[0].k + shift, controllers[0].C)
    save_demos(run_dir / DEMOS_FILE, poses, controllers)


def test_a_run_with_the_same_configuration_and_demonstrations_is_reused(tmp_path):
    config = _door()
    _trained(tmp_path, config)
    moved = config.model_copy(update={"worker_zenoh": config.worker_zenoh.model_copy(
        update={"connect": ["tcp/127.0.0.1:1"]})})  # fmt: skip
    assert _stale(tmp_path, moved) is None  # endpoints differ from run to run
    assert _stale(tmp_path / "absent", config) is None


def test_a_changed_configuration_or_demonstration_makes_a_run_stale(tmp_path):
    _trained(tmp_path / "a", _door())
    assert "configuration" in _stale(tmp_path / "a", _door("algorithm.replay_iterations=1"))
    _trained(tmp_path / "b", _door(), shift=np.float64(0.5))
    assert "demonstrations" in _stale(tmp_path / "b", _door())
