"""Learner and workers wired in one process, without Zenoh (debugging, fast tests).

Messages still go through the codec as bytes, so this exercises everything but the wire.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from pigps.interfaces import RequestHandler
from proto.keys import WORKER_ENDPOINTS
from services.config import RunConfig
from services.learner import Learner
from workers.worker import Worker, WorkerStats


class LocalLink:
    """A `WorkerLink` of worker `worker_id` that calls the learner's `handle` directly."""

    def __init__(self, handler: RequestHandler, worker_id: str):
        self.handler = handler
        self.worker_id = worker_id

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        sender = self.worker_id if endpoint in WORKER_ENDPOINTS else None
        return self.handler.handle(endpoint, payload, sender)

    def latest_policy(self) -> bytes | None:
        return None


def train_local(
    config: RunConfig, run_dir: Path, workers: int = 2, all_live_first: bool = False
) -> tuple[Learner, list[WorkerStats]]:
    """Run a whole training with `workers` worker threads; returns the learner and stats.
    `all_live_first`: no job is leased before every worker has asked once (the first
    iteration still opens before any has)."""
    learner = Learner(config, run_dir)
    learner.paused = all_live_first
    stop = threading.Event()
    ids = [f"local-{i}" for i in range(workers)]
    pool = [Worker(LocalLink(learner, w), config.run_id, w, learner.public_key) for w in ids]
    stats: list[WorkerStats] = []
    threads = [threading.Thread(target=lambda w=w: stats.append(w.run(stop))) for w in pool]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while learner.paused and len(learner.live_workers) < workers:
        if time.monotonic() > deadline:
            break  # start anyway: a worker that never asks is the run's to handle
        time.sleep(0.01)
    learner.paused = False
    try:
        learner.run(stop)
    finally:
        stop.set()
        for t in threads:
            t.join()
    return learner, stats
