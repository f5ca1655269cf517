"""RolloutRequest <-> RolloutJob: every field of the algorithm's request survives the wire."""

import dataclasses

import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.mdgps import RolloutRequest
from pigps.tasks.pointmass import PointMass
from proto.codec import decode, encode
from proto.messages import RolloutJob
from workers.wire import job_from_request, request_from_job


def test_every_field_of_a_request_round_trips_through_the_encoded_job():
    spec = PointMass().spec
    rng = np.random.default_rng(0)
    controller = LinearGaussianController(
        K=np.zeros((spec.T, spec.dU, spec.dX)),
        k=rng.normal(size=(spec.T, spec.dU)),
        C=np.tile(0.5 * np.eye(spec.dU), (spec.T, 1, 1)),
    )
    request = RolloutRequest(
        iteration=3,
        instance=2,
        params=rng.normal(size=2),
        mode="global",
        n_samples=7,
        seed=12345,
        noise_scale=0.7,
        policy_version=4,
        controller=controller,
        noise_smoothing=1.5,
        round=2,
        first_sample=3,
        whole_samples=10,
    )
    job = decode(encode(job_from_request(request, "run1", "it3:r2:inst2")), (RolloutJob,), "run1")
    assert job.job_id == "it3:r2:inst2"
    again = request_from_job(job, spec)
    for field in dataclasses.fields(RolloutRequest):
        a, b = getattr(request, field.name), getattr(again, field.name)
        if field.name == "params":
            np.testing.assert_array_equal(a, b)
        elif field.name == "controller":
            for name, array in a.to_arrays().items():
                np.testing.assert_array_equal(b.to_arrays()[name], array)
        else:
            assert a == b, field.name
