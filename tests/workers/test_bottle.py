import numpy as np
import pytest

from pigps.actors import controller_actor
from tests.workers.conftest import demo_success_rate
from workers.bottle import BottleTask


@pytest.fixture(scope="module")
def task():
    return BottleTask()


def test_demonstrations_place_the_bottle_across_the_whole_range(task):
    assert demo_success_rate(task, seed=99) >= 0.9


def test_a_wider_gripper_still_places_the_bottle_across_the_range():
    assert demo_success_rate(BottleTask(finger_gap=0.14), seed=99, n=6) >= 0.85


def test_a_hand_that_does_not_turn_with_the_bottle_still_places_it_across_the_range():
    # The box's diagonal (7.5 cm) fits the open gripper (10 cm): the closing fingers turn
    # the bottle into line with them, whatever its yaw.
    task = BottleTask(hand_yaw_follow=0.0)
    yaws = [
        np.arctan2(*task.target_hand(np.array([0.5, -0.1, yaw]))[1][1::-1, 0])
        for yaw in (-1.0, 0.0, 1.0)
    ]
    np.testing.assert_allclose(np.unwrap(yaws), np.unwrap(yaws)[0])
    assert demo_success_rate(task, seed=99) >= 0.9


def test_randomisation_covers_exactly_the_stated_ranges(task):
    space = task.instances
    np.testing.assert_allclose(space.high - space.low, [0.30, 0.40, np.deg2rad(120)])


def test_untouched_bottle_fails_and_costs_more_than_a_placed_one(task):
    pose = task.nominal
    idle = task.rollout(pose, lambda t, x, o, e: np.zeros((1, 8)), np.zeros((1, 200, 8)))
    demo = task.rollout(
        pose, controller_actor(task.demonstration(pose, 1e-6)), np.zeros((1, 200, 8))
    )
    assert not idle.success[0] and demo.success[0]
    assert idle.costs.sum() > 10 * demo.costs.sum()


def test_the_demonstrated_grasp_is_continuous_in_the_bottle_pose(task):
    # The global policy interpolates between demonstrations: the grasp's joint path must
    # not jump (e.g. by turning the hand a half turn) anywhere in the range.
    space = task.instances
    rng = np.random.default_rng(4)
    for corner in (space.low, space.high, rng.uniform(space.low, space.high)):
        paths = [
            [q for _, q in task.demo_waypoints(np.array([corner[0], corner[1], yaw]))]
            for yaw in np.linspace(space.low[2], space.high[2], 9)
        ]
        step = np.abs(np.diff(np.array(paths), axis=0)).max()
        # 15 deg of bottle yaw turns the wrist by 0.26 rad; a half turn would be ~pi.
        assert step < 0.5, f"grasp jumps by {step:.2f} rad between 15-deg yaw steps at {corner}"


def _demo_with_finger(task, pose, finger, steps):
    """The demonstration with the finger force replaced by `finger` during `steps`."""
    demo = controller_actor(task.demonstration(pose, 1e-6))

    def act(t, x, o, e):
        u = demo(t, x, o, e)
        if t in steps:
            u[:, 7] = finger
        return u

    return act


def test_each_rollout_says_how_it_ended(task):
    pose, still = task.nominal, np.zeros((1, 200, 8))
    outcomes = {}
    actors = {
        "placed": controller_actor(task.demonstration(pose, 1e-6)),
        "idle": lambda t, x, o, e: np.zeros((1, 8)),
        "never releases": _demo_with_finger(task, pose, 13.0, range(140, 200)),
        "drops it on the way": _demo_with_finger(task, pose, -3.0, range(95, 200)),
    }
    for name, actor in actors.items():
        batch = task.rollout(pose, actor, still)
        outcomes[name] = (bool(batch.success[0]), task.last_outcomes[0])
    assert outcomes["placed"] == (True, "placed")
    assert outcomes["idle"] == (False, "never lifted")
    assert outcomes["never releases"] == (False, "still held")
    assert outcomes["drops it on the way"][0] is False
    assert outcomes["drops it on the way"][1] in ("fell over", "placed off the goal")


def test_the_final_l1_term_adds_the_ramp_of_each_axis_points_distance():
    from workers.bottle import L1_ALPHA
    from workers.tasks import make_simulator

    plain, sharp = BottleTask(), make_simulator("bottle", {"final_l1_weight": 10.0})
    offsets = np.array([0.0, 0.01, 0.05])  # the bottle on the goal, 1 cm and 5 cm off in x
    readings = np.zeros((3, 18))
    readings[:, 7:16] = (
        plain.goal_points[None] + np.array([1.0, 0, 0]) * offsets[:, None, None]
    ).reshape(3, 9)
    U = np.zeros((3, 8))
    last = plain.T - 1
    extra = sharp.costs(readings, last, U, plain.nominal) - plain.costs(
        readings, last, U, plain.nominal
    )
    np.testing.assert_allclose(extra, 10.0 * 3 * np.sqrt(L1_ALPHA + offsets**2))
    np.testing.assert_allclose(plain.costs(readings, last, U, plain.nominal), 100 * 3 * offsets**2)
    mid = plain.T // 2  # only the final step carries the term
    np.testing.assert_array_equal(sharp.costs(readings, mid, U, plain.nominal), 0.0)


@pytest.mark.parametrize("marking", [{"label": True}, {"two_tone": True}])
def test_the_label_changes_what_the_camera_sees_and_nothing_of_the_physics(marking):
    """bottle_label (two visual-only geoms) and bottle_two_tone (one): masses, inertias,
    a noisy rollout's states and costs are the same bit for bit, and the camera sees a
    few of the bottle's pixels turn yellow (red and green over blue), nothing else."""
    from workers.camera import Camera

    plain, labelled = BottleTask(), BottleTask(**marking)
    assert labelled.model.ngeom == plain.model.ngeom + (2 if "label" in marking else 1)
    np.testing.assert_array_equal(labelled.model.body_mass, plain.model.body_mass)
    np.testing.assert_array_equal(labelled.model.body_inertia, plain.model.body_inertia)
    pose = np.array([0.55, -0.2, 0.7])
    noise = np.random.default_rng(4).standard_normal((2, plain.T, plain.spec.dU))
    runs = [
        t.rollout(pose, controller_actor(t.demonstration(pose, 1.0)), noise)
        for t in (plain, labelled)
    ]
    np.testing.assert_array_equal(runs[0].X, runs[1].X)
    np.testing.assert_array_equal(runs[0].costs, runs[1].costs)

    def image(task: BottleTask) -> np.ndarray:
        task.apply_instance(pose)
        data = task.new_data(pose)
        with Camera(task.model, 64, 80) as camera:
            return camera.frame(data).astype(int)

    before, after = image(plain), image(labelled)
    changed = np.any(before != after, axis=-1)
    assert 0 < changed.sum() < 0.02 * changed.size  # a few of the bottle's pixels
    yellow = after[changed]
    assert np.all(yellow[:, 0] > yellow[:, 2]) and np.all(yellow[:, 1] > yellow[:, 2])


def test_only_the_two_tone_marking_tells_a_half_turn_apart():
    """The bottle with its two ends labelled looks the same turned by half a turn (the
    pose head cannot see the turn from it); with its +x half yellow it does not: turned
    so that the yellow end faces the camera, many more of its pixels are yellow."""
    from workers.camera import Camera

    def image(task: BottleTask, yaw: float) -> np.ndarray:
        pose = np.array([0.5, -0.1, yaw])
        task.apply_instance(pose)
        with Camera(task.model, 64, 80) as camera:
            return camera.frame(task.new_data(pose)).astype(int)

    def changed(a: np.ndarray, b: np.ndarray) -> int:
        return int(np.any(a != b, axis=-1).sum())

    plain, ends, halves = BottleTask(), BottleTask(label=True), BottleTask(two_tone=True)
    away, facing = 0.3, 0.3 + np.pi  # the camera looks along about +x, from behind the robot
    assert changed(image(ends, away), image(ends, facing)) == 0
    assert changed(image(halves, away), image(halves, facing)) >= 8
    yellow_away = changed(image(halves, away), image(plain, away))
    yellow_facing = changed(image(halves, facing), image(plain, facing))
    assert yellow_facing >= yellow_away + 8


def test_the_reach_term_costs_the_hands_sideways_miss_while_the_fingers_close():
    from workers.bottle import REACH_STEPS
    from workers.tasks import make_simulator

    plain, reaching = BottleTask(), make_simulator("bottle", {"reach_weight": 110.0})
    readings = np.zeros((3, 18))
    readings[:, 10:12] = [0.5, -0.1]  # the bottle's middle
    readings[:, 16:18] = [[0.5, -0.1], [0.53, -0.1], [0.5, -0.06]]  # on it, 3 cm, 4 cm off
    U = np.zeros((3, 8))
    t = REACH_STEPS[0]
    extra = reaching.costs(readings, t, U, plain.nominal)
    extra = extra - plain.costs(readings, t, U, plain.nominal)
    np.testing.assert_allclose(extra, 110.0 / len(REACH_STEPS) * np.array([0.0, 0.03**2, 0.04**2]))
    for outside in (REACH_STEPS[0] - 1, REACH_STEPS[-1] + 1):
        np.testing.assert_array_equal(
            reaching.costs(readings, outside, U, plain.nominal),
            plain.costs(readings, outside, U, plain.nominal),
        )


def test_the_readings_carry_the_hands_x_y_after_the_bottles_points():
    from workers.tasks import make_simulator

    task = make_simulator("bottle", {"reach_weight": 1000.0})
    data = task.new_data(task.nominal)
    r = task.readings(data)
    np.testing.assert_allclose(r[16:18], data.site_xpos[task.ee_site, :2])
    np.testing.assert_allclose(r[10:12], data.xpos[task.bottle, :2])
