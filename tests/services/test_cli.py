"""The CLI as a user meets it: help everywhere, clear errors on bad arguments."""

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from services.cli import app
from services.cli_support import load_plugins
from services.inprocess import train_local
from tests.conftest import small_config

load_plugins(app)  # the lab's commands, as the installed `pigps` has them
runner = CliRunner()


def _text(output: str) -> str:
    """The message without rich's box drawing and line wrapping."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", output).split())


COMMANDS = [
    "train",
    "learner",
    "worker",
    "demos",
    "router",
    "status",
    "eval",
    "replay",
    "config",
    "credentials",
    "pretrain",
    "steps",
    "rounds",
    "poses",
    "experiment pointmass",
    "experiment single",
    "experiment generalization",
    "experiment imitation",
    "experiment variants",
]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command):
    result = runner.invoke(app, [*command.split(), "--help"])
    assert result.exit_code == 0
    assert "Usage" in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "nope"], "unknown task 'nope'; installed: bottle, door, gym:<id>, pointmass"),
        (["config", "nope"], "unknown task 'nope'"),
        (["pretrain", "pointmass"], "door or bottle"),
        (["pretrain", "door", "--set", "vision.epochs=0"], "greater than or equal"),
        (["train", "pointmass", "--set", "algorithm.epsilon=-1"], "greater"),
        (["train", "pointmass", "--set", "algorithm.nope=1"], "Extra inputs"),
        (["worker", "--id", "a/b"], "worker id"),
        (["worker", "--id", "w1"], "a worker verifies everything the learner sends"),
        (["worker", "--id", "w1", "--learner-key", "00ff"], "neither a file"),
        (["credentials", "/tmp/pigps-never", "--workers", "learner"], "reserved"),
        (["credentials", "/tmp/pigps-never", "--workers", "a/b"], "worker id"),
        (["learner", "--set", "task=nope"], "unknown task"),
        (["experiment", "single", "--cases", "nope"], "unknown cases"),
        (["experiment", "single", "--cases", "bottle", "--variance", "door-along=3"], "one of"),
        (["experiment", "single", "--cases", "bottle", "--variance", "bottle=x"], "a number"),
        (["experiment", "pointmass", "--policies", "cnn"], "policies are network, linear"),
        (["experiment", "pointmass", "--seeds", "1,x"], "comma-separated"),
        (["experiment", "generalization", "pointmass"], "door or bottle"),
        (["experiment", "generalization", "door", "--final-seed", "2017"], "must differ"),
        (["experiment", "generalization", "door", "--observation", "pixels"], "state or vision"),
        (["experiment", "generalization", "door", "--eval-seed", "1000"], "never reported"),
        (["experiment", "generalization", "door", "--final-seed", "1000"], "never reported"),
        (["experiment", "imitation", "pointmass"], "door or bottle"),
        (["experiment", "imitation", "door", "--eval-seed", "1000"], "never reported"),
        (["experiment", "variants", "door", "--variant", "preset: algorithm.epsilon=2"], "NAME"),
        (["experiment", "variants", "door", "--variant", "a:"], "KEY=VALUE overrides"),
        (["experiment", "variants", "door", "--variant", "a: algorithm.nope=1"], "Extra inputs"),
        (["eval", ".", "--split", "validation", "--seed", "3"], "--split or --seed, not both"),
        (["eval", ".", "--split", "train"], "known: validation, test, others"),
        (["experiment", "imitation", "door", "--train-poses", "0"], "each >= 1"),
        (["experiment", "imitation", "door", "--set", "algorithm.nope=1"], "Extra inputs"),
    ],
)
def test_bad_arguments_fail_with_a_clear_message(args, message):
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert message in _text(result.output)


def test_eval_refuses_a_directory_that_is_not_a_run(tmp_path):
    result = runner.invoke(app, ["eval", str(tmp_path)])
    assert result.exit_code == 2
    assert "not a run directory" in _text(result.output)


def test_eval_on_random_and_on_demonstrated_poses(tmp_path):
    learner, _ = train_local(small_config(), tmp_path, workers=1)
    result = runner.invoke(app, ["eval", str(tmp_path), "--poses", "3"])
    assert result.exit_code == 0, result.output
    random = json.loads((tmp_path / "eval_3poses_seed2017.json").read_text())
    assert random["poses"] == 3 and len(random["success"]) == 3
    assert "success by pose parameter" in result.output
    counts = [sum(c["poses"] for c in cells) for cells in random["by_parameter"].values()]
    assert counts == [3] * len(learner.algo.spec.instances.names)
    result = runner.invoke(app, ["eval", str(tmp_path), "--poses", "3", "--seed", "5"])
    assert result.exit_code == 0, result.output
    other = json.loads((tmp_path / "eval_3poses_seed5.json").read_text())
    assert other["seed"] == 5 and other["instances"] != random["instances"]
    assert json.loads((tmp_path / "eval_3poses_seed2017.json").read_text()) == random
    assert (random["split"], other["split"]) == ("test", None)
    result = runner.invoke(app, ["eval", str(tmp_path), "--poses", "3", "--split", "validation"])
    assert result.exit_code == 0, result.output
    assert "validation poses (seed 1000)" in _text(result.output)
    valid = json.loads((tmp_path / "eval_3poses_seed1000.json").read_text())
    assert valid["split"] == "validation" and valid["instances"] != random["instances"]
    result = runner.invoke(app, ["eval", str(tmp_path), "--demonstrated", "--iteration", "1"])
    assert result.exit_code == 0, result.output
    assert "demonstrated poses" in result.output
    demo = json.loads((tmp_path / "eval_demonstrated_0001.json").read_text())
    np.testing.assert_allclose(demo["instances"], learner.algo.fixed_instances)
    assert demo["iteration"] == 1 and demo["seed"] is None
    result = runner.invoke(app, ["eval", str(tmp_path), "--poses", "3", "--scenes", "randomised"])
    assert result.exit_code == 2 and "not a camera run" in _text(result.output)


def test_a_finished_run_is_summarised_with_its_test_pose_success_and_files(tmp_path):
    from services.summary import summarise_run

    train_local(small_config(), tmp_path, workers=1)
    text = summarise_run(tmp_path, poses=4)
    evaluation = json.loads((tmp_path / "eval_4poses_seed2017.json").read_text())
    assert f"success {evaluation['success_rate']:.1%} on 4 test poses (seed 2017)" in text
    assert (tmp_path / "training.png").stat().st_size > 0
    assert f"training curve: {tmp_path / 'training.png'}" in text
    assert f"pigps eval {tmp_path}" in text


def test_instances_that_are_not_poses_are_not_called_poses():
    # A gym task's instances are reset seeds: nothing to order, so no by_parameter.
    from services.summary import instance_word

    assert instance_word({"by_parameter": None}) == "instances"
    assert instance_word({"by_parameter": {"x": []}}) == "poses"


def test_a_config_that_names_another_task_than_train_is_refused(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('task = "door"\n')
    result = runner.invoke(app, ["train", "pointmass", "--config", str(path)])
    assert result.exit_code == 2
    assert "names task 'door', the command 'pointmass'" in _text(result.output)


def test_credentials_are_private_and_a_rotation_changes_one_worker_s_only(tmp_path):
    bundle = tmp_path / "creds"
    assert runner.invoke(app, ["credentials", str(bundle), "--workers", "2"]).exit_code == 0
    files = sorted(p.name for p in bundle.iterdir())
    assert files == [
        "access.json",
        "learner-signing.pem",
        "learner.json",
        "learner.pub",
        "monitor.json",
        "users.txt",
        "worker-worker-0.json",
        "worker-worker-1.json",
    ]
    private = [p for p in bundle.iterdir() if p.name != "learner.pub"]
    assert all(p.stat().st_mode & 0o077 == 0 for p in private)
    before = {p.name: p.read_bytes() for p in bundle.iterdir()}
    result = runner.invoke(app, ["credentials", str(bundle), "--rotate", "worker-1"])
    assert result.exit_code == 0 and "2 worker(s)" in result.output
    after = {p.name: p.read_bytes() for p in bundle.iterdir()}
    changed = sorted(name for name in after if after[name] != before[name])
    assert changed == ["users.txt", "worker-worker-1.json"]
    refused = runner.invoke(app, ["credentials", str(bundle), "--rotate", "worker-9"])
    assert refused.exit_code == 2 and "no credentials to rotate" in _text(refused.output)
