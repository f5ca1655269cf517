"""The only place key expressions are built."""

from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def name_from(text: str) -> str:
    """`text` as a key chunk: every run of other characters a '-' (gym:Reacher-v5 ->
    gym-Reacher-v5)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text)


def check_name(kind: str, value: str) -> str:
    """Run and worker ids become key chunks: no '/', '*', '$', '?' or '#'."""
    if not _NAME.match(value):
        raise ValueError(f"{kind} must be 1-64 characters of [A-Za-z0-9_-], got {value!r}")
    return value


# Endpoints whose keys end in the asking worker's id: `pigps/<run>/<endpoint>/<worker_id>`.
# The learner takes the worker's identity from that key, never from a message body; a
# router's (or the learner's own) access rules grant each worker's credential its own keys
# alone (`services.credentials`).
WORKER_ENDPOINTS = ("hello", "jobs", "results", "release")


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run: `pigps/<run>/...`."""

    run_id: str
    prefix: str = "pigps"

    def __post_init__(self) -> None:
        check_name("run id", self.run_id)

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.run_id}"

    @property
    def policy(self) -> str:
        """Publication of each new policy version, and a queryable for the latest one."""
        return f"{self.root}/policy"

    @property
    def hello(self) -> str:
        """Queryable: a worker introduces itself and learns the run's task."""
        return f"{self.root}/hello"

    @property
    def jobs(self) -> str:
        """Queryable: an idle worker asks for a rollout job."""
        return f"{self.root}/jobs"

    @property
    def results(self) -> str:
        """Queryable: a worker submits a trajectory batch and gets an ack."""
        return f"{self.root}/results"

    @property
    def release(self) -> str:
        """Queryable: a worker gives back a leased job it cannot run and gets an ack."""
        return f"{self.root}/release"

    @property
    def vision(self) -> str:
        """Queryable: the frozen vision layers of a camera run, by content digest."""
        return f"{self.root}/vision"

    @property
    def status(self) -> str:
        """Queryable: iteration, jobs in flight, workers, success, throughput."""
        return f"{self.root}/status"

    def request_key(self, endpoint: str, worker_id: str) -> str:
        """Where a worker sends a request to `endpoint`."""
        base = getattr(self, endpoint)
        if endpoint in WORKER_ENDPOINTS:
            return f"{base}/{check_name('worker id', worker_id)}"
        return base

    def serving_key(self, endpoint: str) -> str:
        """What the learner's queryable for `endpoint` is declared on."""
        base = getattr(self, endpoint)
        return f"{base}/*" if endpoint in WORKER_ENDPOINTS else base

    def sender_of(self, endpoint: str, key: str) -> str | None:
        """The worker id a request's key names; None for an endpoint shared by all, or a
        key that names none."""
        if endpoint not in WORKER_ENDPOINTS:
            return None
        head = f"{getattr(self, endpoint)}/"
        rest = key[len(head) :] if key.startswith(head) else ""
        return rest if _NAME.match(rest) else None

    @property
    def learner(self) -> str:
        """Where the learner serving the run holds its liveliness token (under its Zenoh
        id, `learner/<zid>`): a second one sees it and refuses to serve beside it."""
        return f"{self.root}/learner"

    def learner_token(self, zid: str) -> str:
        """Liveliness token of the learner of Zenoh id `zid`."""
        return f"{self.learner}/{check_name('Zenoh id', zid)}"

    @property
    def learner_tokens(self) -> str:
        return f"{self.learner}/*"

    def worker(self, worker_id: str) -> str:
        """Liveliness token of one worker."""
        return f"{self.root}/workers/{check_name('worker id', worker_id)}"

    @property
    def workers(self) -> str:
        return f"{self.root}/workers/*"

    def worker_id_of(self, key: str) -> str | None:
        head = f"{self.root}/workers/"
        if not key.startswith(head):
            return None
        rest = key[len(head) :]
        return rest if _NAME.match(rest) else None
