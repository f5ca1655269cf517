"""Where a policy fails: success rates over bins of the pose parameters."""

import numpy as np
import pytest

from pigps.tasks.spec import InstanceSpace
from services.evaluate import (
    format_at_edges,
    format_by_parameter,
    success_at_edges,
    success_by_parameter,
)

SPACE = InstanceSpace(("x", "yaw"), low=[0.0, -1.0], high=[1.0, 1.0])


def test_success_is_split_by_equal_thirds_of_each_parameter():
    poses = np.array([[0.1, -0.9], [0.2, 0.0], [0.5, 0.1], [0.9, 0.9], [1.0, 0.95]])
    success = np.array([False, False, True, True, False])
    table = success_by_parameter(poses, success, SPACE)
    x = table["x"]
    assert [c["poses"] for c in x] == [2, 1, 2]  # the upper bound falls in the last bin
    assert [c["success_rate"] for c in x] == [0.0, 1.0, 0.5]
    assert x[0]["low"] == 0.0 and x[2]["high"] == 1.0
    assert x[0]["high"] == pytest.approx(1 / 3)
    yaw = table["yaw"]
    assert [c["poses"] for c in yaw] == [1, 2, 2]
    assert [c["success_rate"] for c in yaw] == [0.0, 0.5, 0.5]
    text = format_by_parameter(table)
    assert text.splitlines()[0].split() == [
        "x",
        "0.00..0.33",
        "0%",
        "(2)",
        "0.33..0.67",
        "100%",
        "(1)",
        "0.67..1.00",
        "50%",
        "(2)",
    ]


def test_an_empty_bin_has_no_rate_and_bad_shapes_are_refused():
    table = success_by_parameter(np.array([[0.1, 0.0]]), np.array([True]), SPACE, bins=2)
    assert table["x"][1] == {"low": 0.5, "high": 1.0, "poses": 0, "success_rate": None}
    assert "- (0)" in format_by_parameter(table)
    with pytest.raises(ValueError, match="bins"):
        success_by_parameter(np.zeros((2, 3)), np.zeros(2, bool), SPACE)
    with pytest.raises(ValueError, match="bins"):
        success_by_parameter(np.zeros((2, 2)), np.zeros(2, bool), SPACE, bins=0)


def test_success_near_the_range_s_edges_is_told_apart_from_inside():
    poses = np.array([[0.05, 0.0], [0.5, 0.95], [0.5, 0.0], [0.3, -0.5], [0.95, -0.95]])
    success = np.array([False, True, True, True, False])
    table = success_at_edges(poses, success, SPACE)
    assert table["edge"] == {"poses": 3, "success_rate": pytest.approx(1 / 3)}
    assert table["inside"] == {"poses": 2, "success_rate": 1.0}
    assert format_at_edges(table).endswith("edges (any parameter) 33% (3), inside 100% (2)")
    nothing_inside = success_at_edges(poses[:1], success[:1], SPACE)
    assert nothing_inside["inside"] == {"poses": 0, "success_rate": None}
    assert "inside - (0)" in format_at_edges(nothing_inside)
    with pytest.raises(ValueError, match="edges within"):
        success_at_edges(poses, success, SPACE, within=0.5)
    flat = InstanceSpace(("x", "z"), low=[0.0, 2.0], high=[1.0, 2.0])  # z never varies
    table = success_at_edges(np.array([[0.5, 2.0], [0.0, 2.0]]), np.array([True, False]), flat)
    assert table["inside"]["poses"] == 1 and table["edge"]["poses"] == 1


def test_the_pose_head_s_error_is_told_apart_on_successes_and_failures():
    from services.summary import pose_error_text

    text = pose_error_text([True, False, True, False], [0.01, 0.05, 0.03, 0.07])
    assert "successes 2.00 cm (2 poses)" in text and "failures 6.00 cm (2 poses)" in text
    assert "failures" not in pose_error_text([True], [0.01])
