"""Gymnasium environments as pigps tasks: instances by reset seed, replayable batches."""

import numpy as np
import pytest

from pigps.actors import controller_actor
from pigps.tasks.registry import read_options, task_definition, task_plugin
from workers.gym_tasks import GymOptions, GymSimulator, reset_seed
from workers.tasks import make_simulator, physics_of

REACHER = "gym:Reacher-v5"


def _batch(sim, seed: float, n: int = 4, scale: float = 0.5, rng_seed: int = 0):
    definition = task_definition(REACHER, {}, scale**2)
    noise = np.random.default_rng(rng_seed).standard_normal((n, sim.spec.T, sim.spec.dU))
    actor = controller_actor(definition.initial_controllers[0])
    return sim.rollout(np.array([seed]), actor, noise)


def test_the_task_is_the_env_s_dimensions_and_horizon_on_both_sides():
    import gymnasium as gym

    env = gym.make("Reacher-v5")
    spec = task_definition(REACHER, {}, 1.0).spec
    assert (spec.T, spec.dX, spec.dO, spec.dU) == (50, 10, 10, 2)
    assert env.spec.max_episode_steps == spec.T
    assert make_simulator(REACHER, {}).spec == spec
    assert task_definition(REACHER, {"horizon": 20}, 1.0).spec.T == 20
    assert isinstance(read_options(REACHER, {}), GymOptions)


def test_every_sample_of_a_job_starts_from_its_seed_s_instance():
    sim = make_simulator(REACHER, {})
    a, b = _batch(sim, 7.0), _batch(sim, 7.0, rng_seed=1)
    other = _batch(sim, 8.0)
    np.testing.assert_array_equal(a.X[:, 0], np.broadcast_to(a.X[0, 0], a.X[:, 0].shape))
    np.testing.assert_array_equal(a.X[0, 0], b.X[0, 0])  # the instance, not the noise
    assert not np.allclose(a.X[0, 0], other.X[0, 0])  # another target
    # Reacher's observation holds the target (4:6), the same all episode long.
    np.testing.assert_array_equal(a.X[:, :, 4:6], np.broadcast_to(a.X[0, 0, 4:6], (4, 50, 2)))
    again = _batch(make_simulator(REACHER, {}), 7.0)  # another worker's simulator
    np.testing.assert_array_equal(again.X, a.X)
    np.testing.assert_array_equal(again.costs, a.costs)


def test_the_batch_records_clipped_actions_and_costs_are_negative_rewards():
    sim = make_simulator(REACHER, {})
    batch = _batch(sim, 3.0, scale=5.0)  # noise far beyond the [-1, 1] action box
    assert np.abs(batch.U).max() == 1.0
    import gymnasium as gym

    env = gym.make("Reacher-v5").unwrapped
    env.reset(seed=3)
    rewards = [env.step(u)[1] for u in batch.U[0]]
    np.testing.assert_allclose(batch.costs[0], -np.array(rewards))


def test_reacher_success_is_the_fingertip_within_2_cm_at_the_end():
    import mujoco

    from workers.gym_tasks import SUCCESS

    test, words = SUCCESS["Reacher"]
    assert "2 cm" in words and task_plugin(REACHER).success == words
    env = make_simulator(REACHER, {})._envs[0]
    env.reset(seed=5)
    model, data = env.model, env.data
    tip = model.body("fingertip").id
    for _ in range(100):  # Gauss-Newton in the arm's two joints: the fingertip on the target
        J = np.zeros((3, model.nv))
        mujoco.mj_jacBody(model, data, J, None, tip)
        error = env.get_body_com("target")[:2] - env.get_body_com("fingertip")[:2]
        data.qpos[:2] += np.linalg.lstsq(J[:2, :2], error, rcond=None)[0]
        mujoco.mj_forward(model, data)
    assert np.linalg.norm(error) < 1e-6 and test(env)
    for offset, inside in ((0.015, True), (0.025, False)):
        data.qpos[2] += offset  # the target's x (qpos[2:4] is the target)
        mujoco.mj_forward(model, data)
        assert test(env) == inside
        data.qpos[2] -= offset


def test_the_judge_replays_a_batch_and_names_what_does_not_follow():
    sim, judge = make_simulator(REACHER, {}), physics_of(REACHER, {})
    b = _batch(sim, 11.0)
    seed = np.array([11.0])
    assert judge.implausible(seed, b.X, b.U, b.costs, b.success, b.O) == []
    assert "costs are not what the actions give" in judge.implausible(
        seed, b.X, b.U, b.costs - 1.0, b.success, b.O
    )
    assert "states are not what the actions give" in judge.implausible(
        np.array([12.0]), b.X, b.U, b.costs, b.success, b.O
    )
    forged = b.success.copy()
    forged[0] = True
    assert judge.implausible(seed, b.X, b.U, b.costs, forged, b.O) == [
        "successes are not what the actions give"
    ]
    assert judge.implausible(seed, b.X, 2 * b.U + 1.5, b.costs, b.success, b.O) == [
        "actions outside the action space"
    ]
    assert "reset seed" in judge.implausible(np.array([-1.0]), b.X, b.U, b.costs, b.success)[0]


def test_a_seed_is_an_integer_of_the_seed_space():
    assert reset_seed(np.array([12.9])) == 12
    for bad in ([-1.0], [2.0**31], [1.0, 2.0]):
        with pytest.raises(ValueError, match="reset seed"):
            reset_seed(np.array(bad))


def test_an_env_the_adapter_cannot_take_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="gym:NoSuchEnv-v0"):
        task_plugin("gym:NoSuchEnv-v0")
    with pytest.raises(ValueError, match="1-D Box action"):
        GymSimulator("CartPole-v1")  # discrete actions
    with pytest.raises(ValueError, match="family of tasks"):
        task_plugin("gym")


def test_an_evaluation_of_a_gym_run_has_no_success_by_seed_range(tmp_path):
    from services.config import resolve_config
    from services.evaluate import evaluate
    from services.inprocess import train_local
    from services.summary import evaluation_text
    from tests.conftest import SMALL

    config = resolve_config(None, [*SMALL, "algorithm.policy.steps=5"], REACHER)
    train_local(config, tmp_path)
    result = evaluate(tmp_path, 3, seed=4242)
    assert result["by_parameter"] is None and len(result["costs"]) == 3
    assert "by pose parameter" not in evaluation_text(result, "instances", tmp_path)


@pytest.mark.parametrize("env_id", ["Reacher-v5", "Pusher-v5"])
def test_a_declared_cost_is_minus_the_env_s_reward_of_the_next_state(env_id):
    """COSTS: cost_t = model(x_{t+1}, u_t), with the cones' tips made sharp again."""
    from dataclasses import replace

    sim = make_simulator(f"gym:{env_id}", {})
    model = sim.spec.cost
    assert model is not None and model.state == "next"
    noise = np.random.default_rng(2).standard_normal((3, sim.spec.T, sim.spec.dU))
    batch = sim.rollout(np.array([5.0]), lambda t, x, o, e: e, noise)
    sharp = replace(model, distances=tuple(replace(d, alpha=1e-15) for d in model.distances))
    value = sharp.value(batch.X[:, 1:], batch.U[:, :-1])
    np.testing.assert_allclose(value, batch.costs[:, :-1], rtol=1e-6, atol=1e-9)
    # Rounded (alpha 1e-4), each distance is at most 1 cm off.
    off = model.value(batch.X[:, 1:], batch.U[:, :-1]) - value
    assert (off >= 0).all() and off.max() <= 0.01 * sum(d.weight for d in model.distances)


def test_an_env_without_a_declared_cost_has_none_and_the_lqr_step_says_so():
    from pigps.config import AlgorithmConfig
    from pigps.mdgps import MDGPS

    spec = make_simulator("gym:InvertedPendulum-v5", {}).spec
    assert spec.cost is None
    definition = task_definition("gym:InvertedPendulum-v5", {}, 0.1)
    config = AlgorithmConfig.model_validate({"local_step": "lqr", "lqr": {"cost_model": "task"}})
    with pytest.raises(ValueError, match="declares no cost model"):
        MDGPS(config, spec, definition.fixed_instances, definition.initial_controllers)
