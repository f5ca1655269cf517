"""Demonstration paths: in motion from the start to the last waypoint, unless asked to pause."""

import numpy as np
import pytest

from pigps.actors import controller_actor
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
