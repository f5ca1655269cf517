"""A worker whose learner is not there yet: it retries, warns once, and says when it got
through; a Zenoh query nobody answers says so instead of blaming a timeout."""

import logging
import threading

import pytest

from proto.codec import encode
from proto.messages import WorkerHello
from proto.settings import ZenohSettings
from services.inprocess import LocalLink
from services.learner import Learner
from tests.conftest import small_config
from workers import worker as worker_module
from workers.transport import ZenohLink
from workers.worker import LinkError, Worker


class LateLearner(LocalLink):
    """The learner's own handlers, unreachable for the first `failures` requests."""

    def __init__(self, learner: Learner, failures: int):
        super().__init__(learner)
        self.failures = failures

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        if self.failures > 0:
            self.failures -= 1
            raise LinkError("nothing answers")
        return super().request(endpoint, payload, timeout)


def _connect(tmp_path, failures: int, caplog) -> tuple[Worker, list[logging.LogRecord]]:
    config = small_config()
    worker = Worker(LateLearner(Learner(config, tmp_path), failures), config.run_id, "w0",
                    retry_s=0.001)  # fmt: skip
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
        hello = encode(WorkerHello(run_id="nobody", worker_id="w0"))
        with pytest.raises(LinkError, match="nothing answers on pigps/nobody/hello"):
            link.request("hello", hello, timeout=20.0)
    finally:
        link.close()
