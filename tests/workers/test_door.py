import numpy as np
import pytest

from pigps.actors import controller_actor
from pigps.tasks.arm import DOOR
from tests.workers.conftest import demo_success_rate
from workers.door import LATCH_RELEASE, DoorTask


@pytest.fixture(scope="module")
def task():
    return DoorTask()


def test_model_compiles_with_the_stated_dimensions(task):
    assert task.model.nu == 8 and task.model.opt.timestep == 0.002
    data = task.new_data(task.nominal)
    assert task.state(data).shape == (34,) and task.spec == DOOR


def test_demonstrations_open_the_door_across_the_whole_range(task):
    assert demo_success_rate(task, seed=2024) >= 0.9


def test_latch_holds_the_door_when_the_handle_is_not_turned(task):
    task.apply_instance(task.nominal)
    data = task.new_data(task.nominal)
    door_dof = task.model.jnt_dofadr[task.model.joint("door_hinge").id]
    for _ in range(20):
        data.qfrc_applied[door_dof] = 20.0  # shove the door open with 20 Nm
        task.step(data, np.zeros(8))
    assert task.handle_angle(data) < LATCH_RELEASE
    assert task.door_angle(data) < 0.01


def test_turned_handle_releases_the_latch(task):
    task.apply_instance(task.nominal)
    data = task.new_data(task.nominal)
    model = task.model
    door_dof = model.jnt_dofadr[model.joint("door_hinge").id]
    handle_dof = model.jnt_dofadr[model.joint("handle_hinge").id]
    for _ in range(20):
        data.qfrc_applied[handle_dof] = 2.0  # turn the handle down
        data.qfrc_applied[door_dof] = 20.0
        task.step(data, np.zeros(8))
    assert task.door_angle(data) > 0.1


def test_randomisation_covers_exactly_the_stated_ranges(task):
    space = task.instances
    np.testing.assert_allclose(space.high - space.low, [0.16, 0.08, np.deg2rad(60)])
    samples = space.sample(np.random.default_rng(0), 5000)
    assert (samples >= space.low).all() and (samples <= space.high).all()
    np.testing.assert_allclose(samples.min(axis=0), space.low, atol=0.01)
    np.testing.assert_allclose(samples.max(axis=0), space.high, atol=0.01)


def test_pose_is_applied_without_recompiling(task):
    pose = np.array([0.58, -0.03, 0.4])
    task.apply_instance(pose)
    data = task.new_data(pose)
    np.testing.assert_allclose(data.xpos[task.frame][:2], pose[:2])
    task.apply_instance(task.nominal)


def test_seeded_rollout_is_deterministic(task):
    controller = task.demonstration(task.nominal, 0.5)
    noise = np.random.default_rng(7).standard_normal((3, 100, 8))
    a = task.rollout(task.nominal, controller_actor(controller), noise)
    b = task.rollout(task.nominal, controller_actor(controller), noise)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.costs, b.costs)
    assert not np.allclose(a.X[0], a.X[1])  # samples differ by their noise


def test_each_rollout_says_how_it_ended(task):
    pose, still = task.nominal, np.zeros((1, task.T, 8))
    demo = task.rollout(pose, controller_actor(task.demonstration(pose, 1e-6)), still)
    assert demo.success[0] and task.last_outcomes == ["opened"]
    idle = task.rollout(pose, lambda t, x, o, e: np.zeros((1, 8)), still)
    assert not idle.success[0] and task.last_outcomes == ["handle not moved"]
