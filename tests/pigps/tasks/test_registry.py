"""Task definitions by name: the learner's spec agrees with the worker's simulator."""

import pytest

from pigps.tasks.arm import DO
from pigps.tasks.registry import task_definition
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
        with pytest.raises(ValueError, match="true or false"):
            build({"relative_points": "no"})
