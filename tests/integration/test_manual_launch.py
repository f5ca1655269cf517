"""Starting a run by hand, as the README's recipe does, gives the run `pigps train` gives.

The recipe: a minimal run.toml (task and run id), `pigps credentials` for two workers,
`pigps learner`, two `pigps worker` processes and `pigps status`, each a process of its
own over Zenoh, each logging in with its own credentials. The file here also
names the endpoints (a free port: the suite may share the machine) and fewer
iterations, so that the test is short; `pigps train pointmass` gets the same file.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from services.checkpoint import load_latest
from services.config import load_config
from services.inprocess import LocalLink
from services.learner import Learner
from workers.worker import Worker

ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "services.cli"]


def _run_toml(path: Path, endpoint: str) -> Path:
    path.write_text(
        'task = "pointmass"\n'
        'run_id = "manual1"\n'
        "[algorithm]\n"
        "iterations = 4\n"
        f'[learner_zenoh]\nlisten = ["{endpoint}"]\n'
        f'[worker_zenoh]\nconnect = ["{endpoint}"]\n'
    )
    return path


def test_the_manual_recipe_ends_with_the_checkpoint_of_pigps_train(tmp_path, endpoint):
    config = _run_toml(tmp_path / "run.toml", endpoint)
    manual = tmp_path / "manual"
    creds = tmp_path / "creds"
    made = subprocess.run(
        [*CLI, "credentials", str(creds), "--workers", "w1,w2"], cwd=ROOT, capture_output=True
    )
    assert made.returncode == 0, made.stderr
    secured = ["--credentials", str(creds)]
    learner = subprocess.Popen(
        [*CLI, "learner", "--config", str(config), "--run-dir", str(manual), *secured],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    workers = [
        subprocess.Popen(
            [*CLI, "worker", "--config", str(config), "--id", f"w{i}", *secured],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in (1, 2)
    ]
    try:
        status = None
        for _ in range(60):  # until the learner answers (it may already be done)
            status = subprocess.run(
                [*CLI, "status", "--config", str(config), "--timeout", "2", *secured],
                cwd=ROOT,
                capture_output=True,
                text=True,
            )
            if status.returncode == 0 or learner.poll() is not None:
                break
            time.sleep(0.5)
        log, _ = learner.communicate(timeout=300)
        worker_logs = [w.communicate(timeout=60)[1] for w in workers]
    finally:
        for p in [learner, *workers]:
            p.kill()
    assert learner.returncode == 0, log[-3000:]
    assert "resolved configuration" in log and '"n_samples":20' in log  # the preset's
    assert status is not None
    if status.returncode == 0:
        assert "run manual1 (pointmass)" in status.stdout
    assert all(w.returncode == 0 for w in workers), worker_logs

    trained = tmp_path / "trained"
    args = ["train", "pointmass", "-w", "2", "-c", str(config), "--run-dir", str(trained)]
    train = subprocess.run(
        [*CLI, *args, "--no-evaluate"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert train.returncode == 0, train.stderr[-3000:]
    by_hand, by_train = load_latest(manual), load_latest(trained)
    assert by_hand is not None and by_train is not None
    assert sorted(by_hand) == sorted(by_train)
    for name, array in by_train.items():
        np.testing.assert_array_equal(by_hand[name], array, err_msg=name)


def test_a_worker_whose_file_names_another_task_says_so_and_serves_the_learner_s(tmp_path, caplog):
    config = load_config(overrides=["algorithm.iterations=1", "algorithm.init_iterations=1"])
    learner = Learner(config, tmp_path)
    link = LocalLink(learner, "w0")
    worker = Worker(link, config.run_id, "w0", learner.public_key, expected_task="door")
    with caplog.at_level(logging.WARNING, logger="pigps.worker"):
        info = worker.connect(threading.Event())
    assert info is not None and info.task == "pointmass"
    assert worker.sim.spec.name == "pointmass"
    assert "this worker's config names task 'door'" in caplog.text


def test_a_worker_builds_its_configs_simulator_before_the_learner_answers(tmp_path):
    config = load_config(overrides=["algorithm.iterations=1", "algorithm.init_iterations=1"])
    learner = Learner(config, tmp_path)
    options = config.task_options.model_dump()

    def connected(task: str, opts: dict) -> Worker:
        worker = Worker(
            LocalLink(learner, "w0"),
            config.run_id,
            "w0",
            learner.public_key,
            expected_task=task,
            expected_options=opts,
        )
        built = []
        original = worker._prebuild
        worker._prebuild = lambda: built.append(original()) or built[0]
        assert worker.connect(threading.Event()) is not None
        worker.built = built[0]
        return worker

    same = connected("pointmass", options)
    assert same.built is not None and same.sim is same.built[2]  # kept: the run's own
    other = connected("pointmass", {**options, "fixed_instances": options["fixed_instances"] + 1})
    assert other.built is not None and other.sim is not other.built[2]  # the learner's wins
    assert other.sim.spec.name == "pointmass"
