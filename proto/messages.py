"""Every message on the wire. Each carries protocol version, run id, kind and policy version.

No body names the worker that sends it: the worker's id is the last chunk of the key it
sends on (`proto.keys.WORKER_ENDPOINTS`), which access control ties to its credential.
Everything the learner sends is a `Signed` envelope (`proto.signing`).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from proto.arrays import WireArray
from proto.version import PROTOCOL_VERSION

Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
# A task plugin's name: `door`, or a family's `gym:Reacher-v5` (never part of a key).
TaskName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:/-]{1,128}$")]
JobId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_:-]{1,128}$")]
Text = Annotated[str, Field(max_length=512)]
Count = Annotated[int, Field(ge=0)]
MAX_LISTED_WORKERS = 4096
ArrayMap = Annotated[dict[Annotated[str, Field(max_length=128)], WireArray], Field(max_length=256)]


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    protocol_version: int = PROTOCOL_VERSION
    run_id: Name
    policy_version: Count = 0


class WorkerHello(Message):
    """A worker introduces itself; the reply is `RunInfo`."""

    kind: Literal["hello"] = "hello"
    host: Text = ""
    pid: Count = 0


class RunInfo(Message):
    """What a worker must know to serve a run: the task and its options."""

    kind: Literal["run_info"] = "run_info"
    task: TaskName
    # None: an option left unset (a gym task's horizon: the env's own).
    task_options: dict[Annotated[str, Field(max_length=64)], float | int | str | bool | None] = (
        Field(default_factory=dict, max_length=64)
    )
    T: Count
    dX: Count
    dU: Count
    dO: Count
    hidden: list[Count] = Field(max_length=16)
    time_input: bool = False  # the policy also sees the time step (pigps.policy)
    # A camera run's frozen vision layers, by the sha256 of their weights; "" without.
    vision_digest: Annotated[str, Field(pattern=r"^([0-9a-f]{64})?$")] = ""
    # end-to-end: the policy's arrays carry its own vision layers ("vision.*"), which the
    # worker's camera then sees through; those of vision_digest are its start.
    vision_training: Literal["frozen", "end-to-end"] = "frozen"


class PolicyRequest(Message):
    """Ask for the latest policy (a late joiner, or a worker that missed a publication)."""

    kind: Literal["policy_request"] = "policy_request"


class PolicyUpdate(Message):
    """One global-policy version: the network, normalisation and noise covariance."""

    kind: Literal["policy"] = "policy"
    iteration: Count
    arrays: ArrayMap


class VisionRequest(Message):
    """Ask for the frozen vision layers of `digest` (a camera run's RunInfo names it)."""

    kind: Literal["vision_request"] = "vision_request"
    digest: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class VisionWeights(Message):
    """The frozen vision layers and pose head (`services.pretrain`): sent once per
    worker, apart from the policy's versions; the worker checks `digest` itself."""

    kind: Literal["vision"] = "vision"
    digest: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    arrays: ArrayMap


class JobRequest(Message):
    kind: Literal["job_request"] = "job_request"


class RolloutJob(Message):
    """Roll out `n_samples` of one instance with the policy of `policy_version`.

    mode local: act with `controller` (K, k, C); mode global: the global policy with its
    covariance scaled by `noise_scale`, or, given a `controller` (a later PI² round), the
    global policy's mean plus the controller's action. The explicit noise comes from
    `seed`, filtered over time with a Gaussian of `noise_smoothing` steps (0: white).
    `round`: the PI² round of the iteration it belongs to (`algorithm.pi2_rounds`).
    The algorithm's form of a job is `pigps.mdgps.RolloutRequest` (`workers.wire`).
    """

    kind: Literal["job"] = "job"
    job_id: JobId
    iteration: Count
    instance: Count
    params: WireArray
    mode: Literal["local", "global"]
    n_samples: Annotated[int, Field(ge=1, le=10_000)]
    # A piece of a job of whole_samples (service.samples_per_job; 0: whole): its samples
    # first_sample .. first_sample + n_samples (`pigps.driver.execute`).
    first_sample: Annotated[int, Field(ge=0, le=10_000)] = 0
    whole_samples: Annotated[int, Field(ge=0, le=10_000)] = 0
    seed: Count
    noise_scale: Annotated[float, Field(ge=0)]
    noise_smoothing: Annotated[float, Field(ge=0, le=50)] = 0.0
    round: Annotated[int, Field(ge=0, le=1_000)] = 0
    controller: ArrayMap | None = None
    frames: bool = False  # the batch also carries every step's camera image (end-to-end)


class ImageJob(Message):
    """Render `count` labelled pre-training images of `image_kind` at height x width
    (`workers.pose_data.render_batch`: a function of these fields, so a job redone
    elsewhere gives the same images). The reply is an `ImageBatch` on `results`."""

    kind: Literal["image_job"] = "image_job"
    job_id: JobId
    image_kind: Literal["objects", "task"]
    seed: Count
    count: Annotated[int, Field(ge=1, le=1000)]
    height: Annotated[int, Field(ge=16, le=2048)]
    width: Annotated[int, Field(ge=16, le=2048)]
    samples: Annotated[int, Field(ge=0, le=16)] = 0  # the camera's multisamples a pixel


class ImageBatch(Message):
    """The images of one `ImageJob`: images [count, height, width, 3] uint8, labels
    [count, 18] (the object's and the hand's three points, world frame, metres)."""

    kind: Literal["images"] = "images"
    job_id: JobId
    images: WireArray
    labels: WireArray
    render_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0


class NoJob(Message):
    """Nothing to do now (`wait`: ask again after `retry_after_s`) or ever (`done`)."""

    kind: Literal["no_job"] = "no_job"
    reason: Literal["wait", "done"]
    retry_after_s: Annotated[float, Field(ge=0)] = 0.1


class TrajectoryBatch(Message):
    """The samples of one job. X: [N, T, dX], U: [N, T, dU], O: [N, T, dO], costs: [N, T];
    frames: [N, T, H, W, 3] uint8, the camera image of each step, where the job asked."""

    kind: Literal["batch"] = "batch"
    job_id: JobId
    iteration: Count
    instance: Count
    X: WireArray
    U: WireArray
    O: WireArray
    costs: WireArray
    success: WireArray
    rollout_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    env_steps: Count = 0
    frames: WireArray | None = None


class JobRelease(Message):
    """A worker gives a leased job back unrun (it cannot serve it now), so the job is
    re-queued at once instead of when its lease runs out. The reply is an `Ack`."""

    kind: Literal["job_release"] = "job_release"
    job_id: JobId
    iteration: Count
    reason: Text = ""


class Ack(Message):
    kind: Literal["ack"] = "ack"
    job_id: JobId
    status: Literal["accepted", "duplicate", "rejected"]
    reason: Text = ""


class StatusRequest(Message):
    kind: Literal["status_request"] = "status_request"


class Status(Message):
    kind: Literal["status"] = "status"
    task: TaskName
    iteration: Count
    iterations: Count
    phase: Text
    done: bool
    jobs_pending: Count
    jobs_in_flight: Count
    jobs_done: Count
    live_workers: list[Name] = Field(max_length=MAX_LISTED_WORKERS)  # the first, sorted
    workers_total: Count = 0  # all of them
    last_success_rate: float | None = None
    last_mean_cost: float | None = None
    samples_per_s: float = 0.0
    samples_total: Count = 0
    rejected: dict[Annotated[str, Field(max_length=64)], Count] = Field(
        default_factory=dict, max_length=64
    )
    warning: Text = ""  # e.g. the run diverges (services.learner.divergence)
    # Workers an audit proved wrong (services.audit): they get no more jobs.
    quarantined: list[Name] = Field(default_factory=list, max_length=MAX_LISTED_WORKERS)


class Signed(Message):
    """One encoded message of the learner's (`body`), with its Ed25519 signature by the
    run's signing key. Workers open every reply and publication with the learner's public
    key, which they get from their credentials, never from the wire."""

    kind: Literal["signed"] = "signed"
    body: bytes
    signature: Annotated[bytes, Field(min_length=64, max_length=64)]


class ErrorReply(Message):
    """The reply to a request that could not be decoded or served."""

    kind: Literal["error"] = "error"
    reason: Text


ALL_MESSAGES: tuple[type[Message], ...] = (
    WorkerHello,
    RunInfo,
    PolicyRequest,
    PolicyUpdate,
    VisionRequest,
    VisionWeights,
    JobRequest,
    RolloutJob,
    ImageJob,
    NoJob,
    TrajectoryBatch,
    ImageBatch,
    JobRelease,
    Ack,
    StatusRequest,
    Status,
    Signed,
    ErrorReply,
)
# What each of the learner's queryables accepts (the key names of proto.keys.Keys).
ENDPOINTS: dict[str, tuple[type[Message], ...]] = {
    "hello": (WorkerHello,),
    "policy": (PolicyRequest,),
    "jobs": (JobRequest,),
    "results": (TrajectoryBatch, ImageBatch),
    "release": (JobRelease,),
    "status": (StatusRequest,),
    "vision": (VisionRequest,),
}
KINDS: dict[str, type[Message]] = {m.model_fields["kind"].default: m for m in ALL_MESSAGES}


def batch_arrays(msg: TrajectoryBatch, n: int, T: int, dX: int, dU: int, dO: int) -> dict:
    """The batch's arrays after checking every shape, dtype and value."""
    floats = ("float64", "float32")
    wide = {"dtype": "float64", "copy": False}  # `numpy` returned a fresh copy already
    return {
        "X": msg.X.numpy((n, T, dX), floats).astype(**wide),
        "U": msg.U.numpy((n, T, dU), floats).astype(**wide),
        "O": msg.O.numpy((n, T, dO), floats).astype(**wide),
        "costs": msg.costs.numpy((n, T), floats).astype(**wide),
        "success": msg.success.numpy((n,), "bool"),
    }
