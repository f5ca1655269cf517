import json
from dataclasses import replace

import numpy as np
from safetensors.numpy import load_file

from pigps.mdgps import InstanceUpdate, IterationReport
from services.checkpoint import (
    append_instances,
    append_metrics,
    instance_rows,
    load_latest,
    read_instances,
    read_metrics,
    save_checkpoint,
    truncate_logs,
)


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


def test_resuming_drops_the_log_rows_of_the_iteration_to_redo(tmp_path):
    for it in range(3):
        report = IterationReport(it, "global", 50, 1.0, 0.5, 0.9, 2.0, 3.0, 1.0)
        append_metrics(tmp_path, report, {"wall_s": 1.0})
        update = InstanceUpdate(0, 1.0, 0.5, np.ones(4), np.ones(4), 0)
        append_instances(tmp_path, instance_rows(it, ("x", "y"), [(np.array([it, 1.0]), update)]))
    reports = truncate_logs(tmp_path, 2)
    assert [r.iteration for r in reports] == [0, 1]
    rows = read_instances(tmp_path)
    assert [(r["iteration"], r["x"], r["y"]) for r in rows] == [
        ("0", "0.0", "1.0"),
        ("1", "1.0", "1.0"),
    ]
    assert [r.iteration for r in truncate_logs(tmp_path, 0)] == []
    assert not (tmp_path / "instances.csv").exists() and read_metrics(tmp_path) == []


def test_a_resumed_run_that_logs_a_new_column_keeps_one_readable_table(tmp_path):
    report = IterationReport(0, "global", 50, 1.0, 0.5, 0.9, 2.0, 3.0, 1.0)
    append_metrics(tmp_path, report, {"wall_s": 1.0})  # written by an older version
    append_metrics(tmp_path, replace(report, iteration=1), {"wall_s": 2.0, "noise_std": 0.3})
    append_metrics(tmp_path, replace(report, iteration=2), {"wall_s": 3.0, "noise_std": 0.2})
    rows = read_metrics(tmp_path)
    assert [(r["iteration"], r["wall_s"], r["noise_std"]) for r in rows] == [
        ("0", "1.0", ""),
        ("1", "2.0", "0.3"),
        ("2", "3.0", "0.2"),
    ]
    assert [r.iteration for r in truncate_logs(tmp_path, 2)] == [0, 1]


def test_retention_keeps_the_newest_and_every_nth_checkpoint(tmp_path):
    from services.checkpoint import load_latest, save_checkpoint

    for i in range(1, 13):
        save_checkpoint(tmp_path, {"x": np.full(3, float(i))}, i, keep_last=3, keep_every=5)
    kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("iter_*.safetensors"))
    assert kept == [f"iter_{i:04d}.safetensors" for i in (5, 10, 11, 12)]
    np.testing.assert_array_equal(load_latest(tmp_path)["x"], np.full(3, 12.0))
    save_checkpoint(tmp_path, {"x": np.zeros(3)}, 13)  # None: keep everything from here
    assert len(list((tmp_path / "checkpoints").glob("iter_*.safetensors"))) == 5


def test_a_run_with_one_checkpoint_kept_still_resumes(tmp_path):
    from services.inprocess import train_local
    from services.learner import Learner
    from tests.conftest import small_config

    config = small_config("service.keep_checkpoints=1")
    train_local(config, tmp_path)
    assert [p.name for p in (tmp_path / "checkpoints").glob("iter_*.safetensors")] == [
        "iter_0003.safetensors"
    ]
    again = Learner(config, tmp_path)
    assert again.algo.done and again.algo.iteration == 3
