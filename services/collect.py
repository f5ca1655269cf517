"""Pre-training images collected by the workers: image jobs through the same leased,
acked, idempotent pipeline as rollouts (paper IV-D's data, rendered where the
simulators are). `ImageCollector` is the server side, in the shape of a `Learner` for
`services.transport.LearnerServer`; `collect_with_workers` runs it with N worker
processes on this machine.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from proto.codec import DecodeError, Limits, decode
from proto.keys import WORKER_ENDPOINTS
from proto.messages import (
    ENDPOINTS,
    MAX_LISTED_WORKERS,
    Ack,
    ErrorReply,
    ImageBatch,
    ImageJob,
    JobRelease,
    JobRequest,
    NoJob,
    RunInfo,
    Status,
    WorkerHello,
)
from proto.signing import Signer
from services.config import RunConfig, save_config
from services.jobs import JobBoard, Outcome, idle_wait_s, job_id
from services.logs import RejectionLog

log = logging.getLogger("pigps.collect")


def camera_samples(options: object) -> int:
    """The task options' camera multisamples a pixel (0 for a task without the option)."""
    return int(getattr(options, "camera_samples", 0))


class ImageCollector:
    """Hands out the image jobs `jobs` (services.pretrain.render_jobs), leased, and keeps
    each job's images once. `handle` never raises on what arrives."""

    def __init__(
        self,
        config: RunConfig,
        jobs: list[tuple],
        clock=time.monotonic,
        signer: Signer | None = None,
    ):
        from workers.tasks import make_simulator, state_only

        self.config = config
        self.clock = clock
        self.signer = signer or Signer.generate(config.run_id)
        self.options = state_only(config.task_options)  # the workers render, not observe
        spec = make_simulator(config.task, self.options).spec
        self._info = RunInfo(
            run_id=config.run_id,
            task=config.task,
            task_options=self.options.model_dump(),
            T=spec.T,
            dX=spec.dX,
            dU=spec.dU,
            dO=spec.dO,
            hidden=[],
        )
        self.jobs = {
            job_id(0, i): ImageJob(
                run_id=config.run_id,
                job_id=job_id(0, i),
                image_kind=kind,
                seed=seed,
                count=count,
                height=height,
                width=width,
                samples=camera_samples(self.options),
            )
            for i, (_task, _options, kind, seed, count, height, width) in enumerate(jobs)
        }
        self.board = JobBoard(0, range(len(jobs)), config.service.lease_s)
        self.results: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.rejected: Counter[str] = Counter()
        self.rejections = RejectionLog(log)
        self.live_workers: set[str] = set()
        self.done_event = threading.Event()
        self.on_policy: Callable[[bytes], None] | None = None  # nothing is published
        mb = int(config.service.max_message_mb * 2**20)
        self.limits = Limits(max_message_bytes=mb, max_array_bytes=mb)
        self._lock = threading.Lock()

    @property
    def public_key(self) -> str:
        return self.signer.public_hex

    def handle(self, endpoint: str, payload: bytes, sender: str | None = None) -> bytes:
        if endpoint in WORKER_ENDPOINTS and sender is None:
            return self._reject(endpoint, "no_sender")
        try:
            msg = decode(payload, ENDPOINTS[endpoint], self.config.run_id, self.limits)
        except DecodeError as exc:
            return self._reject(endpoint, exc.reason)
        except KeyError:
            return self._reject(endpoint, "unknown_endpoint")
        try:
            seal = self.signer.seal
            if isinstance(msg, WorkerHello):
                return seal(self._info)
            if isinstance(msg, JobRequest):
                assert sender is not None
                return seal(self._next_job(sender))
            if isinstance(msg, ImageBatch):
                assert sender is not None
                return seal(self._accept(msg, sender))
            if isinstance(msg, JobRelease):
                assert sender is not None
                with self._lock:
                    outcome = self.board.give_back(msg.job_id, sender)
                status = {Outcome.ACCEPTED: "accepted", Outcome.NOT_HOLDER: "rejected"}.get(
                    outcome, "duplicate"
                )
                return seal(Ack(run_id=self.config.run_id, job_id=msg.job_id, status=status))
            if endpoint == "status":
                return seal(self.status())
            return self._reject(endpoint, "not_collecting")  # policies, vision, rollouts
        except Exception as exc:  # a bug must not take the service down
            log.exception("handler %s failed", endpoint)
            return self._reject(endpoint, f"internal: {type(exc).__name__}")

    def _reject(self, endpoint: str, reason: str) -> bytes:
        self.rejected[reason.split(":")[0]] += 1
        self.rejections.note(f"{endpoint} request", *reason.partition(":")[::2])
        return self.signer.seal(ErrorReply(run_id=self.config.run_id, reason=reason[:512]))

    def _next_job(self, worker: str) -> ImageJob | NoJob:
        with self._lock:
            self.live_workers.add(worker)
            if self.board.complete:
                return NoJob(run_id=self.config.run_id, reason="done")
            self.board.expire(self.clock())
            jid = self.board.lease(worker, self.clock())
            if jid is None:
                retry = idle_wait_s(len(self.live_workers), self.config.service.idle_polls_per_s)
                return NoJob(run_id=self.config.run_id, reason="wait", retry_after_s=retry)
            return self.jobs[jid]

    def _accept(self, msg: ImageBatch, worker: str) -> Ack:
        def ack(status: str, reason: str = "") -> Ack:
            if status == "rejected":
                self.rejected[reason.split(":")[0]] += 1
            return Ack(run_id=self.config.run_id, job_id=msg.job_id, status=status, reason=reason)

        job = self.jobs.get(msg.job_id)
        if job is None:
            return ack("rejected", "unknown_job")
        try:
            images = msg.images.numpy((job.count, job.height, job.width, 3), "uint8")
            labels = msg.labels.numpy((job.count, 18), ("float32", "float64"))
        except ValueError as exc:
            return ack("rejected", f"bad_arrays: {exc}")
        with self._lock:
            outcome = self.board.complete_job(msg.job_id, worker)
            if outcome is Outcome.NOT_HOLDER:
                return ack("rejected", "not_holder")
            if outcome is Outcome.DUPLICATE:
                return ack("duplicate", "already counted")
            self.results[msg.job_id] = images, labels.astype(np.float32)
            if self.board.complete:
                self.done_event.set()
        return ack("accepted")

    def worker_joined(self, worker: str) -> None:
        with self._lock:
            self.live_workers.add(worker)

    def worker_left(self, worker: str) -> None:
        with self._lock:
            self.live_workers.discard(worker)
            lost = self.board.worker_lost(worker)
        if lost:
            log.info("worker %s left; re-queued %s", worker, lost)

    def status(self) -> Status:
        with self._lock:
            return Status(
                run_id=self.config.run_id,
                task=self.config.task,
                iteration=0,
                iterations=0,
                phase="images",
                done=self.board.complete,
                jobs_pending=self.board.pending,
                jobs_in_flight=self.board.in_flight,
                jobs_done=self.board.done,
                live_workers=sorted(self.live_workers)[:MAX_LISTED_WORKERS],
                workers_total=len(self.live_workers),
                rejected=dict(self.rejected),
            )

    def dataset(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Every job's images and labels, in job order (complete jobs only)."""
        order = [job_id(0, i) for i in range(len(self.jobs))]
        return [self.results[j][0] for j in order], [self.results[j][1] for j in order]


def collect_with_workers(
    config: RunConfig,
    jobs: list[tuple],
    workers: int,
    scratch: Path,
    on_batch: Callable[[int, int], None] | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Render `jobs` with `workers` `pigps worker` processes over Zenoh on loopback (the
    collector listening on a free port) -> images and labels per job, in job order."""
    from services.credentials import SIGNING_KEY, listening_side, load_signer, make_bundle
    from services.launcher import free_port, local_config
    from services.transport import LearnerServer

    config = local_config(config, free_port())
    config_path = save_config(config, scratch)
    bundle = scratch / "credentials"
    make_bundle(bundle, [f"images-{i}" for i in range(workers)])
    signer = load_signer(bundle / SIGNING_KEY, config.run_id)
    collector = ImageCollector(config, jobs, signer=signer)
    server = LearnerServer(collector, listening_side(config.learner_zenoh, bundle))
    cli = [sys.executable, "-m", "services.cli", "worker", "--config", str(config_path)]
    cli += ["--credentials", str(bundle)]
    log_file = (scratch / "workers.log").open("ab")
    procs = [
        subprocess.Popen(
            [*cli, "--id", f"images-{i}", "--log-level", "WARNING"],
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
        for i in range(workers)
    ]
    try:
        while not collector.done_event.wait(0.5):
            if on_batch is not None:
                on_batch(collector.board.done, len(jobs))
            if all(p.poll() is not None for p in procs):
                raise RuntimeError(f"every image worker exited early: see {scratch}/workers.log")
        if on_batch is not None:
            on_batch(len(jobs), len(jobs))
        time.sleep(config.service.linger_s)  # let the workers hear 'done'
    finally:
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        server.close()
        log_file.close()
    return collector.dataset()
