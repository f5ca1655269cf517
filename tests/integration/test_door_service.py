"""A cut-down door run through the service: learner + two in-process workers over Zenoh."""

import numpy as np
import pytest

from pigps.driver import evaluate_policy
from pigps.policy import GlobalPolicy
from proto.settings import ZenohSettings
from services.config import load_config, save_config
from services.evaluate import evaluate
from services.learner import Learner
from services.presets import preset
from tests.integration.conftest import train_over_zenoh
from workers.demos import DEMOS_FILE, record_demos, save_demos
from workers.tasks import make_simulator


def test_door_training_over_zenoh_improves_on_the_initial_policy(tmp_path, endpoint):
    config = load_config(
        overrides=[
            "task_options.demos=3",
            "algorithm.init_iterations=2",
            "algorithm.iterations=3",
            "algorithm.instances_per_iteration=2",
            "algorithm.n_samples=5",
            "algorithm.policy.steps=1500",
        ],
        base=preset("door"),
    )
    poses, controllers, ok = record_demos("door", config.task_options, 3.0)
    assert ok.all()
    save_demos(tmp_path / DEMOS_FILE, poses, controllers)
    learner = Learner(config, tmp_path)
    initial = GlobalPolicy(37, 8, config.algorithm.policy.hidden, 1.0, seed=0)
    initial.load_arrays(learner.algo.policy.to_arrays())
    train_over_zenoh(learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint]))
    assert learner.algo.done
    sim = make_simulator("door", {})
    # Test poses near the demonstrated ones, drawn from a seed training does not use.
    test = poses[np.random.default_rng(99).integers(0, len(poses), 6)]
    test = (
        test
        + np.random.default_rng(98).uniform(-0.2, 0.2, test.shape)
        * (sim.spec.instances.high - sim.spec.instances.low)
        * 0.1
    )
    before, _ = evaluate_policy(sim, initial, test)
    after, _ = evaluate_policy(sim, learner.algo.policy, test)
    assert before.mean() == 0.0
    assert after.mean() > before.mean()
    # `pigps eval` on the run says how each rollout ended, the failures counted by outcome.
    if not (tmp_path / "config.json").exists():
        save_config(config, tmp_path)
    result = evaluate(tmp_path, poses=4)
    assert len(result["outcomes"]) == 4
    ended = {"opened", "handle moved, door not opened", "handle not moved"}
    assert set(result["outcomes"]) <= ended
    assert [o == "opened" for o in result["outcomes"]] == result["success"]
    assert sum(result["failures"].values()) == 4 - sum(result["success"])
    with pytest.raises(ValueError, match="not a camera run"):
        evaluate(tmp_path, poses=1, scenes="randomised")
