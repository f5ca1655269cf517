"""The launcher's handling of stop signals and of children that fail to start."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from services import launcher
from services.config import RunConfig


def test_a_signal_inside_deferred_is_raised_when_the_block_ends():
    before = signal.getsignal(signal.SIGTERM)
    finished = False
    with launcher._termination_raises() as deferred:
        with pytest.raises(launcher._Terminated), deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            finished = True  # the handler has run by now and did not raise here
        assert finished
        os.kill(os.getpid(), signal.SIGTERM)  # a second signal is ignored
    assert signal.getsignal(signal.SIGTERM) is before


def test_sigint_raises_keyboard_interrupt_once():
    # What it was: a shell's background job starts with SIGINT ignored, not the default.
    before = signal.getsignal(signal.SIGINT)
    with launcher._termination_raises():
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            raise AssertionError("SIGINT did not interrupt")
        os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before


def test_a_worker_that_cannot_start_stops_the_learner_already_started(tmp_path, monkeypatch):
    started: list[subprocess.Popen] = []
    real_popen = subprocess.Popen

    def popen(args, **kwargs):
        if started:
            raise OSError("cannot start the worker")
        started.append(real_popen(args, **kwargs))
        return started[-1]

    monkeypatch.setattr(launcher, "_record_demos", lambda *args: 0)
    monkeypatch.setattr(launcher, "_CLI", [sys.executable, "-c", "import time; time.sleep(60)"])
    monkeypatch.setattr(launcher.subprocess, "Popen", popen)
    with pytest.raises(OSError, match="cannot start the worker"):
        launcher.launch(RunConfig(), tmp_path / "run", workers=2)
    assert len(started) == 1
    assert started[0].poll() is not None  # stopped, not left running
