"""scripts/pusher_breakdown.py: its episode's parts add up to the return, on real Pusher."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "pusher_breakdown.py"


def _script():
    spec = importlib.util.spec_from_file_location("pusher_breakdown", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_an_episodes_parts_sum_to_its_return_and_still_arms_move_nothing():
    script = _script()
    env = gym.make("Pusher-v5")
    still = script.episode(env, 3, lambda t, o: np.zeros(7))
    assert sum(still[p] for p in script.PARTS) == pytest.approx(still["return"])
    assert still["moved"] == pytest.approx(0.0, abs=1e-3) and still["reward_ctrl"] == 0.0
    assert still["start"] == pytest.approx(still["end"], abs=1e-3)
    # Random torques move the arm: effort is paid and the closest approach changes.
    rng = np.random.default_rng(0)
    moving = script.episode(env, 3, lambda t, o: rng.uniform(-2, 2, 7))
    assert moving["reward_ctrl"] < 0 and moving["closest"] != still["closest"]
    assert "within" in script.summary("x", [still, moving])
