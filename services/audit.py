"""Audited rollouts: a random fraction of jobs is run again by another worker and the two
batches compared bit for bit (a job's rollouts are a function of its seed and policy).

The first batch is held back, not yet PI²-stepped, until the audit agrees. When the two
disagree the learner runs the job itself, and whichever worker disagrees with that third
run is quarantined (`services.learner.Learner._settle`). Transport-free, time passed in.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

SUFFIX = ":audit"  # an audit job's id: the audited job's, and this


def audit_id(jid: str) -> str:
    return jid + SUFFIX


def audited_id(jid: str) -> str | None:
    """The job an audit job's id names; None if `jid` is no audit's."""
    return jid[: -len(SUFFIX)] if jid.endswith(SUFFIX) else None


def choose(jids: Iterable[str], fraction: float, seed: Iterable[int]) -> set[str]:
    """The jobs of a round to audit: each with probability `fraction`, drawn from `seed`
    (the run's seed, iteration and round), so a resumed run audits the same jobs."""
    jids = sorted(jids)
    draws = np.random.default_rng(list(seed)).random(len(jids))
    return {j for j, d in zip(jids, draws, strict=True) if d < fraction}


def same_batch(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    """Whether two batches' arrays are equal bit for bit."""
    return a.keys() == b.keys() and all(
        a[k].shape == b[k].shape and a[k].tobytes() == b[k].tobytes() for k in a
    )


@dataclass
class Audit:
    jid: str  # the audited job's id
    job: bytes  # the signed audit job
    original: str  # the worker whose batch is held
    held: Any  # that batch, as the learner's compute loop takes it (an _Arrival)
    arrays: dict[str, np.ndarray]  # its arrays, to compare
    queued_at: float
    holder: str | None = None
    deadline: float = 0.0


class Audits:
    """The open audits of the current round."""

    def __init__(self, lease_s: float):
        self.lease_s = lease_s
        self._open: dict[str, Audit] = {}
        self.run = 0  # audit jobs rolled out by workers, all rounds
        self.refereed = 0  # jobs the learner ran itself, all rounds

    def __len__(self) -> int:
        return len(self._open)

    def hold(self, audit: Audit) -> None:
        self._open[audit.jid] = audit

    def get(self, jid: str) -> Audit | None:
        return self._open.get(jid)

    def close(self, jid: str) -> Audit:
        return self._open.pop(jid)

    def lease(self, worker: str, now: float) -> bytes | None:
        """An audit job for `worker`: one whose batch is not its own, not leased (or its
        lease ran out); None if there is none."""
        for audit in self._open.values():
            free = audit.holder is None or audit.deadline <= now
            if free and audit.original != worker:
                audit.holder, audit.deadline = worker, now + self.lease_s
                return audit.job
        return None

    def unattended(self, now: float, others: set[str], wait_s: float) -> list[Audit]:
        """Audits no other worker can run: not leased, and either no live worker but the
        original is there (`others`: the live workers) or none took it in `wait_s`."""
        return [
            a
            for a in self._open.values()
            if (a.holder is None or a.deadline <= now)
            and (not (others - {a.original}) or now - a.queued_at > wait_s)
        ]

    def worker_lost(self, worker: str) -> None:
        for audit in self._open.values():
            if audit.holder == worker:
                audit.holder = None

    def of_original(self, worker: str) -> list[Audit]:
        return [a for a in self._open.values() if a.original == worker]

    def clear(self) -> None:
        self._open.clear()
