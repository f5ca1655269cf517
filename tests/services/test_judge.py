"""The batch judge alone: a real point-mass rollout of a leased job, then lies about it."""

import numpy as np
import pytest

from proto.arrays import WireArray
from services.judge import PLAUSIBLE, BatchJudge, implausible
from tests.services.test_learner import learner, lease, rollout  # noqa: F401 (fixture)
from workers.tasks import physics_of


@pytest.fixture
def judged(learner):  # noqa: F811
    judge = BatchJudge(learner.spec, None, physics_of("pointmass", {}), lambda v: None)
    job = lease(learner)
    return judge, job, rollout(learner, job)


def test_a_true_batch_passes_with_its_arrays(judged):
    judge, job, batch = judged
    arrays, why = judge.judge(batch, job)
    assert why == "" and arrays is not None
    assert arrays["X"].shape == (job.n_samples, judge.spec.T, judge.spec.dX)


def test_a_batch_of_the_wrong_shape_is_bad_on_the_wire(judged):
    judge, job, batch = judged
    X = batch.X.numpy()[:, :-1]  # one time step short
    arrays, why = judge.judge(batch.model_copy(update={"X": WireArray.of(X)}), job)
    assert arrays is None and why.startswith("bad_arrays")


def test_images_the_job_did_not_ask_for_are_refused(judged):
    judge, job, batch = judged
    frames = WireArray.of(np.zeros((job.n_samples, judge.spec.T, 64, 80, 3), np.uint8))
    arrays, why = judge.judge(batch.model_copy(update={"frames": frames}), job)
    assert arrays is None and why == "bad_arrays: images the job did not ask for"


def test_absurd_magnitudes_are_implausible_before_the_physics_is_asked(judged):
    judge, job, batch = judged
    asked = []
    judge.physics = type("Physics", (), {"implausible": lambda *a: asked.append(a) or []})()
    U = batch.U.numpy().copy()
    U[0, 0, 0] = 10 * PLAUSIBLE["U"]
    arrays, why = judge.judge(batch.model_copy(update={"U": WireArray.of(U)}), job)
    assert (arrays, why, asked) == (None, "implausible_values: ['U']", [])


def test_a_forged_cost_breaks_the_physics_and_keeps_its_arrays(judged):
    # Well-formed and within every bound, but not what the actions give: the arrays come
    # back so that the learner can tell one liar from a check that refuses the truth.
    judge, job, batch = judged
    costs = WireArray.of(batch.costs.numpy() * 0.5)
    arrays, why = judge.judge(batch.model_copy(update={"costs": costs}), job)
    assert arrays is not None and why.startswith("impossible: ")


def test_implausible_names_every_array_out_of_bounds():
    arrays = {k: np.zeros(3) for k in PLAUSIBLE}
    arrays["O"][1], arrays["costs"][2] = -2 * PLAUSIBLE["O"], np.inf
    assert implausible(arrays) == ["O", "costs"]
