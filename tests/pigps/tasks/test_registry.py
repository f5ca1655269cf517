"""Task definitions by name: the learner's spec agrees with the worker's simulator."""

import numpy as np
import pytest

from pigps.tasks.arm import DO
from pigps.tasks.options import BottleOptions
from pigps.tasks.registry import read_options, task_definition
from workers.tasks import make_simulator


@pytest.mark.parametrize("task", ["door", "bottle"])
@pytest.mark.parametrize("relative", [False, True])
def test_relative_points_widen_the_observation_on_both_sides(task, relative):
    options = {"demos": 5, "relative_points": relative}
    spec = task_definition(task, options, 1.0).spec
    assert spec.dO == DO + 9 * relative
    assert make_simulator(task, options).spec == spec


def test_an_unknown_arm_option_is_refused_by_name():
    with pytest.raises(ValueError, match="relative_point"):
        task_definition("bottle", {"relative_point": True}, 1.0)


def test_a_switch_that_is_not_a_bool_is_refused_on_both_sides():
    # `--set task_options.relative_points=no` arrives as the string "no", which is truthy.
    for build in (lambda o: task_definition("door", o, 1.0), lambda o: make_simulator("door", o)):
        with pytest.raises(ValueError, match="relative_points: Input should be a valid boolean"):
            build({"relative_points": "no"})


def test_the_bottle_gripper_opening_is_checked_on_both_sides_and_reaches_the_model():
    sides = (lambda o: task_definition("bottle", o, 1.0), lambda o: make_simulator("bottle", o))
    for build in sides:
        for bad in ("0.14", True, 0.05, 0.3):
            with pytest.raises(ValueError, match="finger_gap"):
                build({"finger_gap": bad})
    with pytest.raises(ValueError, match="unknown door options"):
        task_definition("door", {"finger_gap": 0.14}, 1.0)
    m = make_simulator("bottle", {"finger_gap": 0.14}).model
    assert m.jnt_range[m.joint("finger_l").id, 1] == pytest.approx(0.07 - 0.004)
    assert make_simulator("bottle", {}).model.jnt_range[m.joint("finger_l").id, 1] == (
        pytest.approx(0.05 - 0.004)
    )


def test_the_hand_yaw_follow_is_checked_on_both_sides_and_reaches_the_demonstrations():
    sides = (lambda o: task_definition("bottle", o, 1.0), lambda o: make_simulator("bottle", o))
    for build in sides:
        for bad in ("0", True, -0.1, 1.5):
            with pytest.raises(ValueError, match="hand_yaw_follow"):
                build({"hand_yaw_follow": bad})
    with pytest.raises(ValueError, match="unknown door options"):
        task_definition("door", {"hand_yaw_follow": 0.0}, 1.0)
    assert make_simulator("bottle", {"hand_yaw_follow": 0}).hand_yaw_follow == 0.0
    assert make_simulator("bottle", {}).hand_yaw_follow == 1.0


@pytest.mark.parametrize("task", ["door", "bottle"])
def test_demo_spread_moves_the_demonstrated_corners_towards_the_range_edges(task):
    default = task_definition(task, {}, 1.0)
    wide = task_definition(task, {"demo_spread": 0.9}, 1.0)
    space = default.spec.instances
    np.testing.assert_allclose(default.fixed_instances[0], space.center)
    np.testing.assert_allclose(wide.fixed_instances[0], space.center)
    offset = np.abs(wide.fixed_instances[1:] - space.center)
    width = space.high - space.low
    np.testing.assert_allclose(offset, np.broadcast_to(0.45 * width, offset.shape))
    np.testing.assert_allclose(
        wide.fixed_instances[1:] - space.center, 1.5 * (default.fixed_instances[1:] - space.center)
    )
    for bad in (0.0, 1.2, "0.9", True):
        with pytest.raises(ValueError, match="demo_spread"):
            task_definition(task, {"demo_spread": bad}, 1.0)


def test_options_fill_in_every_default_and_check_the_rest():
    bottle = read_options("bottle", {"demos": 5, "hand_yaw_follow": 0})
    assert isinstance(bottle, BottleOptions) and read_options("bottle", bottle) is bottle
    assert bottle.model_dump() == {
        "demos": 5,
        "demo_spread": 0.6,
        "demo_pauses": False,
        "relative_points": False,
        "observation": "state",
        "first_image": True,
        "camera_input": "features",
        "camera_steps": None,
        "visual_randomisation": False,
        "camera_height": 64,
        "camera_width": 80,
        "camera_samples": 0,
        "vision_precision": "float32",
        "finger_gap": 0.10,
        "hand_yaw_follow": 0.0,
        "final_l1_weight": 0.0,
        "reach_weight": 0.0,
        "camera_view": "shoulder",
        "bottle_label": False,
        "bottle_two_tone": False,
    }
    assert read_options("door", {}) == read_options("door", {"demo_spread": 0.6})
    assert read_options("pointmass", {}).model_dump() == {"fixed_instances": 1, "step_delay_s": 0.0}
    with pytest.raises(ValueError, match="unknown task 'cart'"):
        read_options("cart", {})
    with pytest.raises(ValueError, match="finger_gap"):
        read_options("bottle", {"finger_gap": 1.0})
    with pytest.raises(ValueError, match="unknown door options"):
        read_options("door", {"finger_gap": 0.1})


def test_a_run_config_holds_its_task_s_own_options_model():
    from services.config import load_config

    config = load_config(overrides=["task=bottle", "task_options.finger_gap=0.12"])
    assert isinstance(config.task_options, BottleOptions) and config.task_options.finger_gap == 0.12
    assert load_config(overrides=["task=door"]).task_options == read_options("door", {})
    with pytest.raises(ValueError, match="unknown door options"):
        load_config(overrides=["task=door", "task_options.finger_gap=0.12"])


def test_the_built_in_tasks_register_as_entry_points_like_any_plugin():
    from importlib.metadata import entry_points

    import workers.tasks
    from pigps.tasks.registry import GROUP, task_plugin

    declared = {ep.name: ep.value for ep in entry_points(group=GROUP)}
    assert declared["door"] == "workers.tasks:DOOR" and declared["gym"] == "workers.gym_tasks:GYM"
    assert task_plugin("door") is workers.tasks.DOOR
    assert task_plugin("bottle").options is BottleOptions
    with pytest.raises(ValueError, match="one task, not a family"):
        task_plugin("door:left")


def test_an_entry_point_that_is_not_a_task_is_refused_by_name(monkeypatch):
    from importlib.metadata import EntryPoint

    from pigps.tasks import registry

    fake = EntryPoint(name="broken", value="numpy:pi", group=registry.GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: {"broken": fake})
    registry._load.cache_clear()
    registry.task_plugin.cache_clear()
    try:
        with pytest.raises(TypeError, match=r"broken = 'numpy:pi'.*not a pigps TaskPlugin"):
            registry.task_plugin("broken")
    finally:
        registry._load.cache_clear()
        registry.task_plugin.cache_clear()
