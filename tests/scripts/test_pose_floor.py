"""scripts/pose_floor.py: the linear pose head's floor from perfect feature points."""

import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "pose_floor.py"
spec = importlib.util.spec_from_file_location("pose_floor", SCRIPT)
pose_floor = importlib.util.module_from_spec(spec)
spec.loader.exec_module(pose_floor)


def test_an_affine_world_is_recovered_exactly():
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 80, (200, 6))
    world = np.c_[pixels, pixels[:, :3]] @ rng.normal(size=(9, 9)) + rng.normal(size=9)
    assert np.allclose(pose_floor.linear_errors(pixels, world), 0.0, atol=1e-9)


def test_the_bottle_s_yaw_point_is_a_pixel_from_its_centre_at_64x80():
    world, pixels = pose_floor.projected("bottle", 64, 80, poses=400, seed=1)
    assert world.shape == (400, 9) and pixels.shape == (400, 6)
    apart = np.linalg.norm(pixels[:, 2:4] - pixels[:, :2], axis=1).mean()
    assert 0.8 < apart < 1.6
    blind = pose_floor.linear_errors(pixels[:, :2], world)  # the centre's pixel alone
    seeing = pose_floor.linear_errors(pixels, world)
    assert blind[1] > 0.01 and seeing.max() < 0.002  # metres: the yaw is what is missing
