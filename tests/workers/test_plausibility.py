"""The learner's judge of what a worker claims: honest rollouts pass, what no rollout of
the task gives is named (the point mass is replayed exactly; the arm is held to its
joints' range, speed, reach, actuator limits and the costs' lower bound)."""

import numpy as np
import pytest

from pigps.actors import controller_actor
from pigps.tasks.pointmass import PointMass
from workers.tasks import make_simulator, physics_of


def _honest_arm_batch(task: str, n: int = 3):
    sim = make_simulator(task, {})
    controller = sim.demonstration(sim.nominal, variance=1.0)
    noise = np.random.default_rng(0).standard_normal((n, sim.T, sim.spec.dU))
    return sim, sim.rollout(sim.nominal, controller_actor(controller), noise)


@pytest.mark.parametrize("task", ["door", "bottle"])
def test_an_honest_arm_batch_passes_and_each_lie_is_named(task):
    sim, b = _honest_arm_batch(task)
    judge = physics_of(task, {})  # as the learner makes it
    p = sim.nominal
    assert judge.implausible(p, b.X, b.U, b.costs, b.success) == []
    lies = {
        "actuator limits": (b.X, b.U * 100, b.costs),
        "joint speeds": (b.X + np.eye(34)[7] * 500, b.U, b.costs),
        "hand points": (b.X + np.eye(34)[16] * 5, b.U, b.costs),
        "costs below": (b.X, b.U, b.costs * 0.5),
        "joint angles": (b.X + np.eye(34)[0] * 10, b.U, b.costs),
    }
    for words, (X, U, costs) in lies.items():
        why = judge.implausible(p, X, U, costs, b.success)
        assert any(words in w for w in why), (words, why)


@pytest.mark.parametrize("task", ["door", "bottle"])
def test_the_most_violent_honest_rollouts_pass(task):
    # Bang-bang torques at the actuator limits, switching every 1 to 40 steps: the arm
    # slams into its soft joint limits. A check tighter than the simulation stalls a run
    # (the same job is rejected from every worker, for good): it happened with 0.1 rad.
    from workers.arm_env import ARM_JOINTS

    sim = make_simulator(task, {})
    judge = physics_of(task, {})
    limits = np.maximum(np.abs(sim.ctrl_lo), np.abs(sim.ctrl_hi))
    q_range = sim.model.jnt_range[[sim.model.joint(j).id for j in ARM_JOINTS]]
    past = 0.0
    for hold in (1, 3, 10, 40):
        signs = np.random.default_rng(hold).standard_normal((4, sim.T // hold + 1, sim.spec.dU))
        noise = np.repeat(signs, hold, axis=1)[:, : sim.T]
        b = sim.rollout(sim.nominal, lambda t, X, O, e: limits * np.sign(e), noise)
        assert judge.implausible(sim.nominal, b.X, b.U, b.costs, b.success) == [], hold
        q = b.X[..., :7]
        past = max(past, float(np.max(np.maximum(q_range[:, 0] - q, q - q_range[:, 1]))))
    assert past > 0.1  # the soft limits gave way: these rollouts test the slack


def test_a_point_mass_batch_is_replayed_exactly():
    sim = PointMass()
    goal = np.array([1.0, 0.2])
    noise = np.random.default_rng(1).standard_normal((4, sim.spec.T, 2))
    b = sim.rollout(goal, lambda t, x, o, e: 2.0 * (goal - x[:, :2]) - x[:, 2:] + e, noise)
    assert sim.implausible(goal, b.X, b.U, b.costs, b.success) == []
    forged_success = np.ones_like(b.success)
    assert not b.success.all()
    assert sim.implausible(goal, b.X, b.U, b.costs, forged_success) == [
        "successes are not what the actions give"
    ]
    assert sim.implausible(goal, b.X, b.U, b.costs * 0.99, b.success) == [
        "costs are not what the actions give"
    ]
    moved = b.X.copy()
    moved[:, 50, 0] += 1e-6
    assert "states are not what the actions give" in sim.implausible(
        goal, moved, b.U, b.costs, b.success
    )
