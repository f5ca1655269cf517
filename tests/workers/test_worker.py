"""A worker whose learner is not there yet: it retries, warns once, and says when it got
through; a Zenoh query nobody answers says so instead of blaming a timeout; a job that
does not fit the task is refused and given back, and the worker goes on serving."""

import logging
import re
import threading
import time

import numpy as np
import pytest

from pigps.lingauss import LinearGaussianController
from proto.arrays import WireArray, pack_arrays
from proto.codec import encode
from proto.keys import Keys
from proto.messages import NoJob, PolicyUpdate, RolloutJob, WorkerHello
from proto.session import open_session
from proto.settings import ZenohSettings
from proto.signing import Signer
from services.inprocess import LocalLink, train_local
from services.learner import Learner
from tests.conftest import opened, small_config
from workers import worker as worker_module
from workers.tasks import make_simulator
from workers.transport import ZenohLink
from workers.wire import request_from_job
from workers.worker import LinkError, Worker


class LateLearner(LocalLink):
    """The learner's own handlers, unreachable for the first `failures` requests."""

    def __init__(self, learner: Learner, failures: int):
        super().__init__(learner, "w0")
        self.failures = failures

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        if self.failures > 0:
            self.failures -= 1
            raise LinkError("nothing answers")
        return super().request(endpoint, payload, timeout)


def _connect(tmp_path, failures: int, caplog) -> tuple[Worker, list[logging.LogRecord]]:
    config = small_config()
    learner = Learner(config, tmp_path)
    worker = Worker(
        LateLearner(learner, failures), config.run_id, "w0", learner.public_key, retry_s=0.001
    )
    with caplog.at_level(logging.INFO, logger="pigps.worker"):
        assert worker.connect(threading.Event()) is not None
    return worker, [r for r in caplog.records if r.name == "pigps.worker"]


def test_a_learner_that_comes_up_late_costs_one_warning_and_a_note(tmp_path, caplog):
    worker, records = _connect(tmp_path, 40, caplog)
    assert worker.stats.retries == 40
    warnings = [r.getMessage() for r in records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "hello request failed (nothing answers)" in warnings[0]
    assert any("hello answered after 40 failed tries" in r.getMessage() for r in records)


def test_a_learner_down_for_long_is_warned_about_again(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(worker_module, "WARN_EVERY_S", 0.0)
    _, records = _connect(tmp_path, 5, caplog)
    warnings = [r.getMessage() for r in records if r.levelno == logging.WARNING]
    assert len(warnings) == 5 and "hello still failing after 5 tries" in warnings[-1]


def test_a_query_nobody_answers_says_so_over_real_zenoh(endpoint):
    link = ZenohLink(ZenohSettings(listen=[endpoint]), "nobody", "w0")
    try:
        hello = encode(WorkerHello(run_id="nobody"))
        with pytest.raises(LinkError, match="nothing answers on pigps/nobody/hello"):
            link.request("hello", hello, timeout=20.0)
    finally:
        link.close()


def test_a_peer_behind_a_router_is_told_to_be_a_client(endpoint):
    # A learner serves the run as a peer of the router, and so does this worker: with
    # pigps's peer settings the router passes nothing between them, and the worker's
    # error says what to change; as a client of the same router it is answered.

    router = open_session(ZenohSettings(mode="router", listen=[endpoint]))
    learner = open_session(ZenohSettings(connect=[endpoint]))
    key = Keys("behind").request_key("hello", "w0")
    answering = learner.declare_queryable(key, lambda query: query.reply(key, b"hi"))
    peer = ZenohLink(ZenohSettings(connect=[endpoint]), "behind", "w0")
    client = ZenohLink(ZenohSettings(mode="client", connect=[endpoint]), "behind", "w0")
    try:
        time.sleep(0.5)  # the declarations reach the router
        with pytest.raises(LinkError, match='give workers and learner mode = "client"'):
            peer.request("hello", b"", timeout=20.0)
        assert client.request("hello", b"", timeout=20.0) == b"hi"
    finally:
        peer.close()
        client.close()
        answering.undeclare()
        learner.close()
        router.close()


def _job(**fields) -> RolloutJob:
    base = dict(
        run_id="r",
        job_id="bad:0",
        iteration=0,
        instance=0,
        params=WireArray.of(np.array([0.1, 0.2])),
        mode="global",
        n_samples=4,
        seed=1,
        noise_scale=1.0,
    )
    return RolloutJob(**{**base, **fields})


def _controller(T: int, dU: int, dX: int) -> dict:
    c = LinearGaussianController(
        K=np.zeros((T, dU, dX)), k=np.zeros((T, dU)), C=np.tile(np.eye(dU), (T, 1, 1))
    )
    return pack_arrays(c.to_arrays())


def test_a_job_that_does_not_fit_the_task_is_refused_with_the_reason():
    spec = make_simulator("pointmass", {}).spec
    T, dU, dX = spec.T, spec.dU, spec.dX
    assert request_from_job(_job(), spec).params.tolist() == [0.1, 0.2]
    local = request_from_job(_job(mode="local", controller=_controller(T, dU, dX)), spec)
    assert local.controller is not None and local.controller.K.shape == (T, dU, dX)
    for job, reason in (
        (_job(params=WireArray.of(np.zeros(3))), "shape"),
        (_job(mode="local"), "needs a controller"),
        (_job(mode="local", controller=_controller(T + 1, dU, dX)), "controller gains"),
        (_job(mode="local", controller=_controller(T, dU, dX + 1)), "controller gains"),
        (_job(mode="local", controller={"K": WireArray.of(np.zeros((T, dU, dX)))}), "lacks"),
        (_job(first_sample=2, whole_samples=5), re.escape("samples 2..6 of a job of 5")),
        (_job(first_sample=1), re.escape("samples 1..5 of a job of 4")),
    ):
        with pytest.raises(ValueError, match=reason):
            request_from_job(job, spec)


class Waits:
    """A learner that answers 'wait' (for `wait_s`) to the first `waits` job requests,
    then 'done'; `push` stands for a policy publication arriving."""

    def __init__(self, signer: Signer, wait_s: float, waits: int = 1):
        self.signer, self.wait_s, self.waits = signer, wait_s, waits
        self.asked: list[float] = []
        self.pushed: bytes | None = None

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        assert endpoint == "jobs"
        self.asked.append(time.monotonic())
        run = self.signer.run_id
        if len(self.asked) <= self.waits:
            return self.signer.seal(NoJob(run_id=run, reason="wait", retry_after_s=self.wait_s))
        return self.signer.seal(NoJob(run_id=run, reason="done"))

    def latest_policy(self) -> bytes | None:
        return self.pushed


def test_an_idle_worker_waits_as_told_or_until_a_new_policy_is_published():
    signer = Signer.generate("default")
    told = Waits(signer, wait_s=0.4, waits=2)
    Worker(told, "default", "w0", signer.public_hex)._pull(threading.Event(), None)
    gaps = np.diff(told.asked)
    assert len(told.asked) == 3 and (gaps >= 0.2).all()  # 0.5x to 1.5x the pause told

    woken = Waits(signer, wait_s=600.0)
    threading.Timer(0.2, lambda: setattr(woken, "pushed", b"policy 1")).start()
    Worker(woken, "default", "w0", signer.public_hex)._pull(threading.Event(), None)
    assert len(woken.asked) == 2 and woken.asked[1] - woken.asked[0] < 60


class OneBadJobFirst(LocalLink):
    """The learner's own handlers, but the first job handed out (signed by the learner:
    a learner's bug, not a forgery) does not fit the task."""

    def __init__(self, learner: Learner, bad: RolloutJob):
        super().__init__(learner, "w0")
        self.bad: RolloutJob | None = bad

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        if endpoint == "jobs" and self.bad is not None:
            bad, self.bad = self.bad, None
            return self.handler.signer.seal(bad)
        return super().request(endpoint, payload, timeout)


def test_a_worker_refuses_a_malformed_job_and_the_run_still_completes(tmp_path, caplog):
    config = small_config()
    learner = Learner(config, tmp_path)
    bad = _job(run_id=config.run_id, params=WireArray.of(np.zeros(7)))
    worker = Worker(OneBadJobFirst(learner, bad), config.run_id, "w0", learner.public_key)
    stop = threading.Event()
    done: list = []
    serving = threading.Thread(target=lambda: done.append(worker.run(stop)))
    learning = threading.Thread(target=learner.run, args=(stop,))
    with caplog.at_level(logging.ERROR, logger="pigps.worker"):
        learning.start()
        serving.start()
        serving.join(timeout=120)  # the worker returns when the learner says done
        stop.set()
        learning.join()
    assert learner.algo.done and done, "the worker stopped before the run was done"
    assert done[0].refused == 1 and done[0].jobs > 0
    assert any("job bad:0 refused" in r.getMessage() for r in caplog.records)
    # The same run with well-formed jobs only ends in the same policy.
    clean, _ = train_local(config, tmp_path / "clean", workers=1)
    o = np.ones((1, learner.spec.dO))
    np.testing.assert_array_equal(
        learner.algo.policy.mean_actions(o), clean.algo.policy.mean_actions(o)
    )


class FirstLeaseGarbled(LocalLink):
    """The learner's own handlers, but the first job leased arrives with a pose that does
    not fit the task (its id and lease are the learner's own)."""

    def __init__(self, learner: Learner):
        super().__init__(learner, "w0")
        self.run_id = learner.config.run_id
        self.garbled = False

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        reply = super().request(endpoint, payload, timeout)
        if endpoint == "jobs" and not self.garbled:
            job = opened(self.handler, reply, (RolloutJob, NoJob), self.run_id)
            if isinstance(job, RolloutJob):
                self.garbled = True
                garbled = job.model_copy(update={"params": WireArray.of(np.zeros(7))})
                return self.handler.signer.seal(garbled)
        return reply


def _train_with(worker: Worker) -> list:
    """Run the worker's learner to the end with that one worker -> [its stats] (empty if
    the worker did not finish within 120 s)."""
    learner = worker.link.handler
    stop = threading.Event()
    done: list = []
    serving = threading.Thread(target=lambda: done.append(worker.run(stop)))
    learning = threading.Thread(target=learner.run, args=(stop,))
    learning.start()
    serving.start()
    serving.join(timeout=120)
    stop.set()
    learning.join()
    return done


def _assert_same_policy_as_a_clean_run(learner: Learner, run_dir) -> None:
    clean, _ = train_local(learner.config, run_dir, workers=1)
    o = np.ones((1, learner.spec.dO))
    np.testing.assert_array_equal(
        learner.algo.policy.mean_actions(o), clean.algo.policy.mean_actions(o)
    )


def test_a_refused_job_is_given_back_and_redone_long_before_its_lease_ends(tmp_path):
    # A lease of an hour: had the job not been given back, the run would wait for it.
    config = small_config("service.lease_s=3600")
    learner = Learner(config, tmp_path)
    link = FirstLeaseGarbled(learner)
    done = _train_with(Worker(link, config.run_id, "w0", learner.public_key, retry_s=0.01))
    assert learner.algo.done and done, "the given-back job was not redone"
    assert done[0].refused == 1 and done[0].given_back == 1
    assert learner.given_back == 1 and learner.requeued_total == 1
    _assert_same_policy_as_a_clean_run(learner, tmp_path / "clean")


class PoisonedPush(LocalLink):
    """The learner's own handlers, but every policy push a poisoned copy of the current
    one: with NaN noise, signed by the learner's key (a learner's bug); or with every bias
    +3, unsigned, or signed by another key (a forger's)."""

    def __init__(self, learner: Learner, poison: str):
        super().__init__(learner, "w0")
        self.learner = learner
        self.poison = poison

    def latest_policy(self) -> bytes | None:
        arrays = self.learner.algo.policy.to_arrays()
        if self.poison == "nan":
            arrays["cov"] = np.full_like(arrays["cov"], np.nan)
        else:
            arrays = {k: v + 3 if ".bias" in k else v for k, v in arrays.items()}
        update = PolicyUpdate(
            run_id=self.learner.config.run_id,
            policy_version=self.learner.algo.policy_version,
            iteration=self.learner.algo.iteration,
            arrays=pack_arrays(arrays),
        )
        if self.poison == "unsigned":
            return encode(update)
        if self.poison == "other_key":
            return Signer.generate(update.run_id).seal(update)
        return self.learner.signer.seal(update)


@pytest.mark.parametrize("poison", ["nan", "unsigned", "other_key"])
def test_a_poisoned_policy_push_is_refused_and_the_worker_trains_on(tmp_path, poison):
    config = small_config()
    learner = Learner(config, tmp_path)
    link = PoisonedPush(learner, poison)
    done = _train_with(Worker(link, config.run_id, "w0", learner.public_key, retry_s=0.01))
    assert learner.algo.done and done and done[0].refused_policies >= 1
    _assert_same_policy_as_a_clean_run(learner, tmp_path / "clean")
