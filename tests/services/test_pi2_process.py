"""The learner's PI² steps in a child process: the same numbers, errors and a dead child."""

import numpy as np
import pytest

from pigps.pi2 import pi2_step
from services.inprocess import train_local
from services.pi2_process import Pi2Process
from tests.conftest import small_config


def _step_args(seed: int = 0):
    rng = np.random.default_rng(seed)
    N, T, dU = 10, 20, 3
    C_old = np.broadcast_to(0.3 * np.eye(dU), (T, dU, dU)).copy()
    return (rng.normal(size=(N, T, dU)), rng.random((N, T)), 1.0, 1e-4, C_old, 2.0)


@pytest.fixture
def runner():
    process = Pi2Process()
    yield process
    process.close()


def _assert_same(ours, theirs):
    np.testing.assert_array_equal(ours.k, theirs.k)
    np.testing.assert_array_equal(ours.C, theirs.C)
    np.testing.assert_array_equal(ours.temperatures.weights, theirs.temperatures.weights)
    np.testing.assert_array_equal(ours.temperatures.eta, theirs.temperatures.eta)


def test_the_child_computes_pi2_step_bit_for_bit(runner):
    for seed in range(3):
        args = _step_args(seed)
        _assert_same(runner(*args, unbiased=False), pi2_step(*args, unbiased=False))
    assert runner._child is not None and runner._child.is_alive() and runner.fallbacks == 0


def test_a_bad_batch_raises_in_the_learner_as_in_process(runner):
    kbar, costs, *rest = _step_args()
    costs[2, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        pi2_step(kbar, costs, *rest)
    with pytest.raises(ValueError, match="finite"):
        runner(kbar, costs, *rest)
    _assert_same(runner(*_step_args()), pi2_step(*_step_args()))  # the child lives on


def test_a_dead_child_costs_one_step_in_process_and_is_started_again(runner):
    runner(*_step_args())
    first = runner._child
    first.kill()
    first.join(5)
    _assert_same(runner(*_step_args(1)), pi2_step(*_step_args(1)))  # ran here instead
    assert runner.fallbacks == 1 and runner._child is None
    _assert_same(runner(*_step_args(2)), pi2_step(*_step_args(2)))
    assert runner._child is not None and runner._child.pid != first.pid


def test_a_run_with_the_pi2_process_equals_one_without(tmp_path):
    plain, _ = train_local(small_config(), tmp_path / "plain")
    apart, _ = train_local(small_config("service.pi2_process=true"), tmp_path / "apart")
    assert apart.algo.done and apart._pi2_process is not None
    runner = apart._pi2_process
    assert runner.steps == 2 + 3 + 3  # every instance's step of the 3 iterations
    assert runner.fallbacks == 0 and runner._child is None  # closed at the run's end
    assert [r.mean_cost for r in apart.reports] == [r.mean_cost for r in plain.reports]
    ours, theirs = apart.algo.policy.to_arrays(), plain.algo.policy.to_arrays()
    for name in theirs:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)
