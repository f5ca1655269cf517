"""The worker process: one simulator, one Zenoh session, jobs until the learner says done."""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Mapping

from proto.session import SessionStopped
from proto.settings import ZenohSettings
from proto.signing import Verifier
from workers.transport import ZenohLink
from workers.worker import Worker, WorkerStats


def default_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40]
    return f"{host}-{os.getpid()}"


def serve_worker(
    settings: ZenohSettings,
    run_id: str,
    worker_id: str,
    learner_key: Verifier,
    stop: threading.Event,
    timeout: float = 30.0,
    max_jobs: int | None = None,
    expected_task: str | None = None,
    expected_options: Mapping | None = None,
) -> WorkerStats:
    """Serve jobs of run `run_id` until done or `stop`; the task is the learner's, and
    a different `expected_task` (the worker's own config named one) is warned about;
    with its `expected_options` the simulator is built before the learner answers.
    `learner_key`: the learner's public key, which every reply must verify with."""
    import torch

    from pigps.threads import pin_blas_threads

    # One worker per core: torch's intra-op threads would only fight the other workers.
    torch.set_num_threads(1)
    pin_blas_threads(1)
    try:
        link = ZenohLink(settings, run_id, worker_id, stop)
    except SessionStopped:
        return WorkerStats()
    with link:
        worker = Worker(
            link,
            run_id,
            worker_id,
            learner_key,
            timeout=timeout,
            expected_task=expected_task,
            expected_options=expected_options,
        )
        return worker.run(stop, max_jobs=max_jobs)
