import contextlib
import threading
from collections.abc import Callable, Iterator

from pigps.driver import train_in_process
from pigps.mdgps import MDGPS
from proto.settings import ZenohSettings
from services.config import RunConfig
from services.learner import Learner
from services.transport import LearnerServer
from workers.tasks import make_simulator
from workers.transport import ZenohLink
from workers.worker import Worker, WorkerStats


def reference_run(config: RunConfig):
    """The run of `config` in process, with no transport: (its MDGPS, its reports)."""
    task = config.task_definition()
    algo = MDGPS(config.algorithm, task.spec, task.fixed_instances, task.initial_controllers)
    return algo, train_in_process(algo, make_simulator(config.task, {}))


def assert_like_an_undisturbed_run(learner: Learner, config: RunConfig) -> None:
    """Every sample counted once and every iteration's cost that of the reference run."""
    _, reports = reference_run(config)
    assert learner.samples_total == sum(r.samples for r in reports)
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in reports]


def kill_all(processes) -> None:
    """Kill whichever of `processes` (subprocess.Popen) still run, and reap them."""
    for p in processes:
        if p.poll() is None:
            p.kill()
            p.wait()


@contextlib.contextmanager
def served_over_zenoh(
    served,
    learner_settings: ZenohSettings,
    worker_settings: ZenohSettings | Callable[[str], ZenohSettings],
    workers: int = 2,
    workers_start: threading.Event | None = None,
) -> Iterator[list[WorkerStats]]:
    """`served` (a Learner, or anything in its shape) over Zenoh with in-process workers
    w0, w1, ... serving it while inside; their stats once they are done.
    `worker_settings`: the same for all, or each worker's by its id (its credentials).

    The workers wait for `workers_start`, if given, before they ask for work; leaving the
    block waits for them to finish (60 s), then stops them and closes every session.
    """
    server = LearnerServer(served, learner_settings)
    stop = threading.Event()
    run_id = served.config.run_id
    ids = [f"w{i}" for i in range(workers)]
    settings = worker_settings if callable(worker_settings) else lambda _id: worker_settings
    links = [ZenohLink(settings(w), run_id, w) for w in ids]
    pool = [Worker(link, run_id, f"w{i}", served.public_key) for i, link in enumerate(links)]
    stats: list[WorkerStats] = []

    def serve(worker: Worker) -> None:
        if workers_start is not None:
            workers_start.wait(timeout=60)
        stats.append(worker.run(stop))

    threads = [threading.Thread(target=serve, args=(w,)) for w in pool]
    try:
        for t in threads:
            t.start()
        yield stats
        for t in threads:
            t.join(timeout=60)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
        for link in links:
            link.close()
        server.close()


def train_over_zenoh(
    learner: Learner,
    learner_settings: ZenohSettings,
    worker_settings: ZenohSettings | Callable[[str], ZenohSettings],
    workers: int = 2,
    during=None,
    workers_start: threading.Event | None = None,
) -> list[WorkerStats]:
    """Serve `learner` over Zenoh with in-process workers until training is done.

    `during`, if given, runs in its own thread while training (e.g. an attacker); the
    workers wait for `workers_start`, if given, before they ask for work.
    """
    side = threading.Thread(target=during) if during else None
    with served_over_zenoh(
        learner, learner_settings, worker_settings, workers, workers_start
    ) as stats:
        if side:
            side.start()
        learner.run(threading.Event())  # until done; the workers then hear 'done'
        if side:
            side.join(timeout=60)
    return stats
