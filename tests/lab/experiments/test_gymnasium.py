"""The Gymnasium comparison: PI-GPS through the service, evaluated like the baselines."""

import numpy as np
import pytest

from lab.experiments import gymnasium

SMALL = [
    "task_options.fixed_instances=2",  # the preset samples its local controllers on these
    "algorithm.instances_per_iteration=2",
    "algorithm.n_samples=4",
    "algorithm.policy.steps=20",
]


def test_pigps_is_evaluated_after_every_iteration_at_its_environment_steps(tmp_path):
    result = gymnasium.run("Reacher-v5", ["pigps"], [0], 1200, tmp_path, 2, SMALL)
    (run,) = result["runs"]
    assert [p["steps"] for p in run["curve"]] == [400, 800, 1200]  # 2 x 4 x 50 a step
    assert all(p["return"] < 0 and 0 <= p["success"] <= 1 for p in run["curve"])
    assert len({p["return"] for p in run["curve"]}) == 3  # each checkpoint's own policy
    page = gymnasium.write_report(result, tmp_path, tmp_path, "cmd", "g").read_text()
    assert "| GPS, LQR local steps | 1 | 1,200 |" in page  # the preset's local step
    assert "400 environment steps per iteration" in page


PI2_GLOBAL = ["algorithm.local_step=pi2", "algorithm.after_init=global"]


def test_an_iteration_s_steps_follow_what_it_samples_and_pi2_is_pi_gps():
    steps = gymnasium.steps_per_iteration
    local = ["task_options.fixed_instances=3", "algorithm.n_samples=4"]
    assert steps("Reacher-v5", local) == 3 * 4 * 50
    assert steps("Reacher-v5", [*local, *PI2_GLOBAL, "algorithm.init_iterations=0"]) == (
        10 * 4 * 50  # the preset's instances_per_iteration
    )
    rounds = [*PI2_GLOBAL, "algorithm.init_iterations=0", "algorithm.pi2_rounds=2"]
    assert steps("Reacher-v5", [*local, *rounds]) == 2 * 10 * 4 * 50
    with pytest.raises(ValueError, match="differ in size"):
        steps("Reacher-v5", [*local, *PI2_GLOBAL, "algorithm.init_iterations=2"])
    assert gymnasium.pigps_label("Reacher-v5", PI2_GLOBAL) == "PI-GPS"
    assert gymnasium.pigps_label("Reacher-v5", []) == "GPS, LQR local steps"


def test_the_evaluation_instances_are_the_others_split_and_never_validation():
    from services.evaluate import evaluation_poses
    from workers.gym_tasks import SEED_SPACE

    seeds = gymnasium.evaluation_instances()
    assert seeds.shape == (100, 1)
    validation = evaluation_poses(SEED_SPACE, 100, 1000)
    assert not set(seeds[:, 0].astype(int)) & set(validation[:, 0].astype(int))


def test_the_summary_is_each_method_s_final_point_over_seeds():
    def run(method, seed, final):
        curve = [{"steps": 10, "return": -50.0, "success": 0.0}]
        return {"method": method, "seed": seed, "wall_s": 60.0, "curve": [*curve, final]}

    result = {
        "runs": [
            run("pigps", 0, {"steps": 20, "return": -10.0, "success": 0.5}),
            run("pigps", 1, {"steps": 20, "return": -12.0, "success": 0.3}),
            run("sac", 0, {"steps": 20, "return": -5.0, "success": 0.9}),
        ]
    }
    rows = {r["method"]: r for r in gymnasium.summarise(result)}
    assert set(rows) == {"PI-GPS", "SAC"}
    assert rows["PI-GPS"]["return"] == -11.0
    assert rows["PI-GPS"]["return_sd"] == pytest.approx(np.std([-10, -12], ddof=1))
    assert rows["PI-GPS"]["success"] == pytest.approx(0.4) and rows["SAC"]["seeds"] == 1


def test_a_baseline_can_have_seeds_of_its_own(tmp_path, monkeypatch):
    asked = []
    monkeypatch.setattr(gymnasium, "sb3_run", lambda job: asked.append(job[:3]))

    class Inline:  # the pool, in this process (the stand-in above is not picklable)
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def map(self, f, jobs):
            return [f(j) or {"method": j[0]} for j in jobs]

    monkeypatch.setattr(gymnasium, "ProcessPoolExecutor", Inline)
    gymnasium.run("Reacher-v5", ["sac", "ppo"], [0, 1, 2], 10, tmp_path, 2, [], {"sac": [0, 1]})
    assert asked == [("sac", "Reacher-v5", 0), ("sac", "Reacher-v5", 1)] + [
        ("ppo", "Reacher-v5", s) for s in (0, 1, 2)
    ]
