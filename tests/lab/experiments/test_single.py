"""The single-instance report's per-seed milestones."""

import numpy as np
import pytest

from lab.experiments.single import first_at, held_from


def test_the_first_full_iteration_and_the_iteration_from_which_success_holds():
    success = np.array([0.1, 0.9, 1.0, 0.8, 0.95, 1.0])
    assert first_at(success, 1.0) == 3
    assert held_from(success, 0.9) == 5  # the dip at iteration 4 restarts the count
    assert first_at(np.array([0.2, 0.5]), 1.0) is None
    assert held_from(np.array([0.9, 0.5]), 0.9) is None


def test_several_kl_bounds_are_chosen_on_validation_seeds_and_reported_on_others(tmp_path):
    import pytest

    from lab.experiments.single import run_all, write_report

    with pytest.raises(ValueError, match="must differ"):
        run_all(["pointmass"], ["pi2"], [0, 5], [0.5, 2.0], 1, validation_seeds=[5])
    calibrations, results, tuning = run_all(
        ["pointmass"], ["pi2"], [0], [0.5, 2.0], 1, validation_seeds=[5]
    )
    assert sorted(t["epsilon"] for t in tuning) == [0.5, 2.0]
    assert all(t["seeds"] == [5] for t in tuning)
    (best,) = [t for t in tuning if t["chosen"]]
    assert best["mean_success"] == max(t["mean_success"] for t in tuning)
    assert [r["run"]["epsilon"] for r in results] == [best["epsilon"]]
    assert [r["run"]["seed"] for r in results] == [0]
    text = write_report(calibrations, results, tmp_path, tmp_path, "cmd", "s", tuning).read_text()
    assert "chosen on validation seeds" in text and "(chosen)" in text
    assert "first update's factor" in text


def test_the_held_criterion_does_not_average_a_stuck_seed_away():
    from lab.experiments.single import _choose

    def trial(eps: float, seed: int, success: list[float]) -> dict:
        run = {"case": "bottle", "optimiser": "pi2", "epsilon": eps, "seed": seed}
        return {"run": run | {"cov_floor": 1e-4}, "success": success}

    fast_but_stuck = [
        trial(3.0, 0, [0.2] + [1.0] * 5),
        trial(3.0, 1, [0.1, 0.8, 0.8, 0.0, 0.0, 0.0]),
    ]
    slow_and_sure = [
        trial(2.0, 0, [0.0, 0.0, 0.1, 0.9, 0.9, 0.9]),
        trial(2.0, 1, [0.0, 0.1, 0.2, 0.9, 0.9, 0.9]),
    ]
    trials = fast_but_stuck + slow_and_sure
    by_mean = {t["epsilon"] for t in _choose(trials, "mean") if t["chosen"]}
    by_held = {t["epsilon"] for t in _choose(trials, "held") if t["chosen"]}
    assert by_mean == {3.0} and by_held == {2.0}


def test_the_command_passes_every_setting_to_choose_from(tmp_path):
    from typer.testing import CliRunner

    from services.cli import app
    from services.cli_support import load_plugins

    load_plugins(app)
    args = ["experiment", "single", "--cases", "pointmass", "--seeds", "0", "--workers", "1"]
    args += ["--epsilon", "0.5,2", "--cov-floor", "1e-4,0.1", "--validation-seeds", "5"]
    args += ["--choose-by", "held", "--out", str(tmp_path), "--docs", str(tmp_path)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    text = (tmp_path / "single_instance.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| point mass")]
    tuning = [row for row in rows if "| 0 of 1 |" in row or "| 1 of 1 |" in row]
    assert len(tuning) == 4  # 2 bounds x 2 floors, on the one validation seed
    assert sum("| 0.1 |" in row for row in tuning) == 2
    assert "the most seeds at 90% or more" in text


def test_covariance_dampings_are_a_setting_to_choose_and_each_run_uses_its_own():
    from lab.experiments.single import CASES, Run, _choose, run_all, run_one

    preset = CASES["pointmass"].covariance_damping
    assert Run("pointmass", "pi2", 0, 1.0, 1.0).covariance_damping == preset
    assert Run("pointmass", "pi2", 0, 1.0, 1.0, damping=7.0).covariance_damping == 7.0
    # The damping reaches the PI² step: a larger one keeps more exploration, so the
    # curves differ.
    runs = [run_one(Run("pointmass", "pi2", 3, 1.0, 1.0, damping=d)) for d in (1.0, 16.0)]
    assert runs[0]["cost"][0] == runs[1]["cost"][0]  # the same first samples
    assert runs[0]["cost"][1:] != runs[1]["cost"][1:]
    # Both start from variance 1 on each of the point mass's 2 controls; the larger
    # damping shrinks the exploration less.
    assert runs[0]["exploration"][0] == runs[1]["exploration"][0] == 2.0
    assert runs[1]["exploration"][1] > runs[0]["exploration"][1]
    _, results, tuning = run_all(
        ["pointmass"], ["pi2"], [0], [1.0], 1, validation_seeds=[5], dampings=[1.0, 16.0]
    )
    assert sorted(t["damping"] for t in tuning) == [1.0, 16.0]
    (best,) = [t for t in tuning if t["chosen"]]
    assert [r["run"]["damping"] for r in results] == [best["damping"]]
    tie = [
        {
            "run": {
                "case": "pointmass",
                "optimiser": "pi2",
                "epsilon": 1.0,
                "seed": 0,
                "cov_floor": 1e-4,
                "damping": d,
            },
            "success": [0.5, 0.5],
        }
        for d in (8.0, None)
    ]
    rows = _choose(tie, "held")
    assert {r["damping"] for r in rows} == {8.0, preset}
    assert [r["damping"] for r in rows if r["chosen"]] == [min(8.0, preset)]


@pytest.mark.filterwarnings("ignore::pigps.pi2.PI2Warning")  # epsilon 3 is greedy on purpose
def test_the_covariance_centre_is_a_setting_to_choose_and_reaches_the_pi2_step(tmp_path):
    from lab.experiments.single import Run, run_all, run_one, write_report

    # A greedy bound (3 > log 10): about the new mean the first update shrinks the
    # exploration to the floor's share; about the old mean it follows the samples.
    new, old = (
        run_one(Run("pointmass", "pi2", 3, 1.0, 3.0, damping=2.0, about=a)) for a in ("new", "old")
    )
    assert new["cost"][0] == old["cost"][0]
    assert new["exploration"][1] < 0.05 * new["exploration"][0]
    assert old["exploration"][1] > 0.2 * old["exploration"][0]
    with pytest.raises(ValueError, match="about one of"):
        run_all(["pointmass"], ["pi2"], [0], [1.0], 1, abouts=["median"])
    calibrations, results, tuning = run_all(
        ["pointmass"], ["pi2"], [0], [3.0], 1, validation_seeds=[5], abouts=["new", "old"]
    )
    assert sorted(t["about"] for t in tuning) == ["new", "old"]
    explored = {t["about"]: t["exploration"] for t in tuning}  # tr C per iteration, kept
    assert explored["new"][0] == explored["old"][0] == 2.0
    assert explored["new"][1] < 0.05 * 2.0 < explored["old"][1]
    (best,) = [t for t in tuning if t["chosen"]]
    assert [r["run"]["about"] for r in results] == [best["about"]]
    text = write_report(calibrations, results, tmp_path, tmp_path, "cmd", "s", tuning).read_text()
    assert "the old mean (PI²-CMA)" in text and "the new mean (the paper's formula)" in text


def test_the_lqr_rows_show_no_pi2_settings(tmp_path):
    from lab.experiments.single import write_report

    def result(optimiser: str) -> dict:
        run = {"case": "pointmass", "optimiser": optimiser, "seed": 0, "variance": 1.0}
        run |= {"epsilon": 1.0, "cov_floor": 1e-4, "damping": 3.0, "about": "new"}
        success = np.linspace(0.0, 1.0, 10).tolist()  # the point mass case's 10 iterations
        return {"run": run, "success": success, "cost": success, "trace": []}

    calibrations = [{"case": "pointmass", "variance": 1.0, "rates": {}}]
    results = [result("pi2"), result("lqr")]
    text = write_report(calibrations, results, tmp_path, tmp_path, "cmd", "s").read_text()
    rows = {
        opt: line
        for line in text.splitlines()
        for opt in ("PI²", "LQR")
        if line.startswith(f"| point mass (no demonstration) | {opt} | 1 |")
    }
    assert "| 1 | 0.0001 | 3 | the new mean" in rows["PI²"]
    assert "| 1 | - | - | - |" in rows["LQR"]


def test_task_options_set_up_every_simulator_and_a_bad_one_is_refused_up_front(tmp_path):
    from typer.testing import CliRunner

    from lab.experiments.single import CASES, _setup, run_all
    from services.cli import app
    from services.cli_support import load_plugins

    task, _, _ = _setup(CASES["bottle"], (("final_l1_weight", 10.0),))
    assert task.final_l1_weight == 10.0
    with pytest.raises(ValueError, match="unknown pointmass options"):
        run_all(["pointmass"], ["pi2"], [0], [1.0], 1, task_options={"final_l1_weight": 1.0})
    load_plugins(app)
    args = ["experiment", "single", "--cases", "bottle", "--seeds", "0", "--out", str(tmp_path)]
    result = CliRunner().invoke(app, [*args, "--task-option", "final_l1_weight=-1"])
    assert result.exit_code == 2 and "final_l1_weight" in result.output


def test_several_initial_variances_are_a_setting_to_choose(tmp_path):
    from lab.experiments.single import run_all, write_report

    calibrations, results, tuning = run_all(
        ["pointmass"], ["pi2"], [0], [1.0], 1, {"pointmass": [0.5, 2.0]}, validation_seeds=[5]
    )
    assert sorted(t["variance"] for t in tuning) == [0.5, 2.0]
    assert tuning[0]["per_iteration"] != tuning[1]["per_iteration"]
    (best,) = [t for t in tuning if t["chosen"]]
    assert [r["run"]["variance"] for r in results] == [best["variance"]]
    assert calibrations[0]["variance"] == best["variance"]
    assert results[0]["exploration"][0] == 2 * best["variance"]  # tr C of 2 controls
    text = write_report(calibrations, results, tmp_path, tmp_path, "cmd", "s", tuning).read_text()
    assert "| initial variance |" in text


def test_noise_smoothings_are_a_setting_to_choose_and_each_run_samples_its_own(tmp_path):
    from lab.experiments.single import CASES, Run, run_all, run_one, write_report

    preset = CASES["pointmass"].noise_smoothing
    assert Run("pointmass", "pi2", 0, 1.0, 1.0).noise_smoothing == preset
    white, smooth = (run_one(Run("pointmass", "pi2", 3, 1.0, 1.0, smoothing=m)) for m in (0, 4))
    assert white["cost"][0] != smooth["cost"][0]  # other noise from the first samples on
    calibrations, results, tuning = run_all(
        ["pointmass"], ["pi2"], [0], [1.0], 1, validation_seeds=[5], smoothings=[0.0, 4.0]
    )
    assert sorted(t["smoothing"] for t in tuning) == [0.0, 4.0]
    (best,) = [t for t in tuning if t["chosen"]]
    assert [r["run"]["smoothing"] for r in results] == [best["smoothing"]]
    text = write_report(calibrations, results, tmp_path, tmp_path, "cmd", "s", tuning).read_text()
    assert "| noise smoothing |" in text
    # The report's row: centre, smoothing, seeds.
    assert f"the new mean (the paper's formula) | {best['smoothing']:g} | 1 |" in text
