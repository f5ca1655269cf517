"""`pigps steps`: each global iteration's poses under its sampled, stepped and fitted
policies and the final one; `pigps rounds`; `pigps poses`: the test poses runs fail."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lab.cli import register
from lab.diagnose import hardest_poses, round_gains, step_outcomes, teacher_success
from pigps.tasks.pointmass import PointMass
from services.checkpoint import read_instances
from services.cli import app
from services.config import load_config, save_config
from services.inprocess import train_local
from services.presets import preset
from tests.conftest import small_config

register(app)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    train_local(small_config("algorithm.iterations=4", "algorithm.n_samples=16"), run_dir)
    return run_dir


def test_every_global_iteration_is_rolled_out_on_its_own_training_poses(run):
    result = step_outcomes(run)
    assert [it["iteration"] for it in result["iterations"]] == [1, 2, 3]  # 0 initialises
    rows = read_instances(run)
    names = PointMass().spec.instances.names
    for it in result["iterations"]:
        trained = [
            [float(r[n]) for n in names] for r in rows if int(r["iteration"]) == it["iteration"]
        ]
        np.testing.assert_allclose(it["poses"], trained)
        assert all(len(it[f"{p}_cost"]) == 3 for p in ("sampled", "stepped", "fitted", "final"))
    last = result["iterations"][-1]  # the fitted policy of the last iteration is the final one
    assert last["fitted_cost"] == last["final_cost"]
    # PI²'s feedforward terms improve on the policy they were sampled from (by ~1.5% in
    # this short point-mass run; subtracting them instead costs as much more).
    sampled = np.mean([c for it in result["iterations"] for c in it["sampled_cost"]])
    stepped = np.mean([c for it in result["iterations"] for c in it["stepped_cost"]])
    assert stepped < sampled


def test_a_run_without_global_sampling_has_nothing_to_diagnose(tmp_path):
    train_local(small_config("algorithm.after_init=local"), tmp_path, workers=1)
    with pytest.raises(ValueError, match="no global-sampling iteration"):
        step_outcomes(tmp_path)


def test_the_command_prints_one_line_per_iteration_and_writes_json(run):
    result = CliRunner().invoke(app, ["steps", str(run)])
    assert result.exit_code == 0, result.output
    lines = [line.split() for line in result.output.splitlines() if line.strip()]
    assert [words[0] for words in lines[1:4]] == ["1", "2", "3"]
    assert all(len(mark) == 4 for words in lines[1:4] for mark in words[1:])
    assert "success over all" in result.output
    saved = json.loads((run / "steps.json").read_text())
    assert set(saved["totals"]) == {"sampled", "stepped", "fitted", "final"}


def test_pigps_rounds_compares_each_later_round_with_the_first_pose_by_pose(tmp_path, run):
    rounds_run = tmp_path / "rounds"
    train_local(small_config("algorithm.pi2_rounds=3"), rounds_run)
    gains = round_gains(rounds_run)
    rows = read_instances(rounds_run)
    first = {(r["iteration"], r["instance"]): r for r in rows if r["round"] == "0"}
    assert sorted(gains) == [1, 2]
    for later, g in gains.items():
        mine = [r for r in rows if int(r["round"]) == later]
        assert g["poses"] == len(mine) == 2 * 3  # two global iterations of three poses
        base = [first[r["iteration"], r["instance"]] for r in mine]
        cheaper = sum(
            float(r["mean_cost"]) < float(b["mean_cost"]) for r, b in zip(mine, base, strict=True)
        )
        assert g["cheaper"] == cheaper
        assert g["more_successful"] + g["less_successful"] <= g["poses"]
    out = CliRunner().invoke(app, ["rounds", str(rounds_run)])
    assert out.exit_code == 0 and "round 2 against round 0 on 6 poses" in out.output
    refused = CliRunner().invoke(app, ["rounds", str(run)])  # one round per pose
    words = " ".join(refused.output.replace("│", " ").split())  # rich's box, rewrapped
    assert refused.exit_code != 0 and "no PI² round after the first" in words
    empty = CliRunner().invoke(app, ["rounds", str(tmp_path / "rounds" / "checkpoints")])
    words = " ".join(empty.output.replace("│", " ").split())
    assert empty.exit_code != 0 and "not a run directory" in words


def _evaluation(run_dir: str, success: list[bool], outcomes: list[str]) -> dict:
    poses = [[0.4, 0.0, 0.0], [0.5, 0.1, 0.2], [0.6, -0.1, -0.2]]
    return {"run_dir": run_dir, "instances": poses, "success": success, "outcomes": outcomes}


def test_hardest_poses_come_first_with_how_the_failed_runs_ended():
    a = _evaluation("a", [True, False, False], ["placed", "never lifted", "fell over"])
    b = _evaluation("b", [True, True, False], ["placed", "placed", "never lifted"])
    rows = hardest_poses([a, b])
    assert [r["pose"] for r in rows] == [[0.6, -0.1, -0.2], [0.5, 0.1, 0.2], [0.4, 0.0, 0.0]]
    assert [r["successes"] for r in rows] == [0, 1, 2] and rows[0]["runs"] == 2
    assert rows[0]["failures"] == {"fell over": 1, "never lifted": 1}
    assert rows[1]["failures"] == {"never lifted": 1} and rows[2]["failures"] == {}
    moved = _evaluation("c", [True] * 3, ["placed"] * 3)
    moved["instances"][1] = [0.5, 0.1, 0.3]
    with pytest.raises(ValueError, match="c was evaluated on other poses than a"):
        hardest_poses([a, moved])


def test_the_bottle_teacher_succeeds_in_range_and_fails_out_of_reach(tmp_path):
    save_config(load_config(base=preset("bottle")), tmp_path)
    assert teacher_success(tmp_path, np.array([[0.5, -0.1, 0.0], [1.5, -0.1, 0.0]])) == [
        True,
        False,
    ]


def test_pigps_poses_lists_the_poses_of_several_evaluated_runs(tmp_path, run):
    assert CliRunner().invoke(app, ["eval", str(run), "--poses", "5"]).exit_code == 0
    other = tmp_path / "other"
    train_local(small_config("algorithm.iterations=2"), other)
    assert CliRunner().invoke(app, ["eval", str(other), "--poses", "5"]).exit_code == 0
    out = CliRunner().invoke(
        app, ["poses", str(run), str(other), "--file", "eval_5poses_seed2017.json", "--show", "3"]
    )
    assert out.exit_code == 0, out.output
    lines = out.output.splitlines()
    counts = [int(line.split("succeeds in ")[1].split()[0]) for line in lines]
    assert len(lines) == 3 and counts == sorted(counts)
    saved = [json.loads((d / "eval_5poses_seed2017.json").read_text()) for d in (run, other)]
    assert sum(counts) <= sum(sum(e["success"]) for e in saved)
    missing = CliRunner().invoke(app, ["poses", str(run), str(other)])  # no eval.json there
    words = " ".join(missing.output.replace("│", " ").split())
    assert missing.exit_code != 0 and "run `pigps eval` first" in words
    no_teacher = CliRunner().invoke(
        app, ["poses", str(run), "--file", "eval_5poses_seed2017.json", "--teacher"]
    )
    words = " ".join(no_teacher.output.replace("│", " ").split())
    assert no_teacher.exit_code != 0 and "has no scripted teacher" in words
