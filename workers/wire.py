"""The algorithm's `RolloutRequest` as the wire's `RolloutJob`, and back: one concept,
two representations, converted here and nowhere else (the learner builds jobs with
`job_from_request`, the worker reads them with `request_from_job`)."""

from __future__ import annotations

import numpy as np

from pigps.lingauss import LinearGaussianController
from pigps.mdgps import RolloutRequest
from pigps.tasks.spec import TaskSpec
from proto.arrays import WireArray, pack_arrays, unpack_arrays
from proto.messages import RolloutJob


def job_from_request(request: RolloutRequest, run_id: str, job_id: str) -> RolloutJob:
    """The wire's form of `request` for run `run_id`, under the id `job_id`."""
    controller = request.controller
    return RolloutJob(
        run_id=run_id,
        policy_version=request.policy_version,
        job_id=job_id,
        iteration=request.iteration,
        instance=request.instance,
        round=request.round,
        params=WireArray.of(request.params),
        mode=request.mode,
        n_samples=request.n_samples,
        first_sample=request.first_sample,
        whole_samples=request.whole_samples,
        seed=request.seed,
        noise_scale=request.noise_scale,
        noise_smoothing=request.noise_smoothing,
        controller=pack_arrays(controller.to_arrays()) if controller is not None else None,
    )


def request_from_job(job: RolloutJob, spec: TaskSpec) -> RolloutRequest:
    """The algorithm's view of a job received over the wire; ValueError if it does not
    fit the task `spec` (the pose's length, the controller's T, dU and dX) or a local
    job has no controller. The controller checks its own finiteness and covariances."""
    params = job.params.numpy(shape=(len(spec.instances.names),), dtype=("float64", "float32"))
    controller = None
    if job.controller:
        controller = LinearGaussianController.from_arrays(unpack_arrays(job.controller))
        if controller.K.shape != (spec.T, spec.dU, spec.dX):
            raise ValueError(
                f"controller gains {controller.K.shape}, the task's are "
                f"{(spec.T, spec.dU, spec.dX)} (T, dU, dX)"
            )
    elif job.mode == "local":
        raise ValueError("a local job needs a controller")
    whole = job.whole_samples or job.n_samples
    if job.first_sample + job.n_samples > whole:
        raise ValueError(
            f"samples {job.first_sample}..{job.first_sample + job.n_samples} of a job of {whole}"
        )
    return RolloutRequest(
        iteration=job.iteration,
        instance=job.instance,
        round=job.round,
        params=params.astype(np.float64),
        mode=job.mode,
        n_samples=job.n_samples,
        first_sample=job.first_sample,
        whole_samples=job.whole_samples,
        seed=job.seed,
        noise_scale=job.noise_scale,
        noise_smoothing=job.noise_smoothing,
        policy_version=job.policy_version,
        controller=controller,
    )
