"""The single-instance report's per-seed milestones."""

import numpy as np

from lab.experiments.single import first_at, held_from


def test_the_first_full_iteration_and_the_iteration_from_which_success_holds():
    success = np.array([0.1, 0.9, 1.0, 0.8, 0.95, 1.0])
    assert first_at(success, 1.0) == 3
    assert held_from(success, 0.9) == 5  # the dip at iteration 4 restarts the count
    assert first_at(np.array([0.2, 0.5]), 1.0) is None
    assert held_from(np.array([0.9, 0.5]), 0.9) is None
