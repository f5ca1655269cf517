"""The learner: owns MDGPS, leases jobs, acks batches, trains, checkpoints, publishes.

Transport-free. A transport hands it (endpoint, request bytes) and sends back the
reply bytes; handlers only touch the job board and pre-encoded messages under a short
lock, so they answer at once even while the compute thread trains the global policy.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pigps.mdgps import MDGPS, RESUME_ONLY, IterationReport, RolloutRequest
from pigps.policy import FitInterrupted, one_torch_thread, torch_threads
from pigps.samples import SampleBatch
from proto.arrays import pack_arrays
from proto.codec import DecodeError, Limits, decode
from proto.keys import WORKER_ENDPOINTS
from proto.messages import (
    ENDPOINTS,
    MAX_LISTED_WORKERS,
    Ack,
    ErrorReply,
    ImageBatch,
    JobRelease,
    JobRequest,
    NoJob,
    PolicyRequest,
    PolicyUpdate,
    RolloutJob,
    RunInfo,
    Status,
    TrajectoryBatch,
    VisionRequest,
    VisionWeights,
    WorkerHello,
)
from proto.signing import Signer
from services.audit import Audit, Audits, audit_id, audited_id, choose, same_batch
from services.checkpoint import (
    DEMOS,
    append_instances,
    append_metrics,
    instance_rows,
    load_demos,
    load_latest,
    load_vision_weights,
    save_checkpoint,
    truncate_logs,
)
from services.config import RunConfig, save_config
from services.credentials import run_signer
from services.jobs import JobBoard, Outcome, idle_wait_s, job_id, round_split, split_request
from services.judge import BatchJudge, camera_size
from services.logs import RejectionLog
from services.pi2_process import Pi2Process
from services.provenance import record_environment
from services.ratelimit import RateLimiter
from services.tensorboard import TensorBoardScalars
from workers.jobs import execute_job
from workers.tasks import close_simulator, make_simulator, physics_of
from workers.wire import job_from_request, request_from_job

log = logging.getLogger("pigps.learner")


def divergence(reports: list[IterationReport], factor: float, iterations: int) -> str | None:
    """Why the run diverges, or None: the last `iterations` reports after the
    initialisation all cost over `factor` x its mean cost (the mean over its iterations;
    the first iteration's where there are none)."""
    init = [r.mean_cost for r in reports if r.phase == "init"]
    if not reports:
        return None
    baseline = float(np.mean(init or [reports[0].mean_cost]))
    recent = reports[len(init) if init else 1 :][-iterations:]
    if len(recent) < iterations or not all(r.mean_cost > factor * abs(baseline) for r in recent):
        return None
    costs = ", ".join(f"{r.mean_cost:.3g}" for r in recent)
    return (
        f"diverging: mean cost {costs} in iterations {recent[0].iteration}-"
        f"{recent[-1].iteration}, over {factor:g}x the initialisation's {baseline:.3g}"
    )


def _describe_split(per_job: list[int | None]) -> str:
    """A round's split for the log: "all an instance's", "at most 5", or "all an
    instance's, the last 1 instances' at most 5"."""
    split = [most for most in per_job if most is not None]
    if not split:
        return "all an instance's"
    if len(split) == len(per_job):
        return f"at most {max(split)}"
    return f"all an instance's, the last {len(split)} instances' at most {max(split)}"


@dataclass
class _Arrival:
    instance: int
    jid: str
    batch: SampleBatch
    env_steps: int
    rollout_s: float
    worker: str = ""


@dataclass
class _Dispute:
    """An audit whose batch differs from the held one: the compute loop settles it."""

    audit: Audit
    auditor: str | None  # None: no other worker could run it; the learner alone decides
    arrays: dict[str, np.ndarray] | None


@dataclass
class _Timing:
    """Where an iteration's wall-clock time went (seconds)."""

    started: float
    pi2_s: float = 0.0
    rollout_s: float = 0.0  # summed over workers, as they report it
    stale_batches: int = 0  # batches that sampled the policy before the last fit
    audits_run: int = 0  # the counts of `Audits` when the iteration opened
    audits_refereed: int = 0


class Learner:
    def __init__(
        self,
        config: RunConfig,
        run_dir: Path,
        clock: Callable[[], float] = time.monotonic,
        signer: Signer | None = None,
    ):
        """`signer`: the run's signing key (`services.credentials`); by default the run
        directory's own, made on the first start."""
        self.config = config
        self.run_dir = run_dir
        self.clock = clock
        task = config.task_definition()
        instances, controllers = task.fixed_instances, task.initial_controllers
        if controllers is None:
            demos = load_demos(run_dir)
            if demos is None:
                raise ValueError(
                    f"task {config.task} starts from demonstrations: record them first with "
                    f"`pigps demos {config.task} --run-dir {run_dir}`"
                )
            instances, controllers = demos
            if not np.allclose(instances, task.fixed_instances):
                raise ValueError(
                    f"{run_dir / DEMOS} was recorded for other poses than this config's"
                )
        self.spec = task.spec
        # What workers claim, judged against what the task's physics allows (`_accept`).
        self.judge = BatchJudge(
            self.spec,
            camera_size(config.task_options),
            physics_of(config.task, config.task_options),
            lambda version: self.algo.policy_of(version).vision,
        )
        self.signer = signer or run_signer(run_dir, config.run_id)
        self.vision_digest, self._vision_bytes = self._load_vision(config, run_dir)
        self._start = (instances, controllers)  # what a redone first iteration starts from
        self._pi2_process = (
            Pi2Process(config.service.blas_threads) if config.service.pi2_process else None
        )
        self.algo = self._new_algo()
        self.failed_fits = 0  # fits that raised in a row (`_redo_iteration`)
        self.limits = Limits(
            max_message_bytes=int(config.service.max_message_mb * 1024 * 1024),
            max_array_bytes=int(config.service.max_message_mb * 1024 * 1024),
        )
        self._lock = threading.Lock()
        self._inbox: queue.Queue[_Arrival] = queue.Queue()
        self.rejected: Counter[str] = Counter()
        self.rejections = RejectionLog(log)
        service = config.service
        self._rate = RateLimiter(service.requests_per_s, 2 * service.requests_per_s, clock)
        # Workers holding a liveliness token, and when each worker last asked: status
        # lists those with a token or a request within a lease (`live_workers`).
        self._tokens: set[str] = set()
        self._seen: dict[str, float] = {}
        self.audits = Audits(service.lease_s)
        self.quarantined: set[str] = set()  # workers whose batches an audit proved wrong
        # Per job, the batches the physics check refused: job id -> [(worker, arrays)].
        self._refused: dict[str, list[tuple[str, dict[str, np.ndarray]]]] = {}
        self._referee = None  # the learner's own simulator, made at the first dispute
        self.reports: list[IterationReport] = []
        self._scalars = TensorBoardScalars(run_dir) if config.service.tensorboard else None
        self.samples_total = 0
        self.requeued_total = 0
        self.given_back = 0  # jobs workers returned unrun (JobRelease), re-queued at once
        self.duplicates = 0  # late or repeated submissions, acked but not counted
        self.first_lease_at: float | None = None
        self.last_accept_at: float | None = None
        self.done_event = threading.Event()
        self.paused = False  # while True, job requests are answered 'wait'
        self.on_policy: Callable[[bytes], None] | None = None
        self._wait_replies: dict[float, bytes] = {}  # NoJob(wait) by pause, signed once
        self._done_reply = self.signer.seal(NoJob(run_id=config.run_id, reason="done"))
        self.warning = ""  # why the run diverges, once it does (shown by status)
        self.diverged = False  # stopped for diverging (service.stop_on_divergence)
        self._started = clock()
        self._resume()
        save_config(config, run_dir)
        record_environment(run_dir)
        self._training = False
        # algorithm.stale_sampling: the next iteration's board is open during the fit
        # (leases go on), and the ids of its jobs that sample the policy before the fit.
        self._ahead_open = False
        self._stale_jobs: set[str] = set()
        self._stop = threading.Event()  # set by run(); step() alone never stops a fit
        self._round_rows: list[dict] = []  # instances.csv rows of this iteration's done rounds
        self._split_as: list[int | None] | None = None  # the last round's split (logged)
        self._plan: list[RolloutRequest] | None = None  # the round's requests, unsplit
        self._open_iteration()

    # -- lifecycle -------------------------------------------------------------------
    @property
    def public_key(self) -> str:
        """The run's public key (hex): what workers verify every reply with."""
        return self.signer.public_hex

    def _load_vision(self, config: RunConfig, run_dir: Path) -> tuple[str, bytes]:
        """A camera run's frozen vision layers (`pigps pretrain`): their digest and the
        encoded message that sends them; ("", b"") for a state-based run."""
        if getattr(config.task_options, "observation", "state") != "vision":
            return "", b""
        loaded = load_vision_weights(run_dir)
        if loaded is None:
            raise ValueError(
                f"task {config.task} observes through the camera: pre-train its vision layers "
                f"first with `pigps pretrain {config.task} --run-dir {run_dir}`"
            )
        arrays, digest = loaded
        message = VisionWeights(run_id=config.run_id, digest=digest, arrays=pack_arrays(arrays))
        return digest, self.signer.seal(message)

    def _new_algo(self) -> MDGPS:
        """The algorithm at the run's start: the first iteration's, and a redone one's
        before its checkpoint is loaded."""
        config = self.config
        algo = MDGPS(config.algorithm, self.spec, *self._start)
        if config.end_to_end():  # the pre-trained layers, from now on the policy's own
            from workers.eyes import load_vision

            net, _ = load_vision(load_vision_weights(self.run_dir)[0])
            algo.policy.attach_vision(net, bool(config.task_options.first_image))
        if self._pi2_process is not None:
            algo.pi2_runner = self._pi2_process
        return algo

    def _resume(self) -> None:
        arrays = load_latest(self.run_dir)
        if arrays is None:
            return
        self.algo.load_state_arrays(arrays)
        # Rows written after the checkpoint belong to an iteration that will be redone.
        self.reports = truncate_logs(self.run_dir, self.algo.iteration)
        log.info("resumed run %s at iteration %d", self.config.run_id, self.algo.iteration)

    def _open_iteration(self) -> None:
        """Encode this iteration's policy once; open its first round."""
        audits = self.audits
        self._timing = _Timing(self.clock(), audits_run=audits.run, audits_refereed=audits.refereed)
        policy_msg = PolicyUpdate(
            run_id=self.config.run_id,
            policy_version=self.algo.policy_version,
            iteration=self.algo.iteration,
            arrays=pack_arrays(self.algo.policy.to_arrays()),
        )
        policy_bytes = self.signer.seal(policy_msg)
        with self._lock:
            self._policy_bytes = policy_bytes
            ahead, self._ahead_open = self._ahead_open, False
            if not ahead:
                self._jobs: dict[str, RolloutJob] = {}
                self._earlier_rounds: set[str] = set()  # job ids whose round is done
                self._refused = {}
        if not ahead:
            self._open_round()
        self._refresh_stale_jobs()
        if self.on_policy is not None:
            self.on_policy(policy_bytes)

    def _open_round(self, plan: list[RolloutRequest] | None = None) -> None:
        """Encode this round's jobs (or `plan`'s: the next iteration's, planned ahead)
        once; reset the job board."""
        with self._lock:
            self._earlier_rounds.update(self._jobs)
            if plan is None and self.algo.done:
                self.board = None
                self._jobs = {}
                return
            if plan is None:
                plan = self.algo.plan()
            self._lay_out(plan)

    def _lay_out(self, plan: list[RolloutRequest]) -> None:
        """The round's jobs for the workers live now: split, encoded, on a fresh board.
        Called with the lock held."""
        self._plan = plan
        self._plan_samples = max(r.n_samples for r in plan)
        self._split_tried: list[int | None] | None = None  # `_resplit`'s last attempt
        self._split_for = len(self._live())  # the live workers `_resplit` last saw
        per_job = self._round_split()
        if per_job != self._split_as:  # said when it changes, not every round
            self._split_as = per_job
            log.info(
                "jobs of %s samples from iteration %d on (service.samples_per_job=%s, "
                "%d workers live)",
                _describe_split(per_job),
                plan[0].iteration,
                self.config.service.samples_per_job,
                len(self._live()),
            )
        pieces = [
            piece for r, most in zip(plan, per_job, strict=True) for piece in split_request(r, most)
        ]
        self._jobs = {self._job_id(r): self._job(r) for r in pieces}
        self.board = JobBoard(
            plan[0].iteration,
            {jid: job.instance for jid, job in self._jobs.items()},
            self.config.service.lease_s,
            plan[0].round,
        )
        self._job_bytes = {jid: self.signer.seal(job) for jid, job in self._jobs.items()}
        seed = (self.config.algorithm.seed, plan[0].iteration, plan[0].round)
        self._to_audit = choose(self._jobs, self.config.service.audit_fraction, seed)
        self._sources: dict[str, str] = {}  # accepted job id -> the worker that ran it
        self._pieces = Counter(job.instance for job in self._jobs.values())  # jobs each
        self._arrived: dict[int, dict[str, _Arrival]] = {}  # instance -> job id -> piece
        self._stepped: dict[int, int] = {}  # PI²-stepped instance -> its samples
        self.audits.clear()

    def _resplit(self) -> None:
        """Lay out again, for the workers live now, each of the round's instances whose
        split they change and whose jobs none has leased yet: a round opens before the
        workers ask (the first iteration's before any has joined, and the first to join
        takes a job before the second has). Called with the lock held."""
        live = len(self._live())
        if live == self._split_for:  # asked on every job request: O(1) unless it changed
            return
        self._split_for = live
        wanted = self._round_split()
        if wanted in (self._split_as, self._split_tried):
            return
        self._split_tried = wanted
        board, split = self.board, list(self._split_as)
        jobs_of: dict[int, list[str]] = {}
        for jid, job in self._jobs.items():
            jobs_of.setdefault(job.instance, []).append(jid)
        for k, request in enumerate(self._plan):
            old = jobs_of[request.instance]
            if wanted[k] == split[k] or not all(board.never_leased(jid) for jid in old):
                continue
            new = {self._job_id(r): self._job(r) for r in split_request(request, wanted[k])}
            board.replace(old, {jid: job.instance for jid, job in new.items()})
            for jid in old:
                del self._jobs[jid], self._job_bytes[jid]
            self._jobs.update(new)
            self._job_bytes.update({jid: self.signer.seal(job) for jid, job in new.items()})
            split[k] = wanted[k]
        if split != self._split_as:
            self._split_as = split
            log.info(
                "iteration %d laid out again for %d workers: jobs of %s samples",
                request.iteration,
                len(self._live()),
                _describe_split(split),
            )
            seed = (self.config.algorithm.seed, request.iteration, request.round)
            self._to_audit = choose(self._jobs, self.config.service.audit_fraction, seed)
            self._pieces = Counter(job.instance for job in self._jobs.values())

    def _open_ahead(self) -> None:
        """With stale_sampling, before a fit: open the next iteration's board, whose jobs
        sample the policy before the fit, so that workers run them during it."""
        plan = self.algo.plan_ahead()
        if plan is None:
            return
        self._open_round(plan)
        with self._lock:
            self._ahead_open = True
            self._stale_jobs = set(self._jobs)

    def _refresh_stale_jobs(self) -> None:
        """Once the fit is done, a stale job that is queued (never leased, or given back
        by a worker that does not hold the old policy) samples the new policy instead."""
        if not self._stale_jobs or self._ahead_open:
            return
        with self._lock:
            board = self.board
            for jid in sorted(self._stale_jobs):
                instance = board.instance_of(jid) if board is not None else None
                if instance is None:  # the iteration is over
                    self._stale_jobs.discard(jid)
                elif board.queued(jid):
                    job = self._job(self.algo.refresh(instance))
                    self._jobs[jid], self._job_bytes[jid] = job, self.signer.seal(job)
                    self._stale_jobs.discard(jid)
                elif board.is_done(jid):
                    self._stale_jobs.discard(jid)

    def _round_split(self) -> list[int | None]:
        """How many samples a job of each of this round's instances (`_plan`) has at
        most (`services.jobs.round_split`, with the workers live now). Called with the
        lock held."""
        setting, may_split = self.config.service.samples_per_job, self.config.may_split_jobs()
        live, n = len(self._live()), self._plan_samples
        return round_split(setting, live, len(self._plan), n, may_split)

    def _job_id(self, r: RolloutRequest) -> str:
        """A piece of an instance's samples (`split_request`) is named by its first."""
        return job_id(r.iteration, r.instance, r.round, r.first_sample if r.whole_samples else None)

    def _job(self, r: RolloutRequest) -> RolloutJob:
        job = job_from_request(r, self.config.run_id, self._job_id(r))
        # End-to-end, the fit needs every step's image: what a rollout job brings back.
        return job.model_copy(update={"frames": True}) if self.config.end_to_end() else job

    # -- request handling (any thread) ---------------------------------------------
    def handle(self, endpoint: str, payload: bytes, sender: str | None = None) -> bytes:
        """Serve one request from `sender` (the worker id its key names, for the
        endpoints of `proto.keys.WORKER_ENDPOINTS`); the reply is signed. Never raises on
        bad input: rejects it with a counted reason."""
        if endpoint in WORKER_ENDPOINTS and sender is None:
            return self._reject(endpoint, "no_sender", "the key names no worker", payload)
        if sender is not None:
            with self._lock:
                allowed = self._rate.allow(sender)
            if not allowed:
                return self._reject(endpoint, "rate_limited", sender, payload)
        try:
            msg = decode(payload, ENDPOINTS[endpoint], self.config.run_id, self.limits)
        except DecodeError as exc:
            return self._reject(endpoint, exc.reason, exc.detail, payload)
        except KeyError:
            return self._reject(endpoint, "unknown_endpoint", "", payload)
        try:
            if isinstance(msg, WorkerHello):
                return self.signer.seal(self._run_info())
            if isinstance(msg, PolicyRequest):
                with self._lock:
                    return self._policy_bytes
            if isinstance(msg, JobRequest):
                assert sender is not None
                return self._next_job(sender)
            if isinstance(msg, TrajectoryBatch):
                assert sender is not None
                return self.signer.seal(self._accept(msg, sender))
            if isinstance(msg, JobRelease):
                assert sender is not None
                return self.signer.seal(self._give_back(msg, sender))
            if isinstance(msg, ImageBatch):  # a pre-training collector's, not a run's
                return self._reject(endpoint, "unexpected_kind", msg.kind, payload)
            if isinstance(msg, VisionRequest):
                if not self.vision_digest or msg.digest != self.vision_digest:
                    return self._reject(endpoint, "unknown_vision", msg.digest[:16], payload)
                return self._vision_bytes
            return self.signer.seal(self.status())
        except Exception as exc:  # a bug must not take the service down
            log.exception("handler %s failed", endpoint)
            return self._reject(endpoint, "internal", type(exc).__name__, payload)

    def _reject(self, endpoint: str, reason: str, detail: str, payload: bytes) -> bytes:
        self.rejected[reason] += 1
        self.rejections.note(f"{endpoint} request ({len(payload)} bytes)", reason, detail)
        reply = ErrorReply(run_id=self.config.run_id, reason=f"{reason}: {detail}"[:512])
        return self.signer.seal(reply)

    def _run_info(self) -> RunInfo:
        s = self.spec
        return RunInfo(
            run_id=self.config.run_id,
            policy_version=self.algo.policy_version,
            task=self.config.task,
            task_options=self.config.task_options.model_dump(),
            T=s.T,
            dX=s.dX,
            dU=s.dU,
            dO=s.dO,
            hidden=list(self.config.algorithm.policy.hidden),
            time_input=self.config.algorithm.policy.time_input,
            vision_digest=self.vision_digest,
            vision_training=self.config.algorithm.policy.vision_training,
        )

    def _next_job(self, worker: str) -> bytes:
        """The signed next job for `worker`, or a signed NoJob."""
        with self._lock:
            self._seen[worker] = self.clock()
            if self.board is None or self.diverged or worker in self.quarantined:
                return self._done_reply
            busy = (self._training and not self._ahead_open) or self.paused
            if not busy:
                self._expire_leases()
                audit = self.audits.lease(worker, self.clock())
                if audit is not None:
                    return audit
            if not busy and self._plan is not None:
                self._resplit()
            jid = None if busy else self.board.lease(worker, self.clock())
            if jid is None:
                return self._wait_reply(len(self._live()))
            if self.first_lease_at is None:
                self.first_lease_at = self.clock()
            log.debug("leased %s to %s", jid, worker)
            return self._job_bytes[jid]

    def _wait_reply(self, live_workers: int) -> bytes:
        """The signed NoJob(wait) for a fleet of `live_workers`: one per distinct pause,
        signed once (a poll is the learner's commonest request)."""
        retry = round(idle_wait_s(live_workers, self.config.service.idle_polls_per_s), 2)
        reply = self._wait_replies.get(retry)
        if reply is None:
            wait = NoJob(run_id=self.config.run_id, reason="wait", retry_after_s=retry)
            reply = self._wait_replies[retry] = self.signer.seal(wait)
        return reply

    def _accept(self, msg: TrajectoryBatch, worker: str) -> Ack:
        def ack(status: str, reason: str = "") -> Ack:
            if status == "duplicate":
                self.duplicates += 1
            if status == "rejected":
                self.rejected[reason.split(":")[0]] += 1
                self.rejections.note(f"batch from {worker}", *reason.partition(":")[::2])
            return Ack(run_id=self.config.run_id, job_id=msg.job_id, status=status, reason=reason)

        with self._lock:
            refusal = self._refusal(msg, worker)
            if refusal is not None:
                return ack(*refusal)
            job = self._jobs[audited_id(msg.job_id) or msg.job_id]
        # Judged without the lock: leases and the PI² steps go on meanwhile (a gym
        # task's judge replays the batch, as long as the rollout took).
        arrays, why = self.judge.judge(msg, job)
        with self._lock:
            refusal = self._refusal(msg, worker)  # the run may have moved on meanwhile
            if refusal is not None:
                return ack(*refusal)
            audited = audited_id(msg.job_id)
            jid = audited or msg.job_id
            if self._jobs[jid] is not job:  # laid out again while it was judged
                return ack("rejected", "policy_version")
            board = self.board
            assert board is not None
            instance = board.instance_of(jid)
            assert instance is not None
            audit = self.audits.get(jid) if audited else None
            if why:
                if arrays is not None:  # it broke no rule of the wire, only of physics
                    self._refused_again(jid, worker, arrays, why)
                return ack("rejected", why)
            assert arrays is not None
            if audit is not None:  # the same job run again: it must be the same batch
                self.audits.close(jid)
                self.audits.run += 1
                if same_batch(arrays, audit.arrays):
                    self._inbox.put(audit.held)
                else:
                    self._inbox.put(_Dispute(audit, worker, arrays))
                return ack("accepted")
            outcome = board.complete_job(jid, worker)
            if outcome is Outcome.DUPLICATE:
                return ack("duplicate", "already counted")
            if outcome is not Outcome.ACCEPTED:
                return ack("rejected", "unknown_job")
            self._sources[jid] = worker
            arrival = _Arrival(
                instance,
                jid,
                SampleBatch.from_arrays(arrays),
                msg.env_steps,
                msg.rollout_s,
                worker,
            )
            if jid in self._to_audit:  # held back until another worker's run agrees
                audit_job = job.model_copy(update={"job_id": audit_id(jid)})
                held = Audit(
                    jid, self.signer.seal(audit_job), worker, arrival, arrays, self.clock()
                )
                self.audits.hold(held)
            else:
                self._inbox.put(arrival)
        self.last_accept_at = self.clock()
        return ack("accepted")

    def _refusal(self, msg: TrajectoryBatch, worker: str) -> tuple[str, str] | None:
        """Why the run takes no batch for `msg`'s job from `worker` now, as an ack's
        (status, reason); None if it may (call with the lock held)."""
        board = self.board
        if worker in self.quarantined:
            return "rejected", "quarantined: an audit found this worker's batches wrong"
        if board is None or msg.iteration < board.iteration:
            return "duplicate", "stale: iteration already trained"
        if msg.iteration > board.iteration:
            return "rejected", "future_iteration"
        audited = audited_id(msg.job_id)
        jid = audited or msg.job_id
        if jid in self._earlier_rounds:
            return "duplicate", "stale: PI² round already done"
        instance = board.instance_of(jid)
        job = self._jobs.get(jid)
        if instance is None or job is None or instance != msg.instance:
            return "rejected", "unknown_job"
        if msg.policy_version != job.policy_version:
            return "rejected", "policy_version"
        audit = self.audits.get(jid) if audited else None
        if audited and audit is None:
            return "duplicate", "stale: audit already settled"
        if audit is not None and audit.holder != worker:
            return "rejected", "not_holder: the audit is leased to another worker"
        if not audited and not board.held_by(jid, worker):
            return "rejected", "not_holder: the job was never leased to this worker"
        return None

    def _refused_again(self, jid: str, worker: str, arrays: dict, why: str) -> None:
        """Note a batch the physics check refused. The same batch from two workers cannot
        be a lie (a rollout repeats exactly, liars would have to agree): the check refuses
        what this simulation produces, and re-queuing the job would stall the run for
        good, so the run stops. From one worker alone it may be a lie, and one credential
        must not stop a run: after three, a warning only."""
        refused = self._refused.setdefault(jid, [])
        matches = [w for w, a in refused if same_batch(a, arrays)]
        senders, repeats = sorted({*matches, worker}), len(matches) + 1
        refused.append((worker, arrays))
        if len(senders) < 2 and repeats < 3:
            return
        self.warning = (
            f"job {jid}: {repeats} identical batches from {', '.join(senders)} fail the "
            f"plausibility check ({why})"
        )
        if len(senders) >= 2:
            self.warning += "; the check refuses what this simulation produces: run stopped"
            self.diverged = True
            log.error("run %s: %s (please report it)", self.config.run_id, self.warning)
        else:
            self.warning += "; if no other worker runs it, the run cannot go on"
            log.warning("run %s: %s", self.config.run_id, self.warning)

    def _give_back(self, msg: JobRelease, worker: str) -> Ack:
        """Re-queue a job its holder returns unrun: `accepted` if it held the lease,
        `duplicate` if the job is done, stale or not leased to it."""

        def ack(status: str, reason: str = "") -> Ack:
            if status == "rejected":
                self.rejected[reason] += 1
            return Ack(run_id=self.config.run_id, job_id=msg.job_id, status=status, reason=reason)

        with self._lock:
            board = self.board
            stale = board is None or msg.iteration < board.iteration
            if stale or msg.job_id in self._earlier_rounds:
                return ack("duplicate", "stale: iteration or PI² round already done")
            assert board is not None
            if msg.iteration > board.iteration:
                return ack("rejected", "future_iteration")
            outcome = board.give_back(msg.job_id, worker)
            if outcome is Outcome.UNKNOWN:
                return ack("rejected", "unknown_job")
            if outcome is Outcome.NOT_HOLDER:
                return ack("rejected", "not_holder")
            if outcome is Outcome.DUPLICATE:
                return ack("duplicate", "not leased to this worker")
            self.given_back += 1
            self.requeued_total += 1
        log.warning("worker %s gave back %s unrun; re-queued: %r", worker, msg.job_id, msg.reason)
        return ack("accepted")

    def _expire_leases(self) -> None:
        """Re-queue jobs whose lease ran out (call with the lock held)."""
        if self.board is None:
            return
        for jid in self.board.expire(self.clock()):
            self.requeued_total += 1
            log.warning("lease of %s expired; re-queued", jid)

    @property
    def live_workers(self) -> set[str]:
        """Workers with a liveliness token, or that asked for a job within a lease (a
        link without liveliness); an id that only ever asked once is forgotten then."""
        with self._lock:
            return self._live()

    def _live(self) -> set[str]:
        """`live_workers`, with the lock held."""
        recent = self.clock() - self.config.service.lease_s
        for worker in [w for w, at in self._seen.items() if at < recent]:
            del self._seen[worker]
        return self._tokens | set(self._seen)

    @property
    def workers_connected(self) -> bool:
        """Whether any worker still holds its liveliness token (has not left)."""
        with self._lock:
            return bool(self._tokens)

    def worker_joined(self, worker: str) -> None:
        with self._lock:
            self._tokens.add(worker)
        log.info("worker %s joined", worker)

    def worker_left(self, worker: str) -> None:
        with self._lock:
            self._tokens.discard(worker)
            self._seen.pop(worker, None)
            lost = self.board.worker_lost(worker) if self.board else []
            self.audits.worker_lost(worker)
            self.requeued_total += len(lost)
        log.info("worker %s left; re-queued %s", worker, lost)

    def status(self) -> Status:
        with self._lock:
            board = self.board
            last = self.reports[-1] if self.reports else None
            elapsed = max(self.clock() - self._started, 1e-9)
            live = self._live()
            return Status(
                run_id=self.config.run_id,
                policy_version=self.algo.policy_version,
                task=self.config.task,
                iteration=self.algo.iteration,
                iterations=self.config.algorithm.iterations,
                phase="done" if self.algo.done else self.algo.phase(),
                done=self.algo.done,
                jobs_pending=board.pending if board else 0,
                jobs_in_flight=board.in_flight if board else 0,
                jobs_done=board.done if board else 0,
                live_workers=sorted(live)[:MAX_LISTED_WORKERS],
                workers_total=len(live),
                last_success_rate=last.success_rate if last else None,
                last_mean_cost=last.mean_cost if last else None,
                samples_per_s=self.samples_total / elapsed,
                samples_total=self.samples_total,
                rejected=dict(self.rejected),
                warning=self.warning,
                quarantined=sorted(self.quarantined)[:MAX_LISTED_WORKERS],
            )

    # -- compute loop (one thread) --------------------------------------------------
    def step(self, timeout: float = 0.1) -> IterationReport | None:
        """Take one arrived batch (PI² step); train when the iteration is complete."""
        self._refresh_stale_jobs()
        with self._lock:
            self._expire_leases()
            now = self.clock()
            alone = self.audits.unattended(now, self._live(), self.config.service.lease_s)
            for audit in alone:  # no other worker to run it: the learner does
                self.audits.close(audit.jid)
        for audit in alone:
            self._inbox.put(_Dispute(audit, None, None))
        try:
            item = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        if isinstance(item, _Dispute):
            arrival = self._settle(item)
            if arrival is None:
                return None
        elif item.worker in self.quarantined:
            return None  # its job was re-queued when the worker was quarantined
        else:
            arrival = item
        started = self.clock()
        self._timing.rollout_s += arrival.rollout_s
        self._timing.stale_batches += (
            self.algo.plan()[arrival.instance].policy_version < self.algo.policy_version
        )
        batch = self._joined(arrival)
        if batch is None:  # the instance's other pieces are still out
            return None
        try:
            self.algo.submit(arrival.instance, batch)
        except ValueError as exc:
            log.error("PI² step on %s failed (%s); the job is redone", arrival.jid, exc)
            with self._lock:
                for jid in self._arrived.pop(arrival.instance):
                    if self.board is not None:
                        self.board.reopen(jid)
            return None
        self._stepped[arrival.instance] = batch.n
        self.samples_total += batch.n
        self._timing.pi2_s += self.clock() - started
        names = self.spec.instances.names
        if self.algo.round_complete and not self.algo.complete:
            rows = instance_rows(self.algo.iteration, names, self.algo.updates, self.algo.round)
            self._round_rows += rows
            log.info(
                "iteration %d, PI² round %d of %d: success %.2f",
                self.algo.iteration,
                self.algo.round + 1,
                self.algo.rounds,
                np.mean([r["success_rate"] for r in rows]),
            )
            self.algo.next_round()
            self._open_round()
            return None
        if not self.algo.complete:
            return None
        with self._lock:
            self._training = True
        self._open_ahead()
        fit_started = self.clock()
        instances = self._round_rows + instance_rows(
            self.algo.iteration, names, self.algo.updates, self.algo.round
        )
        try:
            # The fit alone gets service.fit_threads: the workers wait on it, while the PI²
            # steps run beside their rollouts (at 2 threads they slowed them by a tenth).
            with torch_threads(self.config.fit_thread_count()):
                report = self.algo.finish_iteration(should_stop=self._stop.is_set)
        except FitInterrupted:
            log.info(
                "stopped during the fit of iteration %d: it is redone on resume",
                self.algo.iteration,
            )
            with self._lock:
                self._training = False
            return None
        except Exception:  # no batch may end the learner: redo the iteration instead
            log.exception("the fit of iteration %d failed", self.algo.iteration)
            self._redo_iteration()
            return None
        self.failed_fits = 0
        now = self.clock()
        self.reports.append(report)
        timing = self._timing
        wall = now - timing.started
        noise_std = self._noise_std()
        extra = {
            "samples_per_s": report.samples / max(wall, 1e-9),
            "wall_s": wall,
            "rollout_s": timing.rollout_s,
            "pi2_s": timing.pi2_s,
            "fit_s": now - fit_started,
            "learner_idle_s": wall - timing.pi2_s - (now - fit_started),
            # PI²'s covariance steps shrink the exploration iteration by iteration.
            "noise_std": noise_std,
            # Rollouts spent on audits (services.audit): by workers, by the learner.
            "audit_jobs": self.audits.run - timing.audits_run,
            "audit_settled": self.audits.refereed - timing.audits_refereed,
            "stale_batches": timing.stale_batches,  # algorithm.stale_sampling
        }
        append_metrics(self.run_dir, report, extra)
        if self._scalars is not None:
            steps = sum(r.samples for r in self.reports) * self.spec.T
            self._scalars.write({**asdict(report), **extra}, steps)
        append_instances(self.run_dir, instances)
        self._round_rows = []
        service = self.config.service
        save_checkpoint(
            self.run_dir,
            self.algo.state_arrays(),
            self.algo.iteration,
            RESUME_ONLY,
            service.keep_checkpoints,
            service.keep_every,
        )
        log.info(
            "iteration %d (%s): cost %.3f success %.2f kl %.3f noise std %.3f",
            report.iteration,
            report.phase,
            report.mean_cost,
            report.success_rate,
            report.mean_kl,
            noise_std,
        )
        self._check_divergence()
        self._open_iteration()
        with self._lock:
            self._training = False
        if self.algo.done:
            self.done_event.set()
        return report

    def _joined(self, arrival: _Arrival) -> SampleBatch | None:
        """The instance's whole batch once each of its jobs has arrived (its pieces in
        sample order: `service.samples_per_job`); None until then."""
        pieces = self._arrived.setdefault(arrival.instance, {})
        pieces[arrival.jid] = arrival
        if len(pieces) < self._pieces[arrival.instance]:
            return None
        if len(pieces) == 1:
            return arrival.batch
        ordered = sorted(pieces.values(), key=lambda a: self._jobs[a.jid].first_sample)
        return SampleBatch.join([a.batch for a in ordered])

    # -- audits (compute thread) ----------------------------------------------------
    def _settle(self, dispute: _Dispute) -> _Arrival | None:
        """Run the disputed job here and quarantine whoever disagrees with this run ->
        the held batch if it was right; None if not (the job is redone by another)."""
        audit = dispute.audit
        truth = self._rerun(audit.jid)
        self.audits.refereed += 1
        wrong = [] if same_batch(audit.arrays, truth) else [audit.original]
        if dispute.auditor is not None and not same_batch(dispute.arrays or {}, truth):
            wrong.append(dispute.auditor)
        for worker in wrong:
            self._quarantine(worker, audit.jid)
        return None if audit.original in wrong else audit.held

    def _rerun(self, jid: str) -> dict[str, np.ndarray]:
        """Job `jid` rolled out here as a worker would: its simulator, the policy as
        published (the arrays the workers load), its seed."""
        if self._referee is None:
            options = self.config.task_options
            if getattr(options, "step_delay_s", 0.0):  # a pause changes no sample
                options = options.model_copy(update={"step_delay_s": 0.0})
            vision = load_vision_weights(self.run_dir) if self.vision_digest else None
            self._referee = make_simulator(self.config.task, options, vision and vision[0])
        policy = self.config.new_policy()
        job = self._jobs[jid]
        policy.load_arrays(self.algo.policy_of(job.policy_version).to_arrays())
        request = request_from_job(job, self._referee.spec)
        with one_torch_thread():  # as workers run it, whatever service.fit_threads says
            batch = execute_job(self._referee, request, policy, job.frames)
        return batch.to_arrays()

    def _quarantine(self, worker: str, jid: str) -> None:
        """Give `worker` no more jobs, and redo every job of this round it ran."""
        with self._lock:
            self.quarantined.add(worker)
            board = self.board
            if board is not None:
                board.worker_lost(worker)
            self.audits.worker_lost(worker)
            theirs = [j for j, w in self._sources.items() if w == worker]
            for j in theirs:
                del self._sources[j]
                if self.audits.get(j) is not None:
                    self.audits.close(j)
        for j in theirs:
            instance = self._jobs[j].instance
            if instance in self._stepped:  # its PI² step saw this worker's samples
                self.algo.retract(instance)
                self.samples_total -= self._stepped.pop(instance)
            self._arrived.get(instance, {}).pop(j, None)
            with self._lock:
                if self.board is not None:
                    self.board.reopen(j)
        log.error(
            "worker %s quarantined: its batch of %s differs from the learner's own run of the "
            "job; it gets no more jobs, and its %d job(s) of this round are redone",
            worker,
            jid,
            len(theirs),
        )

    def _redo_iteration(self, give_up_after: int = 3) -> None:
        """Start the iteration over from the last checkpoint (its jobs are leased again);
        after `give_up_after` failed fits in a row, stop the run."""
        self.failed_fits += 1
        if self.failed_fits >= give_up_after:
            self.warning = f"the fit failed {self.failed_fits} times in a row: run stopped"
            log.error("run %s: %s", self.config.run_id, self.warning)
            self.diverged = True
            return
        self.algo = self._new_algo()
        arrays = load_latest(self.run_dir)
        if arrays is not None:
            self.algo.load_state_arrays(arrays)
        log.warning("iteration %d is redone from its start", self.algo.iteration)
        self._round_rows = []
        with self._lock:
            self._ahead_open, self._stale_jobs = False, set()
        self._open_iteration()
        with self._lock:
            self._training = False

    def _check_divergence(self) -> None:
        service = self.config.service
        why = divergence(self.reports, service.divergence_factor, service.divergence_iterations)
        if why is None or why == self.warning:
            return
        self.warning = why
        log.warning("run %s is %s", self.config.run_id, why)
        if service.stop_on_divergence:
            log.error("stopping the run (service.stop_on_divergence): %s", why)
            self.diverged = True

    def _noise_std(self) -> float:
        """The global policy's exploration noise now: sqrt(mean_u C_pi[u, u])."""
        return float(np.sqrt(np.mean(np.diag(self.algo.policy.cov))))

    def run(self, stop: threading.Event) -> None:
        """Drive the compute loop until training is done or `stop` is set (a fit under
        way then stops within 50 steps; its iteration is redone on resume)."""
        self._stop = stop
        if self.algo.done:
            self.done_event.set()
        try:
            while not stop.is_set() and not self.algo.done and not self.diverged:
                self.step()
        finally:
            if self._pi2_process is not None:  # started by the first PI² step
                self._pi2_process.close()
            if self._referee is not None:  # made by step(), on this thread
                close_simulator(self._referee)
                self._referee = None
            if self._scalars is not None:
                self._scalars.close()
