"""Leased rollout jobs of one iteration: hand out, time out, re-queue, count once."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum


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


def job_id(iteration: int, instance: int, round: int = 0) -> str:
    """Stable across retries: a re-queued job keeps its id, so a late submit is a duplicate."""
    if round == 0:
        return f"it{iteration}:inst{instance}"
    return f"it{iteration}:r{round}:inst{instance}"


class JobBoard:
    """The jobs of the current round of an iteration. Time is passed in (`now`), never
    read here."""

    def __init__(self, iteration: int, instances: Sequence[int], lease_s: float, round: int = 0):
        self.iteration = iteration
        self.round = round
        self.lease_s = lease_s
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
