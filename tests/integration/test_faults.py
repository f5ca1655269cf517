"""Faults injected into real processes: a learner SIGKILLed and restarted, a worker frozen."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from safetensors.numpy import load_file

from proto.settings import ZenohSettings
from services.checkpoint import read_metrics
from services.config import save_config
from services.credentials import make_bundle
from services.learner import Learner
from services.transport import LearnerServer
from tests.conftest import small_config
from tests.integration.conftest import assert_like_an_undisturbed_run, kill_all, reference_run

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CLI = [sys.executable, "-m", "services.cli"]


def _spawn(args, log):
    return subprocess.Popen([*CLI, *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def _wait_for_port(endpoint: str, timeout: float = 60.0) -> None:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as probe:
            if probe.connect_ex((host, int(port))) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on {endpoint}")


def _latest_iteration(run_dir) -> int:
    pointer = run_dir / "checkpoints" / "latest.json"
    return json.loads(pointer.read_text())["iteration"] if pointer.exists() else 0


def test_learner_sigkilled_mid_iteration_resumes_and_matches_an_uninterrupted_run(
    tmp_path, endpoint
):
    config = small_config(
        "algorithm.iterations=4",
        "task_options.step_delay_s=0.002",
        f'learner_zenoh.listen=["{endpoint}"]',
        f'worker_zenoh.connect=["{endpoint}"]',
        "service.query_timeout_s=2",
    )
    run_dir = tmp_path / "run"
    cfg = save_config(config, tmp_path / "cfg")
    log = (tmp_path / "processes.log").open("wb")
    # Each worker with its own password, checked by the learner's own access rules.
    bundle = tmp_path / "credentials"
    make_bundle(bundle, ["w0", "w1"])
    secured = ["--credentials", str(bundle)]
    learner_args = ["learner", "--config", str(cfg), "--run-dir", str(run_dir), *secured]
    learner = _spawn(learner_args, log)
    workers = [
        _spawn(["worker", "--config", str(cfg), "--id", f"w{i}", *secured], log) for i in range(2)
    ]
    try:
        deadline = time.monotonic() + 120
        while _latest_iteration(run_dir) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _latest_iteration(run_dir) == 2, "training did not reach iteration 2"
        time.sleep(0.3)  # into iteration 2: some of its batches are in, none checkpointed
        learner.send_signal(signal.SIGKILL)
        learner.wait()
        restarted = _spawn(learner_args, log)
        assert restarted.wait(timeout=180) == 0
        for w in workers:  # the same worker processes carried on and heard "done"
            assert w.wait(timeout=60) == 0
    finally:
        for p in [learner, *workers]:
            if p.poll() is None:
                p.kill()
    reference, _ = reference_run(config)
    final = load_file(str(run_dir / "checkpoints" / "iter_0004.safetensors"))
    for name, value in reference.policy.to_arrays().items():
        np.testing.assert_array_equal(final[f"policy/{name}"], value, err_msg=name)
    rows = (run_dir / "metrics.csv").read_text().strip().splitlines()[1:]
    assert len(rows) == 4  # each iteration reported once, none twice after the restart


def test_frozen_worker_loses_its_lease_and_its_late_submit_is_a_duplicate(tmp_path, endpoint):
    config = small_config(
        "task_options.step_delay_s=0.01",  # a job takes ~1 s
        f'learner_zenoh.listen=["{endpoint}"]',
        f'worker_zenoh.connect=["{endpoint}"]',
        "service.lease_s=2.5",
        "service.query_timeout_s=2",
    )
    cfg = save_config(config, tmp_path / "cfg")
    learner = Learner(config, tmp_path)
    server = LearnerServer(learner, ZenohSettings(listen=[endpoint]))
    stop = threading.Event()
    compute = threading.Thread(target=learner.run, args=(stop,))
    log = (tmp_path / "workers.log").open("wb")
    key = ["--learner-key", learner.public_key]
    frozen = _spawn(["worker", "--config", str(cfg), "--id", "frozen", *key], log)
    other = _spawn(["worker", "--config", str(cfg), "--id", "other", *key], log)
    compute.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with learner._lock:
                holds = learner.board is not None and any(
                    lease.worker == "frozen" for lease in learner.board._leases.values()
                )
            if holds:
                break
            time.sleep(0.005)
        else:
            pytest.fail("the worker to freeze never held a job")
        time.sleep(0.2)  # well inside its ~1 s rollout: nothing submitted yet
        frozen.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + 60  # its lease (2.5 s) expires; the job is redone
        while learner.requeued_total < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        with learner._lock:
            leases = learner.board and {k: v.worker for k, v in learner.board._leases.items()}
        assert learner.requeued_total >= 1, f"iteration {learner.algo.iteration}, {leases}"
        time.sleep(1.0)
        frozen.send_signal(signal.SIGCONT)
        compute.join(timeout=120)
        assert not compute.is_alive()
        assert other.wait(timeout=60) == 0
        frozen.wait(timeout=60)
    finally:
        stop.set()
        for p in (frozen, other):
            if p.poll() is None:
                p.kill()
        server.close()
    _, reports = reference_run(config)
    assert learner.samples_total == sum(r.samples for r in reports)
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in reports]
    assert learner.duplicates >= 1, "the late submission must be acked as a duplicate"


def test_router_stopped_and_restarted_everyone_reconnects_nothing_double_counted(
    tmp_path, endpoint
):
    """A partition: the router between learner and workers dies and comes back."""
    config = small_config(
        "task_options.step_delay_s=0.004",
        f'learner_zenoh={{"mode": "client", "connect": ["{endpoint}"]}}',
        f'worker_zenoh={{"mode": "client", "connect": ["{endpoint}"]}}',
        "service.query_timeout_s=2",
        "service.lease_s=5",
    )
    cfg = save_config(config, tmp_path / "cfg")
    log = (tmp_path / "processes.log").open("wb")
    router_args = ["router", "--listen", endpoint]
    router = _spawn(router_args, log)
    _wait_for_port(endpoint)
    learner = Learner(config, tmp_path / "run")
    server = LearnerServer(learner, config.learner_zenoh)
    stop = threading.Event()
    compute = threading.Thread(target=learner.run, args=(stop,))
    key = ["--learner-key", learner.public_key]
    workers = [
        _spawn(["worker", "--config", str(cfg), "--id", f"w{i}", *key], log) for i in range(2)
    ]
    compute.start()
    try:
        deadline = time.monotonic() + 60
        while learner.algo.iteration < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        router.send_signal(signal.SIGKILL)  # the partition
        router.wait()
        time.sleep(2.0)
        router = _spawn(router_args, log)  # the network heals
        _wait_for_port(endpoint)
        compute.join(timeout=180)
        assert not compute.is_alive(), "the run did not recover from the partition"
        for w in workers:
            assert w.wait(timeout=60) == 0
    finally:
        stop.set()
        server.close()
        kill_all([router, *workers])
    assert_like_an_undisturbed_run(learner, config)


def test_slow_learner_never_gets_a_worker_link_closed(tmp_path, endpoint):
    """A fit far longer than the link lease: the workers keep asking, nobody is dropped."""
    lease_ms = 1000
    config = small_config(
        "algorithm.policy.steps=2500",  # 3-4 s per fit on this machine, 3x the lease
        f'learner_zenoh={{"listen": ["{endpoint}"], "lease_ms": {lease_ms}}}',
        f'worker_zenoh={{"connect": ["{endpoint}"], "lease_ms": {lease_ms}}}',
    )
    cfg = save_config(config, tmp_path / "cfg")
    learner = Learner(config, tmp_path / "run")
    departures = []
    left = learner.worker_left
    learner.worker_left = lambda worker: (
        departures.append((worker, learner.algo.done)),
        left(worker),
    )
    server = LearnerServer(learner, config.learner_zenoh)
    log = (tmp_path / "workers.log").open("wb")
    key = ["--learner-key", learner.public_key]
    workers = [
        _spawn(["worker", "--config", str(cfg), "--id", f"w{i}", *key], log) for i in range(2)
    ]
    stop = threading.Event()
    try:
        started = time.monotonic()
        learner.run(stop)
        elapsed = time.monotonic() - started
        for w in workers:
            assert w.wait(timeout=60) == 0
    finally:
        stop.set()
        server.close()
        for p in workers:
            if p.poll() is None:
                p.kill()
    fit_s = sum(float(row["fit_s"]) for row in read_metrics(tmp_path / "run"))
    assert fit_s > 3 * lease_ms / 1000, f"fits took only {fit_s:.1f} s of {elapsed:.1f} s"
    assert all(done for _, done in departures), f"a worker was dropped mid-run: {departures}"
    _, reports = reference_run(config)
    assert learner.samples_total == sum(r.samples for r in reports)
