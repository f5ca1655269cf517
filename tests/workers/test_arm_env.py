"""Demonstration paths: in motion from the start to the last waypoint, unless asked to
pause; the observation, with and without the hand points relative to the target."""

import mujoco
import numpy as np
import pytest

from pigps.actors import controller_actor
from pigps.tasks.arm import DO, DX, HAND_POINTS
from workers.arm_env import HOME
from workers.bottle import BottleTask
from workers.door import DoorTask


@pytest.fixture(scope="module", params=["door", "bottle"])
def task(request):
    return DoorTask() if request.param == "door" else BottleTask()


def _resting_steps(task, demo_pauses: bool) -> list[int]:
    """Steps of the nominal demonstration, before its last 30, at which the arm is still."""
    task.demo_pauses = demo_pauses
    try:
        controller = task.demonstration(task.nominal, 1.0)
    finally:
        task.demo_pauses = False
    batch = task.rollout(task.nominal, controller_actor(controller), np.zeros((1, task.T, 8)))
    assert batch.success[0]
    speed = np.abs(batch.X[0, :, 7:14]).max(axis=1)
    return [t for t in range(2, task.T - 30) if speed[t] < 0.05]


def test_demonstrations_do_not_rest_before_the_end(task):
    # A pause is a state the time-invariant global policy cannot tell from one to leave.
    assert len(_resting_steps(task, demo_pauses=False)) <= 1


def test_demo_pauses_makes_the_arm_stop_at_the_waypoints(task):
    assert len(_resting_steps(task, demo_pauses=True)) >= 3


def test_the_path_passes_its_waypoints_and_ends_at_rest(task):
    rng = np.random.default_rng(0)
    waypoints = [(10, rng.normal(size=7)), (30, rng.normal(size=7)), (50, rng.normal(size=7))]
    q, qd = task.path(waypoints)
    for t, target in waypoints:
        np.testing.assert_allclose(q[t - 1], target, atol=1e-9)
    assert np.abs(qd[5:45]).max(axis=1).min() > 0  # moving through the middle waypoints
    np.testing.assert_allclose(qd[50:], 0.0, atol=1e-9)
    np.testing.assert_allclose(q[50:], np.broadcast_to(waypoints[-1][1], (task.T - 50, 7)))


@pytest.fixture(scope="module", params=["door", "bottle"])
def relative_task(request):
    cls = DoorTask if request.param == "door" else BottleTask
    return cls(relative_points=True)


def test_relative_points_vanish_with_the_hand_at_its_target(relative_task):
    task = relative_task
    pose = task.instances.center + 0.2 * (task.instances.high - task.instances.center)
    pos, R = task.target_hand(pose)
    data = task.new_data(pose)
    data.qpos[task.arm_qpos] = task.ik(pos, R, HOME)
    mujoco.mj_forward(task.model, data)
    x = task.state(data)
    o = task.observe(x, pose)
    assert o.shape == (task.spec.dO,) == (DO + 9,)
    np.testing.assert_array_equal(o[:DX], x)
    np.testing.assert_array_equal(o[DX : DX + 3], pose)
    assert np.abs(o[DO:]).max() < 1e-2  # the IK's tolerance
    # At the start the hand is far from it: the features are the hand points' offsets.
    start = task.new_data(pose)
    x0 = task.state(start)
    np.testing.assert_allclose(
        task.observe(x0, pose)[DO:], x0[HAND_POINTS] - task.target_points(pose)
    )
    assert np.abs(task.observe(x0, pose)[DO:]).max() > 0.1


def test_rollout_observations_are_observe_of_its_states(relative_task):
    task = relative_task
    pose = task.instances.center
    noise = np.random.default_rng(0).standard_normal((2, task.T, 8))
    batch = task.rollout(pose, controller_actor(task.demonstration(pose, 1.0)), noise)
    assert batch.O.shape == (2, task.T, DO + 9)
    for t in (0, task.T // 2, task.T - 1):
        np.testing.assert_allclose(batch.O[1, t], task.observe(batch.X[1, t], pose))
