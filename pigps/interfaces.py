"""The seams of pigps: every contract between two parts, in one place.

Each is a small typed Protocol; the docstring is the contract. Implementations satisfy
them structurally (no base class to inherit), so a test double is any object of the
right shape. Who implements (->) and who calls (<-) each:

- `Actor` -> `pigps.actors` (controller, global policy, residual); <- a `Simulator`.
- `Simulator` -> `pigps.tasks.pointmass.PointMass`, `workers.arm_env.ArmTask` (door,
  bottle); <- `pigps.driver`, `workers.worker.Worker`.
- `WorkerLink` -> `workers.transport.ZenohLink`, `services.inprocess.LocalLink`;
  <- `workers.worker.Worker`.
- `RequestHandler` -> `services.learner.Learner`; <- `services.transport.LearnerServer`,
  `services.inprocess.LocalLink`.
- `ArrayValue` -> `pigps.samples.SampleBatch`, `pigps.lingauss.LinearGaussianController`;
  `ArrayState` -> `pigps.policy.GlobalPolicy`; <- checkpoints and the wire.

pigps/ stays a function of arrays: nothing here names Zenoh, msgpack or MuJoCo; bytes
are the only thing the transport seams move.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, Self, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from pigps.samples import SampleBatch
    from pigps.tasks.spec import TaskSpec


class Actor(Protocol):
    """The policy a rollout samples, one control step for all N samples in lockstep."""

    def __call__(self, t: int, X_t: np.ndarray, O_t: np.ndarray, noise_t: np.ndarray) -> np.ndarray:
        """t: the time step; X_t: [N, dX] states; O_t: [N, dO] observations; noise_t:
        [N, dU] standard normal noise (the rollout's explicit noise at t) -> U_t: [N, dU].

        Deterministic given its arguments: the same noise gives the same actions, which
        is what makes a job's rollouts a function of its seed.
        """
        ...


class Simulator(Protocol):
    """One task's simulation: rolls out N samples of one instance in lockstep."""

    spec: TaskSpec

    def rollout(self, params: np.ndarray, actor: Actor, noise: np.ndarray) -> SampleBatch:
        """params: [dP] the instance (a pose); noise: [N, T, dU] -> N samples of T steps.

        Every sample starts from the instance's initial state; the actions the batch
        records are those applied (after any clipping); costs and success are the task's.
        The same params, actor and noise give the same batch.
        """
        ...

    def implausible(
        self,
        params: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        costs: np.ndarray,
        success,
        O: np.ndarray | None = None,
    ) -> list[str]:
        """Why a batch claimed for instance `params` cannot be a rollout of this task (the
        learner's check of what a worker sends); empty if it may be."""
        ...


class WorkerLink(Protocol):
    """How a worker reaches its learner: encoded requests out, encoded replies back."""

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        """Send `payload` to the learner's `endpoint` (a key name of `proto.keys.Keys`:
        hello, policy, jobs, results, release, status) -> the reply's bytes. The link
        is one worker's: its requests carry that worker's id in their key, not the body.

        Raises `workers.worker.LinkError` when no reply came within `timeout` seconds
        (the learner is busy, restarting or unreachable): the caller retries.
        """
        ...

    def latest_policy(self) -> bytes | None:
        """The newest policy publication pushed to this worker, if any arrived; a worker
        that needs another version asks the `policy` endpoint."""
        ...


class RequestHandler(Protocol):
    """The learner as the transport sees it: one request in, one reply out."""

    def handle(self, endpoint: str, payload: bytes, sender: str | None = None) -> bytes:
        """Decode `payload` as one of the messages `proto.messages.ENDPOINTS[endpoint]`
        accepts, serve it and return the reply, encoded and signed (`proto.signing`).
        `sender`: the worker id that the request's key names (the transport's, never
        the body's), for the endpoints of `proto.keys.WORKER_ENDPOINTS`; else None.

        Never raises on what arrives: undecodable, stale, or unserviceable input is
        answered with an encoded `ErrorReply` (or a rejecting `Ack`) and counted, and a
        failure inside the handler is logged and answered the same way. Safe to call
        from several threads at once.
        """
        ...


@runtime_checkable
class ArrayValue(Protocol):
    """A value that is its arrays: saved to checkpoints and sent on the wire as them."""

    def to_arrays(self) -> dict[str, np.ndarray]:
        """-> {name: array}, numeric or bool dtypes only (safetensors and the wire's
        `WireArray` carry nothing else); the arrays may be the object's own, not copies."""
        ...

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Self:
        """The inverse of `to_arrays`: an equal value. ValueError if names, shapes or
        values (non-finite, not positive definite) do not make one."""
        ...


@runtime_checkable
class ArrayState(Protocol):
    """An object whose structure is fixed when it is built and whose state is arrays."""

    def to_arrays(self) -> dict[str, np.ndarray]:
        """-> {name: array} of the whole state (as `ArrayValue.to_arrays`)."""
        ...

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace the state with `arrays` from `to_arrays` of an object built alike;
        ValueError (and the state unchanged) if a name or shape does not fit."""
        ...
