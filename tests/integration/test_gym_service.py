"""A Gymnasium environment trained as a pigps task through two workers over Zenoh."""

import pytest

from lab.experiments.gymnasium import evaluation_instances
from pigps.driver import evaluate_policy
from proto.settings import ZenohSettings
from services.config import resolve_config
from services.learner import Learner
from tests.integration.conftest import train_over_zenoh
from workers.tasks import make_simulator

SHORT = [
    "task_options.fixed_instances=4",
    "algorithm.iterations=5",
    "algorithm.instances_per_iteration=4",
    "algorithm.n_samples=8",
    "algorithm.policy.steps=200",
]


# MDGPS's C-step on the global policy's samples: new instances every iteration.
GLOBAL_LQR = [
    "algorithm.after_init=global",
    "algorithm.init_iterations=0",
    "algorithm.policy_noise_floor=0.01",
]


@pytest.mark.parametrize("sampling", [[], GLOBAL_LQR], ids=["preset", "global-lqr"])
def test_a_cut_down_reacher_run_beats_its_initial_policy(tmp_path, endpoint, sampling):
    config = resolve_config(None, [*SHORT, *sampling], "gym:Reacher-v5")
    learner = Learner(config, tmp_path)
    start = {k: v.copy() for k, v in learner.algo.policy.to_arrays().items()}
    stats = train_over_zenoh(
        learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint])
    )
    assert learner.algo.done and all(s.jobs > 0 for s in stats)
    assert not learner.rejected  # honest batches pass the judge's replay
    sim = make_simulator(config.task, config.task_options)
    instances = evaluation_instances(10)  # reset seeds training never draws from
    _, trained = evaluate_policy(sim, learner.algo.policy, instances)
    learner.algo.policy.load_arrays(start)
    _, initial = evaluate_policy(sim, learner.algo.policy, instances)
    assert -trained.mean() > -initial.mean()  # return = -cost
