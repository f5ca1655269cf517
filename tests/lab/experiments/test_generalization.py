"""Reusing finished runs: only those trained with this configuration and demonstrations."""

import json
from pathlib import Path

import numpy as np

from lab.experiments.generalization import _stale
from pigps.tasks.arm import DEMO_SPREAD
from services.config import load_config, save_config
from services.presets import preset
from workers.demos import DEMOS_FILE, record_demos, save_demos


def _door(*overrides: str):
    return load_config(overrides=["task_options.demos=2", *overrides], base=preset("door"))


def _trained(run_dir: Path, config, shift: float = 0.0) -> None:
    save_config(config, run_dir)
    poses, controllers, _ = record_demos("door", config.task_options, 3.0)
    controllers[0] = controllers[0].with_feedforward(controllers[0].k + shift, controllers[0].C)
    save_demos(run_dir / DEMOS_FILE, poses, controllers)


def test_a_run_with_the_same_configuration_and_demonstrations_is_reused(tmp_path):
    config = _door()
    _trained(tmp_path, config)
    moved = config.model_copy(
        update={
            "worker_zenoh": config.worker_zenoh.model_copy(update={"connect": ["tcp/127.0.0.1:1"]})
        }
    )
    assert _stale(tmp_path, moved) is None  # endpoints differ from run to run
    assert _stale(tmp_path / "absent", config) is None


def test_a_changed_configuration_or_demonstration_makes_a_run_stale(tmp_path):
    _trained(tmp_path / "a", _door())
    assert "configuration" in _stale(tmp_path / "a", _door("algorithm.replay_iterations=1"))
    assert "configuration" in _stale(tmp_path / "a", _door("vision.epochs=3"))  # other layers
    _trained(tmp_path / "b", _door(), shift=np.float64(0.5))
    assert "demonstrations" in _stale(tmp_path / "b", _door())


def test_task_options_left_at_their_defaults_are_the_same_configuration(tmp_path):
    # A run saved before demo_spread existed, against a config that sets its default.
    _trained(tmp_path, _door())
    assert _stale(tmp_path, _door(f"task_options.demo_spread={DEMO_SPREAD}")) is None
    assert _stale(tmp_path, _door("task_options.relative_points=false")) is None
    assert "configuration" in _stale(tmp_path, _door("task_options.demo_spread=0.9"))
    saved = (tmp_path / "config.json").read_text()
    (tmp_path / "config.json").write_text(saved.replace('"demos": 2', '"demos": 2, "gone": 1'))
    assert "not this version's" in _stale(tmp_path, _door())


def _result(final: bool) -> dict:
    row = {
        "success_rate": "0.5",
        "wall_s": "10",
        "samples": "50",
        "rollout_s": "8",
        "pi2_s": "0.1",
        "fit_s": "1",
        "learner_idle_s": "0.5",
    }

    def run(variant: str, seed: int, rate: float) -> dict:
        return {
            "run_dir": f"runs/{variant}{seed}",
            "seed": seed,
            "metrics": [row] * 3,
            "eval_success": [0.2, 0.3, rate + 0.1 * seed],
            "final_success": rate + 0.02 * seed,
        }

    runs = {v: [run(v, s, rate) for s in (0, 1)] for v, rate in (("global", 0.9), ("local", 0.4))}
    result = {"task": "door", "poses": 30, "eval_seed": 2017, "runs": runs, "overrides": []}
    if final:
        result.update(final_poses=100, final_seed=4242)
    return result


def test_the_report_shows_the_final_policies_on_more_poses_when_evaluated(tmp_path):
    from lab.experiments.generalization import write_report

    text = write_report(
        _result(final=True),
        tmp_path,
        "pigps experiment generalization door",
        "g",
        tmp_path / "runs",
    ).read_text()
    assert "final, on 100 other poses (per seed)" in text
    assert "evaluation seed 4242" in text
    global_row = next(line for line in text.splitlines() if line.startswith("| global"))
    assert "| 91.0% ± 1.0% (90%, 92%) |" in global_row
    assert "| 95.0% ± 5.0% |" in global_row  # the 30 test poses' final success
    plain = write_report(_result(final=False), tmp_path, "cmd", "h", tmp_path / "runs").read_text()
    assert "other poses" not in plain
    assert (tmp_path / "figures" / "g_eval.png").exists()
    data = json.loads((tmp_path / "runs" / "g.report.json").read_text())
    assert data["variants"][0]["other"] == [0.9, 0.92]  # the page's numbers, as data


def test_the_report_says_what_a_camera_policy_sees():
    from lab.experiments.generalization import CAMERA_INPUTS, report_data

    def seen(result: dict) -> str | None:
        return report_data(result, "cmd", "g")["camera"]

    assert seen(_result(final=False)) is None  # state-based
    camera = {**_result(final=False), "overrides": ["task_options.observation=vision"]}
    assert seen(camera) == CAMERA_INPUTS["features"]  # recorded before camera_input
    options = {"observation": "vision", "camera_input": "pose"}
    assert seen({**camera, "task_options": options}) == CAMERA_INPUTS["pose"]
    assert seen({**camera, "task_options": {"observation": "state"}}) is None


def _pointmass_run(run_dir: Path, iterations: int) -> dict:
    """A run directory with `iterations` checkpoints of an untrained point-mass policy."""
    from pigps.mdgps import MDGPS
    from services.checkpoint import save_checkpoint
    from tests.conftest import small_config

    config = small_config()
    save_config(config, run_dir)
    task = config.task_definition()
    algo = MDGPS(config.algorithm, task.spec, task.fixed_instances, task.initial_controllers)
    for it in range(1, iterations + 1):
        save_checkpoint(run_dir, algo.state_arrays(), it)
    return {"run_dir": str(run_dir), "seed": 0, "metrics": [{}] * iterations}


def test_every_checkpoint_and_the_final_policy_are_evaluated(tmp_path):
    from lab.experiments.generalization import evaluate_runs

    runs = {
        "global": [_pointmass_run(tmp_path / "g", 2)],
        "local": [_pointmass_run(tmp_path / "l", 1)],
    }
    evaluate_runs(runs, poses=3, eval_seed=1, workers=1, final_poses=4, final_seed=2)
    assert len(runs["global"][0]["eval_success"]) == 2
    assert len(runs["local"][0]["eval_success"]) == 1
    for r in (runs["global"][0], runs["local"][0]):
        assert all(0.0 <= s <= 1.0 for s in r["eval_success"])
        assert r["final_success"] in {i / 4 for i in range(5)}  # a rate on 4 poses
    plain = {"global": [_pointmass_run(tmp_path / "p", 1)], "local": []}
    evaluate_runs(plain, poses=3, eval_seed=1, workers=1, final_poses=0, final_seed=2)
    assert "final_success" not in plain["global"][0]


def test_the_final_poses_must_come_from_another_seed(tmp_path):
    import pytest

    from lab.experiments.generalization import run

    with pytest.raises(ValueError, match="must differ"):
        run("door", [0], tmp_path, 30, 2017, 1, [], final_poses=10, final_seed=2017)
    assert not any(tmp_path.iterdir())  # nothing trained
