import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import workers.gym_envs  # noqa: F401 - registers the ids
from pigps.tasks.arm import HAND_POINTS

# The checker's advice that does not apply: the actions are torques in newton-metres, not
# a normalised range, and the observed velocities have no bound.
ADVISORIES = (
    "symmetric and normalized space",
    "minimum value is -infinity",
    "maximum value is infinity",
)


@pytest.mark.parametrize("env_id", ["pigps/Door-v0", "pigps/Bottle-v0"])
def test_check_env_passes(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()
    other = [str(w.message) for w in caught if not any(a in str(w.message) for a in ADVISORIES)]
    assert other == []


def test_episode_is_truncated_at_the_horizon_and_reports_success():
    env = gym.make("pigps/Door-v0").unwrapped
    obs, info = env.reset(seed=3)
    assert obs.shape == (37,) and env.task.instances.contains(info["pose"])
    for _ in range(99):
        _, reward, terminated, truncated, info = env.step(np.zeros(8))
        assert not terminated and not truncated and reward <= 0
    _, _, _, truncated, info = env.step(np.zeros(8))
    assert truncated and info["success"] is False


def test_bad_pose_is_refused():
    env = gym.make("pigps/Door-v0").unwrapped
    with pytest.raises(ValueError, match="pose"):
        env.reset(options={"pose": [5.0, 0.0, 0.0]})


def test_relative_points_widen_the_observation_space():
    env = gym.make("pigps/Bottle-v0", relative_points=True).unwrapped
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == obs.shape == (46,)
    np.testing.assert_allclose(obs[37:], obs[HAND_POINTS] - env.task.target_points(info["pose"]))


@pytest.mark.parametrize("env_id", ["pigps/Door-v0", "pigps/Bottle-v0"])
def test_pixels_give_the_camera_image_and_the_robot_state_and_pass_check_env(env_id):
    env = gym.make(env_id, observation="pixels", render_mode="rgb_array").unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    other = [str(w.message) for w in caught if not any(a in str(w.message) for a in ADVISORIES)]
    assert other == []
    obs, _ = env.reset(seed=1)
    assert set(obs) == {"image", "state"}
    assert obs["image"].shape == (64, 80, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (34,)  # the robot alone: the pose is in the pixels
    np.testing.assert_array_equal(env.render(), obs["image"])
    moved, *_ = env.step(np.full(8, 5.0))
    assert not np.array_equal(moved["image"], obs["image"])
    env.close()
