import threading
import time

from services.learner import Learner
from services.serve import linger
from tests.conftest import small_config


def test_the_learner_lingers_until_every_worker_has_left_or_its_time_is_up(tmp_path):
    learner = Learner(small_config(), tmp_path)
    stop = threading.Event()
    start = time.monotonic()
    linger(learner, stop, 30.0)  # nobody connected: at once
    assert time.monotonic() - start < 5.0
    learner.worker_joined("w0")
    threading.Timer(0.3, learner.worker_left, args=("w0",)).start()
    start = time.monotonic()
    linger(learner, stop, 30.0)
    assert 0.2 < time.monotonic() - start < 10.0  # until w0 left
    learner.worker_joined("w1")  # never leaves: the most it waits
    start = time.monotonic()
    linger(learner, stop, 0.5)
    assert time.monotonic() - start >= 0.5
    threading.Timer(0.2, stop.set).start()  # a stop ends it too
    linger(learner, stop, 30.0)
    assert stop.is_set()
