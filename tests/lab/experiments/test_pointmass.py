"""The point-mass comparison: a cut-down grid through the real runs and the report."""

import numpy as np

from lab.experiments.pointmass import RunSpec, grid, run_one, select, write_report


def test_a_cut_down_grid_reports_both_policies_and_both_panels(tmp_path):
    specs = [
        s
        for s in grid([0], iterations=3, samples=6, fit_steps=5)
        if s.epsilon == 1.0 and s.lr == 1e-3
    ]
    assert {s.policy for s in specs} == {"network", "linear"}
    results = [run_one(s) for s in specs]
    for r in results:
        assert len(r["sample_cost"]) == len(r["policy_cost"]) == len(r["fit_closed"]) == 3
        assert np.isfinite(r["sample_cost"]).all()
    text = write_report(results, tmp_path / "raw", tmp_path, "cmd", "pm").read_text()
    assert "## 2 x 40 ReLU network" in text and "## Linear policy" in text
    assert text.count("| PI-GPS-W | final |") == 2
    assert "smoothed over time by a Gaussian filter of 3.0 steps" in text
    for name in ("pm_network_final.png", "pm_linear_all.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 0


def test_the_optimum_is_what_its_actions_cost_and_no_perturbation_beats_it():
    from lab.experiments.pointmass import optimal_cost
    from pigps.tasks.pointmass import PointMass

    best, U = optimal_cost()
    sim = PointMass()
    goal = sim.spec.instances.center
    noise = np.random.default_rng(0).standard_normal((20, sim.spec.T, 2))
    batch = sim.rollout(goal, lambda t, x, o, e: U[t] + 0.05 * e, noise)
    assert 0 < best < batch.costs.sum(axis=1).min()  # a quadratic's minimum


def test_the_grid_point_with_the_lowest_cost_is_chosen_per_criterion():
    def result(eps: float, costs: list[float]) -> dict:
        spec = {"policy": "network", "method": "pigps", "epsilon": eps, "lr": 1e-3, "seed": 0}
        return {"spec": spec, "sample_cost": costs, "policy_cost": costs, "fit_closed": [0.1] * 3}

    # eps 0.5 ends lowest; eps 2 is lowest on average over the iterations.
    chosen = select([result(0.5, [9.0, 5.0, 1.0]), result(2.0, [2.0, 2.0, 1.5])])["network"]
    assert chosen["pigps"]["final"]["epsilon"] == 0.5
    assert chosen["pigps"]["all"]["epsilon"] == 2.0


def _pigps_fit_closed(noise_smoothing: float, covariance_damping: float) -> float:
    spec = RunSpec(
        "pigps", 1.0, 1e-3, 0, 8, 30, 200, "network", noise_smoothing, covariance_damping
    )
    return float(np.mean(run_one(spec)["fit_closed"][1:]))


def test_pigps_fit_takes_its_step_only_when_the_exploration_noise_is_smooth():
    # The cause of PI-GPS's plateau with white noise (docs/pointmass.md): its targets are
    # the global policy plus a PI² feedforward change k_t that is independent from step to
    # step, which no policy of the state can follow, so each fit takes a few percent of
    # its step. With the reference's smoothed noise the step is smooth and is taken.
    white = _pigps_fit_closed(0.0, 0.0)
    smooth = _pigps_fit_closed(3.0, 2.0)
    assert white < 0.1
    assert smooth > 0.12 and smooth > 2 * white
