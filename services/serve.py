"""The learner process: a Learner served over Zenoh until training is done or stopped."""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path

from proto.session import SessionStopped
from services.config import RunConfig
from services.credentials import SIGNING_KEY, listening_side, load_signer
from services.learner import Learner
from services.rundir import lock_run_dir
from services.transport import LearnerAlreadyServing, LearnerServer

log = logging.getLogger("pigps.learner")


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set `stop`, so sessions close cleanly (main thread only)."""

    def handler(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def linger(learner: Learner, stop: threading.Event, most_s: float) -> None:
    """After the last iteration: keep answering 'done' until every worker has heard it
    and left (its liveliness token gone), for `most_s` at most (a worker without a
    token, or one that is slow to ask)."""
    deadline = time.monotonic() + most_s
    while learner.workers_connected:
        left = deadline - time.monotonic()
        if left <= 0 or stop.wait(min(0.05, left)):
            return


def serve_learner(
    config: RunConfig, run_dir: Path, stop: threading.Event, credentials: Path | None = None
) -> Learner:
    """Serve `config`'s run from `run_dir` until done or `stop`. `credentials`: a bundle
    (`services.credentials`) whose signing key and access rules to use; without one the
    run signs with its own key and anyone who reaches the learner's port may connect.
    RunDirInUse if another learner process holds the directory: two would resume from the
    same checkpoint and write over each other's."""
    lock = lock_run_dir(run_dir)
    try:
        return _serve(config, run_dir, stop, credentials)
    finally:
        lock.release()


def _serve(
    config: RunConfig, run_dir: Path, stop: threading.Event, credentials: Path | None
) -> Learner:
    log.info("run %s, resolved configuration: %s", config.run_id, config.model_dump_json())
    settings = config.learner_zenoh
    if credentials is None:
        learner = Learner(config, run_dir)
        log.warning(
            "no credentials bundle: any process that reaches %s may connect as any worker "
            "(see `pigps credentials`)",
            settings.listen or settings.connect,
        )
    else:
        signer = load_signer(credentials / SIGNING_KEY, config.run_id)
        learner = Learner(config, run_dir, signer=signer)
        settings = listening_side(settings, credentials)
    log.info("policies and replies signed with key %s", learner.public_key)
    try:
        server = LearnerServer(learner, settings, stop=stop)
    except SessionStopped as exc:
        log.warning("%s: nothing served", exc)
        return learner
    except LearnerAlreadyServing as exc:
        log.error("%s", exc)
        return learner
    try:
        learner.run(stop)
        if learner.algo.done:
            log.info(
                "training done after %d iterations; run dir %s", learner.algo.iteration, run_dir
            )
            linger(learner, stop, config.service.linger_s)
        elif learner.diverged:
            log.error("run %s stopped: %s", config.run_id, learner.warning)
            linger(learner, stop, config.service.linger_s)
    finally:
        server.close()
    return learner
