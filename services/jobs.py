"""Leased rollout jobs of one iteration: hand out, time out, re-queue, count once."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pigps.mdgps imports torch; the image collector needs none
    from pigps.mdgps import RolloutRequest


class Outcome(StrEnum):
    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    UNKNOWN = "unknown"
    NOT_HOLDER = "not_holder"


@dataclass
class _Lease:
    worker: str
    deadline: float


MIN_WAIT_S = 0.05  # an idle worker's shortest pause between two requests for a job
MAX_WAIT_S = 1.0  # and its longest: a re-queued job waits at most this long for a taker


def idle_wait_s(live_workers: int, idle_polls_per_s: float) -> float:
    """How long an idle worker pauses before it asks again: idle workers together ask
    about `idle_polls_per_s` times a second, however many there are (128 workers asking
    20 times a second left the learner's compute thread a third of a core), within
    [MIN_WAIT_S, MAX_WAIT_S]. A new policy's publication wakes them earlier."""
    return min(MAX_WAIT_S, max(MIN_WAIT_S, live_workers / idle_polls_per_s))


def job_id(iteration: int, instance: int, round: int = 0, first_sample: int | None = None) -> str:
    """Stable across retries: a re-queued job keeps its id, so a late submit is a duplicate.
    `first_sample`: a piece of the instance's samples (`split_request`) ends in `:s<first>`."""
    jid = f"it{iteration}:" + (f"r{round}:" if round else "") + f"inst{instance}"
    return jid if first_sample is None else f"{jid}:s{first_sample}"


def split_samples(n: int, per_job: int) -> list[tuple[int, int]]:
    """n samples as ceil(n / per_job) pieces of sizes differing by one at most, larger
    first: [(first sample, count)]. 10 at 4 a job: (0, 4), (4, 3), (7, 3)."""
    if n < 1 or per_job < 1:
        raise ValueError(f"split_samples needs n >= 1 and per_job >= 1, got {n}, {per_job}")
    pieces = -(-n // per_job)
    size, extra = divmod(n, pieces)
    counts = [size + (i < extra) for i in range(pieces)]
    firsts = [sum(counts[:i]) for i in range(pieces)]
    return list(zip(firsts, counts, strict=True))


def samples_per_job(
    setting: int | str | None, workers: int, instances: int, n_samples: int, may_split: bool
) -> int | None:
    """The most samples a job of a round has (None: an instance's all) under
    `service.samples_per_job` = `setting` with `workers` live: 'auto' splits each of the
    round's `instances` into floor(workers / instances) pieces, so that no worker waits
    for a second job, once that is 2 or more and the run `may_split`."""
    if setting != "auto":
        return None if setting is None else int(setting)
    pieces = workers // max(instances, 1)
    if pieces < 2 or not may_split:
        return None
    return -(-n_samples // pieces)


def round_split(
    setting: int | str | None, workers: int, instances: int, n_samples: int, may_split: bool
) -> list[int | None]:
    """The most samples a job has, per instance of a round (plan order; None: whole).

    As `samples_per_job`; and where 'auto' keeps whole jobs although the instances do
    not share out evenly (5 on 2 workers run as 3 jobs and 2, one worker idle for a
    job's time), the last `instances % workers` instances are split so that each worker
    gets one piece of them beside its whole jobs: 5 instances on 2 workers as 2 whole
    jobs and half an instance each. Only where every worker has a whole job, the
    remainder divides the workers (one piece a worker: none pays a job's fixed cost
    twice) and the samples split into exactly that many pieces. The pieces draw the
    whole request's noise, so the run's numbers are those of whole jobs."""
    uniform = samples_per_job(setting, workers, instances, n_samples, may_split)
    split: list[int | None] = [uniform] * instances
    if setting != "auto" or uniform is not None or not may_split or workers < 2:
        return split
    whole, rest = divmod(instances, workers)
    if whole == 0 or rest == 0 or workers % rest:
        return split
    pieces = workers // rest
    per_job = -(-n_samples // pieces)
    if len(split_samples(n_samples, per_job)) != pieces:  # 10 samples make no 6 pieces
        return split
    return split[: instances - rest] + [per_job] * rest


def split_request(request: RolloutRequest, per_job: int | None) -> list[RolloutRequest]:
    """An instance's request as the jobs that run it: itself where `per_job` is None,
    else pieces of at most `per_job` samples (`RolloutRequest.first_sample`), which
    together draw exactly the whole request's noise, so their joined batch is its."""
    if per_job is None:
        return [request]
    whole = request.n_samples
    return [
        replace(request, first_sample=first, n_samples=count, whole_samples=whole)
        for first, count in split_samples(whole, per_job)
    ]


class JobBoard:
    """The jobs of the current round of an iteration. Time is passed in (`now`), never
    read here."""

    def __init__(
        self,
        iteration: int,
        instances: Sequence[int] | Mapping[str, int],
        lease_s: float,
        round: int = 0,
    ):
        """`instances`: one job per instance, or job id -> instance (several jobs of one
        instance: its samples split, `split_request`)."""
        self.iteration = iteration
        self.round = round
        self.lease_s = lease_s
        if isinstance(instances, Mapping):
            self._ids = dict(instances)
        else:
            self._ids = {job_id(iteration, i, round): i for i in instances}
        self._queue = list(self._ids)
        self._leases: dict[str, _Lease] = {}
        self._done: set[str] = set()
        self._holders: dict[str, set[str]] = {}  # every worker a job was ever leased to
        self.requeued = 0

    def instance_of(self, jid: str) -> int | None:
        return self._ids.get(jid)

    @property
    def pending(self) -> int:
        return len(self._queue)

    @property
    def in_flight(self) -> int:
        return len(self._leases)

    @property
    def done(self) -> int:
        return len(self._done)

    @property
    def complete(self) -> bool:
        return len(self._done) == len(self._ids)

    def never_leased(self, jid: str) -> bool:
        return jid in self._ids and jid not in self._holders

    def replace(self, old: Sequence[str], new: Mapping[str, int]) -> None:
        """Jobs never leased (`old`) become `new` (job id -> instance), queued last: an
        instance laid out again for another fleet."""
        if not all(self.never_leased(jid) for jid in old):
            raise ValueError(f"only jobs never leased can be replaced: {list(old)}")
        for jid in old:
            del self._ids[jid]
            self._queue.remove(jid)
        self._ids.update(new)
        self._queue += list(new)

    def queued(self, jid: str) -> bool:
        """Whether `jid` waits for a lease (never leased, or re-queued)."""
        return jid in self._queue

    def is_done(self, jid: str) -> bool:
        return jid in self._done

    def lease(self, worker: str, now: float) -> str | None:
        """The next job for `worker`, leased until now + lease_s; None when none is queued.

        Expired leases are not re-queued here: the owner calls `expire` (and counts it).
        """
        if not self._queue:
            return None
        jid = self._queue.pop(0)
        self._leases[jid] = _Lease(worker, now + self.lease_s)
        self._holders.setdefault(jid, set()).add(worker)
        return jid

    def held_by(self, jid: str, worker: str) -> bool:
        """Whether `jid` was ever leased to `worker` (a lease that ran out included: a
        late result of a deterministic job is as good as the next holder's)."""
        return worker in self._holders.get(jid, ())

    def complete_job(self, jid: str, worker: str) -> Outcome:
        """Count a job once, from the first of its holders to submit it; NOT_HOLDER if it
        was never leased to `worker`."""
        if jid not in self._ids:
            return Outcome.UNKNOWN
        if not self.held_by(jid, worker):
            return Outcome.NOT_HOLDER
        if jid in self._done:
            return Outcome.DUPLICATE
        self._leases.pop(jid, None)
        if jid in self._queue:
            self._queue.remove(jid)
        self._done.add(jid)
        return Outcome.ACCEPTED

    def release(self, jid: str) -> None:
        """Give a job back to the queue (its submission was rejected)."""
        if jid in self._ids and jid not in self._done and jid not in self._queue:
            self._leases.pop(jid, None)
            self._queue.insert(0, jid)
            self.requeued += 1

    def give_back(self, jid: str, worker: str) -> Outcome:
        """Re-queue a job its holder could not run: ACCEPTED if `worker` holds its lease;
        NOT_HOLDER if it never did; DUPLICATE if it is done, queued or leased to another
        worker since; UNKNOWN otherwise."""
        if jid not in self._ids:
            return Outcome.UNKNOWN
        if not self.held_by(jid, worker):
            return Outcome.NOT_HOLDER
        lease = self._leases.get(jid)
        if lease is None or lease.worker != worker:
            return Outcome.DUPLICATE
        self.release(jid)
        return Outcome.ACCEPTED

    def reopen(self, jid: str) -> None:
        """Undo an accepted submission that could not be used; the job is done again."""
        if jid in self._done:
            self._done.discard(jid)
            self.release(jid)

    def expire(self, now: float) -> list[str]:
        """Re-queue jobs whose lease ran out; returns their ids."""
        late = [jid for jid, lease in self._leases.items() if lease.deadline <= now]
        for jid in late:
            self.release(jid)
        return late

    def worker_lost(self, worker: str) -> list[str]:
        """Re-queue every job leased to `worker`."""
        lost = [jid for jid, lease in self._leases.items() if lease.worker == worker]
        for jid in lost:
            self.release(jid)
        return lost
