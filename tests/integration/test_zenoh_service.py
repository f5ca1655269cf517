"""Learner and workers over real Zenoh sessions on loopback (no multicast, no router)."""

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from pigps.driver import train_in_process
from pigps.mdgps import MDGPS
from proto.codec import encode
from proto.keys import Keys
from proto.messages import ErrorReply
from proto.session import open_session
from proto.settings import ZenohSettings
from services.cli import app
from services.config import save_config
from services.learner import Learner
from services.transport import LearnerServer, StatusRefused, fetch_status
from tests.conftest import small_config
from tests.integration.conftest import train_over_zenoh

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _serve(learner, endpoint):
    return LearnerServer(learner, ZenohSettings(listen=[endpoint]))


@pytest.mark.parametrize("rounds,per_job", [(1, None), (2, None), (2, 3)])
def test_training_over_zenoh_equals_the_in_process_driver(tmp_path, endpoint, rounds, per_job):
    # Smoothed noise and damped covariances: both must reach the workers over the wire;
    # with two PI² rounds, so must the second round's residual controllers; split into
    # jobs of 3 samples (8 as 3, 3, 2), the pieces must make the whole.
    config = small_config(
        "algorithm.noise_smoothing=1.5",
        "algorithm.covariance_damping=2",
        f"algorithm.pi2_rounds={rounds}",
        *([f"service.samples_per_job={per_job}", "service.audit_fraction=0"] if per_job else []),
    )
    learner = Learner(config, tmp_path)
    stats = train_over_zenoh(
        learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint])
    )
    assert learner.algo.done
    assert all(s.jobs > 0 for s in stats), "both workers must have served jobs"
    # Init: 1 round of 2 instances. Then 3 instances a round: with samples_per_job=auto,
    # the default, the 2 workers (both live from iteration 1 on) halve the third.
    global_jobs = 3 * 3 if per_job else 2 + 2
    assert sum(s.jobs for s in stats) == (3 if per_job else 1) * 2 + rounds * 2 * global_jobs

    alg = config.algorithm
    task = config.task_definition()
    reference = MDGPS(alg, task.spec, task.fixed_instances, task.initial_controllers)
    from workers.tasks import make_simulator

    expected = train_in_process(reference, make_simulator(config.task, {}))
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in expected]
    assert [r.fit_final_loss for r in learner.reports] == [r.fit_final_loss for r in expected]
    ours, theirs = learner.algo.policy.to_arrays(), reference.policy.to_arrays()
    for name in theirs:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)


def _worker_process(config_path, worker_id, log, learner_key: str):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "worker",
            "--config",
            str(config_path),
            "--id",
            worker_id,
            "--learner-key",
            learner_key,
        ],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def test_sigkilled_worker_mid_iteration_loses_nothing_and_counts_once(tmp_path, endpoint):
    config = small_config(
        "task_options.step_delay_s=0.003",
        f'learner_zenoh.listen=["{endpoint}"]',
        f'worker_zenoh.connect=["{endpoint}"]',
        "service.lease_s=30",
    )
    config_path = save_config(config, tmp_path / "cfg")
    learner = Learner(config, tmp_path)
    server = _serve(learner, endpoint)
    stop = threading.Event()
    compute = threading.Thread(target=learner.run, args=(stop,))
    compute.start()
    log = (tmp_path / "workers.log").open("wb")
    victim = _worker_process(config_path, "victim", log, learner.public_key)
    survivor = _worker_process(config_path, "survivor", log, learner.public_key)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with learner._lock:
                leased = learner.board and any(
                    lease.worker == "victim" for lease in learner.board._leases.values()
                )
            if leased and learner.algo.iteration == 1:
                break
            time.sleep(0.01)
        else:
            pytest.fail("the victim never held a job in iteration 1")
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        compute.join(timeout=120)
        assert not compute.is_alive(), "training did not finish after the kill"
    finally:
        stop.set()
        survivor.wait(timeout=30)
        server.close()
    assert learner.algo.done
    # Every job exactly once: 2 fixed + 3 + 3 random instances of 8 samples.
    assert learner.samples_total == 8 * (2 + 3 + 3)
    assert [r.samples for r in learner.reports] == [16, 24, 24]
    assert survivor.returncode == 0
    # The victim's liveliness token vanished and its leased job was re-queued.
    assert "victim" not in learner.live_workers
    assert learner.requeued_total >= 1


def test_status_queryable_answers_a_separate_session(tmp_path, endpoint):
    config = small_config()
    learner = Learner(config, tmp_path)
    server = _serve(learner, endpoint)
    try:
        status = fetch_status(ZenohSettings(connect=[endpoint]), config.run_id, timeout=5.0)
    finally:
        server.close()
    assert status is not None and status.iteration == 0 and status.jobs_pending == 2


def test_pigps_train_as_a_user_runs_it(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "train",
            "pointmass",
            "--workers",
            "2",
            "--run-dir",
            str(run_dir),
            "--set",
            "algorithm.iterations=3",
            "--set",
            "algorithm.policy.steps=30",
            "--set",
            "algorithm.n_samples=8",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "training done" in proc.stderr
    pids = json.loads((run_dir / "processes.json").read_text())
    for pid in [pids["learner"], *pids["workers"]]:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert (run_dir / "config.json").exists()
    rows = (run_dir / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3
    assert json.loads((run_dir / "checkpoints" / "latest.json").read_text())["iteration"] == 3


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigterm_to_pigps_train_stops_the_learner_and_the_workers(tmp_path):
    # `kill PID` of a training in the background (or a closed terminal's SIGHUP) used to
    # end the launcher alone: its learner and workers kept running and holding the CPUs.
    run_dir = tmp_path / "run"
    children: list[int] = []
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "train",
            "pointmass",
            "--workers",
            "2",
            "--run-dir",
            str(run_dir),
            "--set",
            "algorithm.iterations=500",
            "--set",
            "algorithm.policy.steps=30",
            "--set",
            "algorithm.n_samples=8",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "metrics.csv").exists():  # the learner is training
            assert proc.poll() is None and time.monotonic() < deadline, "training never started"
            time.sleep(0.2)
        pids = json.loads((run_dir / "processes.json").read_text())
        children = [pids["learner"], *pids["workers"]]
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
        survivors = [pid for pid in children if _alive(pid)]
    finally:
        proc.kill()
        for pid in children:  # whatever outlived a failure
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "SIGTERM received: stopping the learner and the workers" in stderr
    assert survivors == []


def test_a_learner_that_refuses_the_status_request_says_why(endpoint):
    # What a learner of another protocol version answers: an error, not a Status.
    keys = Keys("default")
    refusal = encode(ErrorReply(run_id="default", reason="protocol_version: 3 != 4"))
    with open_session(ZenohSettings(listen=[endpoint])) as other:
        other.declare_queryable(keys.status, lambda query: query.reply(keys.status, refusal))
        with pytest.raises(StatusRefused, match="protocol_version"):
            fetch_status(ZenohSettings(connect=[endpoint]), "default", timeout=5.0)
        connect = f'worker_zenoh.connect=["{endpoint}"]'
        result = CliRunner().invoke(app, ["status", "--set", connect])
    assert result.exit_code == 1
    assert "refused the status request: protocol_version: 3 != 4" in result.output


def test_stale_sampling_runs_the_next_iteration_during_the_fit(tmp_path, endpoint):
    # Fits long enough (1,500 steps) that the workers finish the next iteration's jobs
    # during them: those batches sample the policy before the fit.
    config = small_config(
        "algorithm.stale_sampling=true",
        "algorithm.iterations=4",
        "algorithm.policy.steps=1500",
    )
    learner = Learner(config, tmp_path)
    train_over_zenoh(learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint]))
    assert learner.algo.done and not learner.rejected
    alg = config.algorithm
    assert learner.samples_total == alg.n_samples * (2 + 3 * alg.instances_per_iteration)
    with (tmp_path / "metrics.csv").open() as fh:
        stale = [int(float(r["stale_batches"])) for r in csv.DictReader(fh)]
    assert stale[0] == 0  # initialisation samples the local controllers
    assert sum(stale) > 0
    assert all(s <= alg.instances_per_iteration for s in stale)


def test_a_lease_is_answered_while_every_batch_thread_is_busy(tmp_path, endpoint):
    # Batches have their own queue and threads: a burst of them (here two, held in the
    # judge) never keeps a worker waiting for its next job.
    from proto.messages import JobRequest, NoJob, RolloutJob
    from proto.signing import Verifier
    from tests.conftest import ask
    from tests.services.test_learner import HeldJudge, rollout

    learner = Learner(small_config(), tmp_path)
    held = learner.judge.physics = HeldJudge(learner.judge.physics)
    server = _serve(learner, endpoint)
    client = open_session(ZenohSettings(connect=[endpoint]))
    keys, run = Keys(learner.config.run_id), learner.config.run_id
    uploads: list[threading.Thread] = []

    def ask_over_zenoh(name: str, message, worker: str, timeout: float) -> list[bytes]:
        key = keys.request_key(name, worker)
        replies = client.get(key, payload=encode(message), timeout=timeout)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    try:
        jobs = [ask(learner, "jobs", JobRequest(run_id=run), (RolloutJob,), w) for w in "ab"]
        uploads += [
            threading.Thread(target=ask_over_zenoh, args=("results", rollout(learner, j), w, 20))
            for j, w in zip(jobs, "ab", strict=True)
        ]
        for t in uploads:
            t.start()
        assert held.judging.wait(10)
        time.sleep(0.2)  # the other batch taken by the other thread, waiting at the judge
        started = time.monotonic()
        replies: list[bytes] = []
        while not replies and time.monotonic() - started < 5:
            replies = ask_over_zenoh("jobs", JobRequest(run_id=run), "c", 1.0)
        assert replies, "no lease answered while the batches were judged"
        reply = Verifier(learner.public_key).open(replies[0], (NoJob,), run)
        assert reply.reason == "wait"  # both jobs are out
    finally:
        held.release.set()
        for t in uploads:
            t.join(20)
        client.close()
        server.close()
    assert learner._inbox.qsize() == 2


def test_a_lease_is_answered_while_a_request_is_held_and_each_is_timed(tmp_path, endpoint):
    # Each endpoint has threads of its own: one slow request (here a status held in the
    # learner) does not keep the next worker from its job. Each request's time from its
    # taking to its reply is kept per endpoint.
    from proto.messages import JobRequest, RolloutJob, StatusRequest
    from proto.signing import Verifier

    learner = Learner(small_config(), tmp_path)
    held, release = threading.Event(), threading.Event()
    handle = learner.handle

    def slow_status(endpoint_name, payload, sender=None):
        if endpoint_name == "status":
            held.set()
            assert release.wait(10), "never released"
        return handle(endpoint_name, payload, sender)

    learner.handle = slow_status
    server = _serve(learner, endpoint)
    client = open_session(ZenohSettings(connect=[endpoint]))
    keys, run = Keys(learner.config.run_id), learner.config.run_id
    status = threading.Thread(
        target=lambda: list(client.get(keys.status, payload=encode(StatusRequest(run_id=run))))
    )
    try:
        status.start()
        assert held.wait(10)
        replies = client.get(
            keys.request_key("jobs", "w0"), payload=encode(JobRequest(run_id=run)), timeout=5
        )
        answers = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
        assert answers, "no lease answered while a status request was held"
        job = Verifier(learner.public_key).open(answers[0], (RolloutJob,), run)
        assert job.job_id.startswith("it0:")
    finally:
        release.set()
        status.join(10)
        client.close()
        server.close()
    times = {e: list(server.service_times[e]) for e in ("jobs", "status")}
    assert len(times["jobs"]) == 1 and len(times["status"]) == 1
    assert 0 < times["jobs"][0] < times["status"][0]  # the held one took longer


def test_a_full_batch_channel_drops_its_oldest_batch_and_never_blocks(
    tmp_path, endpoint, monkeypatch
):
    # The learner's queues are bounded: batches that find the channel full push out the
    # oldest waiting one, whose sender gets no reply (and sends again), and Zenoh's own
    # threads never wait; leases are answered throughout.
    import services.transport as transport
    from proto.messages import JobRequest, RolloutJob
    from tests.conftest import ask
    from tests.services.test_learner import HeldJudge, rollout

    monkeypatch.setattr(transport, "BATCHES_QUEUED", 2)
    learner = Learner(small_config(), tmp_path)
    held = learner.judge.physics = HeldJudge(learner.judge.physics)
    server = LearnerServer(learner, ZenohSettings(listen=[endpoint]), threads=1)
    client = open_session(ZenohSettings(connect=[endpoint]))
    keys, run = Keys(learner.config.run_id), learner.config.run_id
    answered: dict[int, int] = {}

    def send(i: int, payload: bytes) -> None:
        replies = client.get(keys.request_key("results", "a"), payload=payload, timeout=10)
        answered[i] = sum(r.ok is not None for r in replies)

    try:
        job = ask(learner, "jobs", JobRequest(run_id=run), (RolloutJob,), "a")
        batch = encode(rollout(learner, job))
        first = threading.Thread(target=send, args=(0, batch))
        first.start()
        assert held.judging.wait(10)  # the one batch thread is held in the judge
        later = []
        for i in range(1, 5):  # the same batch again: duplicates once the first counts
            later.append(threading.Thread(target=send, args=(i, batch)))
            later[-1].start()
            time.sleep(0.2)
        lease = client.get(
            keys.request_key("jobs", "b"), payload=encode(JobRequest(run_id=run)), timeout=5
        )
        assert any(r.ok is not None for r in lease), "no lease while the batches waited"
    finally:
        held.release.set()
        for t in [first, *later]:
            t.join(20)
        client.close()
        server.close()
    assert answered == {0: 1, 1: 0, 2: 0, 3: 1, 4: 1}  # the two oldest waiting were dropped
    assert learner._inbox.qsize() == 1  # counted once


def test_a_second_learner_of_the_same_run_refuses_to_serve_beside_the_first(
    tmp_path, endpoint, monkeypatch
):
    """Two learners of one run on one Zenoh network would lease its jobs twice and split
    its batches: the second sees the first's liveliness token and gives up after the
    grace period; once the first has closed, a new one serves at once."""
    import services.transport as transport
    from services.transport import LearnerAlreadyServing

    monkeypatch.setattr(transport, "LEASE_MARGIN_S", 0.0)
    config = small_config()
    first = _serve(Learner(config, tmp_path / "a"), endpoint)
    try:
        second = Learner(config, tmp_path / "b")
        started = time.monotonic()
        with pytest.raises(LearnerAlreadyServing, match=config.run_id):
            LearnerServer(second, ZenohSettings(connect=[endpoint], lease_ms=500))
        assert time.monotonic() - started >= 0.5  # a lease: in case the first had just died
        other_run = small_config().model_copy(update={"run_id": "another-run"})
        LearnerServer(Learner(other_run, tmp_path / "c"), ZenohSettings(connect=[endpoint])).close()
    finally:
        first.close()
    again = LearnerServer(Learner(config, tmp_path / "d"), ZenohSettings(listen=[endpoint]))
    again.close()


def test_of_two_learners_claiming_a_run_in_the_same_instant_one_serves(tmp_path, endpoint):
    """Both look before either's token is out, so both find the run free: each holds its
    token a moment and looks again, sees the other's, and the lower Zenoh id keeps it."""
    from services.transport import LearnerAlreadyServing

    config = small_config()
    # The network both join as the multi-host configs do: clients of a router.
    hub = open_session(ZenohSettings(mode="router", listen=[endpoint]))
    learners = [Learner(config, tmp_path / name) for name in "ab"]
    looked, outcomes = threading.Barrier(2), {}

    def claim(i: int) -> None:
        real = LearnerServer._learner_tokens

        def tokens(server):  # the first look of each waits for the other's
            found = real(server)
            if not getattr(server, "looked", False):
                server.looked = True
                looked.wait(10)
            return found

        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(LearnerServer, "_learner_tokens", tokens)
            try:
                settings = ZenohSettings(mode="client", connect=[endpoint])
                outcomes[i] = LearnerServer(learners[i], settings)
            except LearnerAlreadyServing as exc:
                outcomes[i] = exc

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(2)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        serving = [o for o in outcomes.values() if isinstance(o, LearnerServer)]
        refused = [o for o in outcomes.values() if isinstance(o, LearnerAlreadyServing)]
        assert len(serving) == 1 and len(refused) == 1, outcomes
        assert "in the same instant" in str(refused[0])
        winner = str(serving[0].session.info.zid())
        assert winner in str(refused[0])  # the refused one names the token that won
    finally:
        for o in outcomes.values():
            if isinstance(o, LearnerServer):
                o.close()
        hub.close()
