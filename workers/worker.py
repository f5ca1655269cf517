"""The rollout worker: pull a job, roll out N samples in lockstep, submit until acked.

Transport-free: it talks through a `pigps.interfaces.WorkerLink` (Zenoh in
`workers.transport`, or the in-process link of `services.inprocess`), which moves
encoded bytes.
"""

from __future__ import annotations

import logging
import queue
import random
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass

from pigps.interfaces import Simulator, WorkerLink
from pigps.policy import GlobalPolicy
from pigps.tasks.registry import read_options
from proto.arrays import WireArray, unpack_arrays
from proto.codec import DecodeError, encode
from proto.messages import (
    Ack,
    ErrorReply,
    ImageBatch,
    ImageJob,
    JobRelease,
    JobRequest,
    NoJob,
    PolicyRequest,
    PolicyUpdate,
    RolloutJob,
    RunInfo,
    TrajectoryBatch,
    VisionRequest,
    VisionWeights,
    WorkerHello,
)
from proto.signing import Verifier
from workers.jobs import execute_job
from workers.tasks import close_simulator, make_simulator
from workers.wire import request_from_job

log = logging.getLogger("pigps.worker")


class LinkError(RuntimeError):
    """No reply in time (learner busy, restarting or unreachable): retry later."""


@dataclass
class WorkerStats:
    jobs: int = 0
    samples: int = 0
    env_steps: int = 0
    rollout_s: float = 0.0
    duplicates: int = 0
    rejected: int = 0
    retries: int = 0
    refused: int = 0  # jobs that did not fit the task
    given_back: int = 0  # jobs returned to the learner unrun (refused, policy unavailable)
    images: int = 0  # labelled pre-training images rendered (image jobs)
    refused_policies: int = 0  # policy updates that did not load (the last good one kept)


# While the learner stays unreachable, a worker retries every retry_s but warns this often.
WARN_EVERY_S = 10.0
# An idle worker looks for a new policy push this often (a local read, no request).
PUSH_CHECK_S = 0.02


class Worker:
    def __init__(
        self,
        link: WorkerLink,
        run_id: str,
        worker_id: str,
        learner_key: str | Verifier,
        timeout: float = 30.0,
        retry_s: float = 0.2,
        pipeline: int = 1,
        expected_task: str | None = None,
        expected_options: Mapping | None = None,
    ):
        self.link = link
        self.run_id = run_id
        self.worker_id = worker_id
        # The learner's public key, from this worker's credentials: every reply and
        # policy publication must verify with it.
        self.verifier = learner_key if isinstance(learner_key, Verifier) else Verifier(learner_key)
        self.timeout = timeout
        self.retry_s = retry_s
        self.expected_task = expected_task
        self.expected_options = expected_options
        self.stats = WorkerStats()
        self.info: RunInfo | None = None
        self.policy: GlobalPolicy | None = None
        self.policy_version = -1
        self._refused_push: bytes | None = None
        self._jitter = random.Random()  # idle pauses only: nothing a result depends on
        self._camera = None  # the pre-training images' camera, made at the first image job
        self._outbox: queue.Queue[TrajectoryBatch | ImageBatch | None] = queue.Queue(pipeline)

    # -- plumbing -------------------------------------------------------------------
    def _call(self, endpoint: str, message, expect: tuple, stop: threading.Event):
        """Request until a decodable reply of an expected kind arrives (or stop is set)."""
        payload = encode(message)
        failures, first_failure, warned = 0, 0.0, 0.0
        while not stop.is_set():
            try:
                raw = self.link.request(endpoint, payload, self.timeout)
                reply = self.verifier.open(raw, (*expect, ErrorReply), self.run_id)
            except (LinkError, DecodeError) as exc:
                self.stats.retries += 1
                now = time.monotonic()
                if failures == 0:
                    first_failure = warned = now
                    log.warning(
                        "%s: %s request failed (%s); retrying every %.1f s",
                        self.worker_id,
                        endpoint,
                        exc,
                        self.retry_s,
                    )
                elif now - warned >= WARN_EVERY_S:  # a learner down for long: no log flood
                    warned = now
                    log.warning(
                        "%s: %s still failing after %d tries over %.0f s (%s)",
                        self.worker_id,
                        endpoint,
                        failures + 1,
                        now - first_failure,
                        exc,
                    )
                failures += 1
                stop.wait(self.retry_s)
                continue
            if failures:
                log.info(
                    "%s: %s answered after %d failed tries over %.1f s",
                    self.worker_id,
                    endpoint,
                    failures,
                    time.monotonic() - first_failure,
                )
            if isinstance(reply, ErrorReply):
                # A refusal is not transient for a hello (wrong run, wrong version).
                if endpoint == "hello":
                    raise RuntimeError(f"learner refused this worker: {reply.reason}")
                self.stats.rejected += 1
                log.error("%s: learner refused %s: %s", self.worker_id, endpoint, reply.reason)
                stop.wait(self.retry_s)
                return None if endpoint == "results" else reply
            return reply
        return None

    def _ensure_policy(self, version: int, stop: threading.Event) -> bool:
        if self.policy_version == version:
            return True
        pushed = self.link.latest_policy()  # the newest publication, if one arrived
        if pushed is not None:
            try:
                update = self.verifier.open(pushed, (PolicyUpdate,), self.run_id)
            except DecodeError as exc:
                update = None
                if pushed is not self._refused_push:  # count each publication once
                    self._refused_push = pushed
                    self.stats.refused_policies += 1
                    log.warning("%s: refused a policy publication: %s", self.worker_id, exc)
            if (
                update is not None
                and update.policy_version == version
                and self._load_policy(update)
            ):
                return True
        reply = self._call(
            "policy",
            PolicyRequest(run_id=self.run_id),
            (PolicyUpdate,),
            stop,
        )
        if not isinstance(reply, PolicyUpdate) or not self._load_policy(reply):
            return False
        return self.policy_version == version

    def _load_policy(self, update: PolicyUpdate) -> bool:
        """Load a policy update; one that does not load (misshapen, non-finite, not
        positive definite) is refused, and the last good policy kept."""
        assert self.policy is not None
        try:
            self.policy.load_arrays(unpack_arrays(update.arrays))
        except ValueError as exc:  # GlobalPolicy.load_arrays changes nothing then
            self.stats.refused_policies += 1
            log.warning(
                "%s: refused policy %d (%s); keeping policy %d",
                self.worker_id,
                update.policy_version,
                str(exc)[:200],
                self.policy_version,
            )
            return False
        self.policy_version = update.policy_version
        return True

    # -- the loop -------------------------------------------------------------------
    def _prebuild(self) -> tuple[str, dict, Simulator] | None:
        """The simulator of the task and options this worker's config names (a state
        task: a camera task needs the run's vision layers), built before the learner
        answers: a worker started beside its learner then starts its first job at once."""
        task, options = self.expected_task, self.expected_options
        if task is None or options is None or options.get("observation") == "vision":
            return None
        try:
            chosen = read_options(task, options).model_dump()
            return task, chosen, make_simulator(task, chosen)
        except ValueError:  # the learner's RunInfo decides; connect says what is wrong
            return None

    def connect(self, stop: threading.Event) -> RunInfo | None:
        prebuilt = self._prebuild()
        hello = WorkerHello(run_id=self.run_id)
        info = self._call("hello", hello, (RunInfo,), stop)
        if info is None:
            return None
        self.info = info
        if self.expected_task is not None and self.expected_task != info.task:
            log.warning(
                "%s: this worker's config names task %r, the learner's run %s is %r: "
                "serving %r (a worker takes the task from the learner)",
                self.worker_id,
                self.expected_task,
                self.run_id,
                info.task,
                info.task,
            )
        vision = self._vision_arrays(info, stop) if info.vision_digest else None
        if info.vision_digest and vision is None:
            return None
        if (
            prebuilt is not None
            and not info.vision_digest
            and prebuilt[:2]
            == (
                info.task,
                read_options(info.task, info.task_options).model_dump(),
            )
        ):
            self.sim = prebuilt[2]
        else:
            self.sim = make_simulator(info.task, info.task_options, vision)
        spec = self.sim.spec
        if (spec.T, spec.dX, spec.dU, spec.dO) != (info.T, info.dX, info.dU, info.dO):
            raise RuntimeError(
                f"task {info.task}: learner dims {(info.T, info.dX, info.dU, info.dO)} "
                f"!= this worker's {(spec.T, spec.dX, spec.dU, spec.dO)}"
            )
        self.policy = GlobalPolicy.for_task(spec, info.hidden, info.time_input)
        if info.vision_training == "end-to-end":
            eyes = getattr(self.sim, "eyes", None)
            if eyes is None:
                raise RuntimeError(
                    f"run {self.run_id} trains vision layers of a task without a camera"
                )
            from pigps.vision import FeatureNet

            self.policy.attach_vision(FeatureNet(), eyes.first_image)
        log.info("%s serving run %s (task %s)", self.worker_id, self.run_id, info.task)
        return info

    def _vision_arrays(self, info: RunInfo, stop: threading.Event) -> dict | None:
        """The run's frozen vision layers, fetched once and checked against the digest
        RunInfo names; None if stopped first. RuntimeError if they are not those."""
        from pigps.vision import FeatureNet

        request = VisionRequest(run_id=self.run_id, digest=info.vision_digest)
        reply = self._call("vision", request, (VisionWeights,), stop)
        if not isinstance(reply, VisionWeights):
            return None
        arrays = unpack_arrays(reply.arrays)
        net = FeatureNet()
        net.load_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("net/")})
        if net.digest() != info.vision_digest:
            raise RuntimeError("the vision layers received are not the run's (digest differs)")
        log.info("%s: vision layers %s loaded", self.worker_id, info.vision_digest[:12])
        return arrays

    def run(self, stop: threading.Event, max_jobs: int | None = None) -> WorkerStats:
        """Serve jobs until the learner says done, `stop` is set, or `max_jobs` ran."""
        if self.info is None and self.connect(stop) is None:
            return self.stats
        submitter = threading.Thread(
            target=self._submitter, args=(stop,), daemon=True, name=f"{self.worker_id}-submit"
        )
        submitter.start()
        try:
            self._pull(stop, max_jobs)
        finally:
            self._outbox.put(None)  # finish the pending submits first: nothing is dropped
            submitter.join()
            close_simulator(self.sim)  # GL contexts: closed by the thread that made them
            if self._camera is not None:
                self._camera.close()
        return self.stats

    def _pull(self, stop: threading.Event, max_jobs: int | None) -> None:
        started = 0
        while not stop.is_set() and (max_jobs is None or started < max_jobs):
            pushed = self.link.latest_policy()  # before asking: no push is missed
            reply = self._call(
                "jobs",
                JobRequest(run_id=self.run_id),
                (RolloutJob, ImageJob, NoJob),
                stop,
            )
            if reply is None:
                break
            if isinstance(reply, ErrorReply):
                continue
            if isinstance(reply, NoJob):
                if reply.reason == "done":
                    log.info("%s: training is done", self.worker_id)
                    break
                self._idle(reply.retry_after_s, pushed, stop)
                continue
            if isinstance(reply, ImageJob):
                self._serve_images(reply)
            else:
                self._serve(reply, stop)
            started += 1

    def _idle(self, seconds: float, pushed: bytes | None, stop: threading.Event) -> None:
        """Pause about `seconds` (0.5x to 1.5x, drawn, so that a fleet told alike does not
        ask in step) before asking for a job again, or less: until stopped or until a
        policy publication other than `pushed` arrives (a new iteration: new jobs)."""
        deadline = time.monotonic() + seconds * self._jitter.uniform(0.5, 1.5)
        while not stop.is_set() and self.link.latest_policy() == pushed:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            stop.wait(min(left, PUSH_CHECK_S))

    def _serve(self, job: RolloutJob, stop: threading.Event) -> None:
        if not self._ensure_policy(job.policy_version, stop):
            log.warning(
                "%s: policy %d unavailable; giving %s back",
                self.worker_id,
                job.policy_version,
                job.job_id,
            )
            self._give_back(job, f"policy {job.policy_version} unavailable", stop)
            return
        try:
            request = request_from_job(job, self.sim.spec)
        except ValueError as exc:
            log.error("%s: job %s refused: %s", self.worker_id, job.job_id, exc)
            self.stats.refused += 1
            self._give_back(job, f"refused: {exc}", stop)
            return
        start = time.perf_counter()
        batch = execute_job(self.sim, request, self.policy, job.frames)
        elapsed = time.perf_counter() - start
        steps = batch.n * self.sim.spec.T
        message = TrajectoryBatch(
            run_id=self.run_id,
            policy_version=job.policy_version,
            job_id=job.job_id,
            iteration=job.iteration,
            instance=job.instance,
            rollout_s=elapsed,
            env_steps=steps,
            **{k: WireArray.of(v) for k, v in batch.to_arrays().items()},
        )
        self._outbox.put(message)  # blocks while `pipeline` submits are still in flight

    def _serve_images(self, job: ImageJob) -> None:
        """Render one job's labelled pre-training images with this worker's camera."""
        from workers.camera import Camera
        from workers.pose_data import render_batch

        size = (job.height, job.width, job.samples)
        camera = self._camera
        if camera is None or (camera.height, camera.width, camera.samples) != size:
            if camera is not None:
                camera.close()
            self._camera = Camera(self.sim.model, job.height, job.width, samples=job.samples)
        start = time.perf_counter()
        images, labels = render_batch(self.sim, self._camera, job.image_kind, job.seed, job.count)
        message = ImageBatch(
            run_id=self.run_id,
            job_id=job.job_id,
            images=WireArray.of(images),
            labels=WireArray.of(labels),
            render_s=time.perf_counter() - start,
        )
        self._outbox.put(message)

    def _give_back(self, job: RolloutJob, reason: str, stop: threading.Event) -> None:
        """Return a job unrun, so that it is re-queued now rather than at its lease's end;
        then pause a retry interval, so that another worker may take it first."""
        message = JobRelease(
            run_id=self.run_id,
            job_id=job.job_id,
            iteration=job.iteration,
            reason=reason[:512],
        )
        ack = self._call("release", message, (Ack,), stop)
        if isinstance(ack, Ack) and ack.status == "accepted":
            self.stats.given_back += 1
        stop.wait(self.retry_s)

    def _submitter(self, stop: threading.Event) -> None:
        """Submit finished batches, each until acked, while the next rollout runs."""
        while True:
            message = self._outbox.get()
            if message is None:
                return
            ack = self._call("results", message, (Ack,), stop)
            if ack is not None:
                self._record(message, ack)

    def _record(self, message: TrajectoryBatch | ImageBatch, ack: Ack) -> None:
        self.stats.jobs += 1
        if isinstance(message, ImageBatch):
            self.stats.images += message.images.shape[0]
            self.stats.rollout_s += message.render_s
        else:
            self.stats.samples += message.costs.shape[0]
            self.stats.env_steps += message.env_steps
            self.stats.rollout_s += message.rollout_s
        if ack.status == "duplicate":
            self.stats.duplicates += 1
        elif ack.status == "rejected":
            self.stats.rejected += 1
            log.warning("%s: %s rejected: %s", self.worker_id, message.job_id, ack.reason)
