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


def test_one_learner_process_a_run_directory(tmp_path, endpoint):
    """A second learner on a run directory in use would resume from the same checkpoint
    and write over the first's files: it stops at once with the reason, and the
    directory is free again once its learner has ended."""
    import pytest
    from filelock import FileLock
    from typer.testing import CliRunner

    from proto.settings import ZenohSettings
    from services.cli import app
    from services.config import save_config
    from services.rundir import LOCK, RunDirInUse
    from services.serve import serve_learner

    config = small_config().model_copy(update={"learner_zenoh": ZenohSettings(listen=[endpoint])})
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    held = FileLock(run_dir / LOCK, timeout=0)
    held.acquire()  # as another learner process would hold it
    try:
        with pytest.raises(RunDirInUse, match="in use by another learner"):
            serve_learner(config, run_dir, threading.Event())
        assert not (run_dir / "config.json").exists()  # nothing of the run touched
        config_file = save_config(config, tmp_path / "by-hand")
        result = CliRunner().invoke(
            app,
            ["learner", "--config", str(config_file), "--run-dir", str(run_dir), "--no-log-file"],
        )
        assert result.exit_code == 1 and "in use by another learner" in result.output
        # `pigps train` on it neither: before its launcher writes a config or credentials
        result = CliRunner().invoke(app, ["train", "pointmass", "--run-dir", str(run_dir)])
        assert result.exit_code == 1 and "in use by another learner" in result.output
        assert sorted(p.name for p in run_dir.iterdir()) == [LOCK]
    finally:
        held.release()
    stop = threading.Event()
    stop.set()  # serve, and stop at once
    serve_learner(config, run_dir, stop)
    again = FileLock(run_dir / LOCK, timeout=0)
    again.acquire()  # released when its learner ended
    again.release()
