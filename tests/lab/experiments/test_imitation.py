"""The imitation ceiling: the preset's network fit to the scripted teacher."""

import numpy as np

from lab.experiments.imitation import ImitationSpec, run_one, teacher_data, write_report
from workers.tasks import make_simulator


def test_teacher_data_labels_every_visited_state_with_the_teacher_action():
    sim = make_simulator("door", {})
    poses = sim.spec.instances.sample(np.random.default_rng(0), 2)
    O, targets, t = teacher_data(sim, poses, samples=2, variance=1e-12, smoothing=0.0, seed=0)
    T = sim.spec.T
    assert O.shape == (2 * 2 * T, sim.spec.dO) and targets.shape == (2 * 2 * T, sim.spec.dU)
    np.testing.assert_array_equal(t, np.tile(np.arange(T), 4))
    np.testing.assert_allclose(O[T : 2 * T, -3:], np.broadcast_to(poses[0], (T, 3)))
    np.testing.assert_allclose(O[2 * T :, -3:], np.broadcast_to(poses[1], (2 * T, 3)))
    # The labels are the first pose's controller at the states its rollouts visited.
    teacher = sim.demonstration(poses[0], 1e-12)
    np.testing.assert_allclose(targets[:T], teacher.mean_actions(O[None, :T, :-3])[0], atol=1e-6)


def test_imitating_one_door_demonstration_opens_that_door_and_an_unfitted_net_does_not():
    fitted = run_one(ImitationSpec("door", 1, 10, 0, 1, 2017, ()))  # the preset's own fit
    unfitted = run_one(ImitationSpec("door", 1, 10, 0, 1, 2017, ("algorithm.policy.steps=0",)))
    assert fitted["train_success"] == 1.0
    assert unfitted["train_success"] == 0.0
    assert fitted["fit_final_loss"] < fitted["fit_initial_loss"]


def test_the_report_has_one_row_per_pose_count_and_a_figure(tmp_path):
    results = [
        {
            "spec": {
                "task": "door",
                "train_poses": p,
                "samples": 2,
                "seed": s,
                "test_poses": 30,
                "eval_seed": 2017,
                "overrides": ["algorithm.policy.steps=9"],
            },
            "test_success": p / 10 + s / 100,
            "train_success": 1.0,
            "fit_initial_loss": 2.0,
            "fit_final_loss": 1.0,
            "rows": 100,
        }
        for p in (1, 5)
        for s in (0, 1)
    ]
    report = write_report(results, tmp_path / "out", tmp_path / "docs", "pigps x", "imit")
    text = report.read_text()
    assert "| 1 | 2 | 10.5% ± 0.5% | 100.0% | 1.00 |" in text
    assert "| 5 | 2 | 50.5% ± 0.5% |" in text
    assert (tmp_path / "docs" / "figures" / "imit.png").exists()
    assert "`algorithm.policy.steps=9`" in text
    assert (tmp_path / "out" / "imit.json").exists()
