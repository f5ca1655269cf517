"""Learner and workers wired in one process, without Zenoh (debugging, fast tests).

Messages still go through the codec as bytes, so this exercises everything but the wire.
"""

from __future__ import annotations

import threading
from pathlib import Path

from pigps.interfaces import RequestHandler
from services.config import RunConfig
from services.learner import Learner
from workers.worker import Worker, WorkerStats


class LocalLink:
    """A `WorkerLink` that calls the learner's `handle` directly."""

    def __init__(self, handler: RequestHandler):
        self.handler = handler

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        return self.handler.handle(endpoint, payload)

    def latest_policy(self) -> bytes | None:
        return None


def train_local(
    config: RunConfig, run_dir: Path, workers: int = 2
) -> tuple[Learner, list[WorkerStats]]:
    """Run a whole training with `workers` worker threads; returns the learner and stats."""
    learner = Learner(config, run_dir)
    stop = threading.Event()
    pool = [Worker(LocalLink(learner), config.run_id, f"local-{i}") for i in range(workers)]
    stats: list[WorkerStats] = []
    threads = [threading.Thread(target=lambda w=w: stats.append(w.run(stop))) for w in pool]
    for t in threads:
        t.start()
    try:
        learner.run(stop)
    finally:
        stop.set()
        for t in threads:
            t.join()
    return learner, stats
