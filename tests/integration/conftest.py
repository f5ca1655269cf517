import threading

from proto.settings import ZenohSettings
from services.learner import Learner
from services.transport import LearnerServer
from workers.transport import ZenohLink
from workers.worker import Worker, WorkerStats


def train_over_zenoh(
    learner: Learner,
    learner_settings: ZenohSettings,
    worker_settings: ZenohSettings,
    workers: int = 2,
    during=None,
    workers_start: threading.Event | None = None,
) -> list[WorkerStats]:
    """Serve `learner` over Zenoh with in-process workers until training is done.

    `during`, if given, runs in its own thread while training (e.g. an attacker); the
    workers wait for `workers_start`, if given, before they ask for work.
    """
    server = LearnerServer(learner, learner_settings)
    stop = threading.Event()
    run_id = learner.config.run_id
    links = [ZenohLink(worker_settings, run_id, f"w{i}") for i in range(workers)]
    pool = [Worker(link, run_id, f"w{i}") for i, link in enumerate(links)]
    stats: list[WorkerStats] = []

    def serve(worker: Worker) -> None:
        if workers_start is not None:
            workers_start.wait(timeout=60)
        stats.append(worker.run(stop))

    threads = [threading.Thread(target=serve, args=(w,)) for w in pool]
    side = threading.Thread(target=during) if during else None
    try:
        for t in threads:
            t.start()
        if side:
            side.start()
        learner.run(stop)
        if side:
            side.join(timeout=60)
        for t in threads:
            t.join(timeout=60)
    finally:
        stop.set()
        for link in links:
            link.close()
        server.close()
    return stats
