"""The launcher's handling of stop signals and of children that fail to start."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys

import pytest
from rich.console import Console

from proto.codec import encode
from proto.keys import Keys
from proto.messages import ErrorReply, Status
from proto.session import open_session
from proto.settings import ZenohSettings
from services import launcher
from services.config import RunConfig
from tests.conftest import small_config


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


# small_config: 3 instances of 8 samples an iteration.
@pytest.mark.parametrize(
    "setting,workers,said",
    [
        ("auto", 5, "5 workers for 3 jobs an iteration (3 instances, "),  # 5 // 3: whole
        ("auto", 6, None),  # two pieces each
        ("auto", 8, "8 workers for 6 jobs"),
        ("null", 4, "4 workers for 3 jobs"),
        ("4", 5, None),
        ("4", 7, "7 workers for 6 jobs"),
    ],
)
def test_workers_that_would_sit_idle_are_said(tmp_path, monkeypatch, setting, workers, said):
    def popen(args, **kwargs):
        raise OSError("not started")

    monkeypatch.setattr(launcher, "_record_demos", lambda *args: 0)
    monkeypatch.setattr(launcher.subprocess, "Popen", popen)
    config = small_config(f"service.samples_per_job={setting}")
    out = io.StringIO()
    with pytest.raises(OSError, match="not started"):
        launcher.launch(config, tmp_path / "run", workers, console=Console(file=out, width=200))
    if said is None:
        assert "sit idle" not in out.getvalue()
    else:
        assert said in out.getvalue() and "will sit idle" in out.getvalue()


class _FinishesAfter:
    """A stand-in for the learner's process: running for `polls` polls, then exited 0."""

    def __init__(self, polls: int):
        self.polls, self.returncode = polls, None

    def poll(self) -> int | None:
        self.polls -= 1
        if self.polls < 0:
            self.returncode = 0
        return self.returncode


def test_a_refused_status_request_is_said_once_and_training_is_watched_on(endpoint):
    # The learner answers with an error, as one of another protocol version does.
    keys = Keys("default")
    refusal = encode(ErrorReply(run_id="default", reason="protocol_version: 3 != 4"))
    config = small_config(f'worker_zenoh.connect=["{endpoint}"]')
    out = io.StringIO()
    with open_session(ZenohSettings(listen=[endpoint])) as learner_side:
        learner_side.declare_queryable(keys.status, lambda query: query.reply(keys.status, refusal))
        launcher._watch(config, _FinishesAfter(4), [], Console(file=out, width=200))
    assert out.getvalue().count("the learner refused the status request") == 1
    assert "protocol_version: 3 != 4" in out.getvalue()


def test_in_a_log_the_progress_is_a_whole_line_per_iteration(endpoint):
    keys = Keys("default")
    answers = iter(range(100))

    def status(query) -> None:
        i = min(next(answers) // 2, 3)  # each iteration answered twice: said once
        reply = Status(
            run_id="default",
            task="pointmass",
            iteration=i,
            iterations=3,
            phase="global",
            done=False,
            jobs_pending=0,
            jobs_in_flight=1,
            jobs_done=i,
            live_workers=["w0"],
            last_success_rate=0.5,
        )
        query.reply(keys.status, encode(reply))

    config = small_config(f'worker_zenoh.connect=["{endpoint}"]')
    out = io.StringIO()  # not a terminal, as a launcher's output redirected to a file
    with open_session(ZenohSettings(listen=[endpoint])) as learner_side:
        learner_side.declare_queryable(keys.status, status)
        launcher._watch(config, _FinishesAfter(10), [], Console(file=out, width=40))
    lines = [line for line in out.getvalue().splitlines() if "iteration" in line]
    assert [line.split()[2] for line in lines] == ["0/3", "1/3", "2/3", "3/3"]
    assert all("success  50%" in line and "workers 1" in line for line in lines)


def test_a_diverging_run_is_said_by_status_and_by_the_progress_line():
    from services.summary import status_text

    st = Status(
        run_id="r",
        task="pointmass",
        iteration=4,
        iterations=7,
        phase="global",
        done=False,
        jobs_pending=0,
        jobs_in_flight=0,
        jobs_done=0,
        live_workers=[],
        warning="diverging: mean cost 1e+06",
    )
    assert "warning: diverging: mean cost 1e+06" in status_text(st)
    assert launcher._describe(st).endswith("DIVERGING")
    assert "DIVERGING" not in launcher._describe(st.model_copy(update={"warning": ""}))
