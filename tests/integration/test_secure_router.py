"""Through `pigps router` with TLS, a password per worker and access rules (deploy/
configs and a `pigps credentials` bundle).

Certificates are made by the test (deploy/make-certs.sh), never committed.
"""

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from proto.codec import encode
from proto.keys import Keys
from proto.messages import Ack, JobRelease, JobRequest, RolloutJob
from proto.session import open_session
from proto.settings import ZenohSettings
from proto.signing import Verifier
from services.credentials import make_bundle
from services.learner import Learner
from services.transport import LearnerServer, query_status
from tests.conftest import free_endpoint, opened, small_config
from tests.integration.conftest import train_over_zenoh
from workers.transport import ZenohLink

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def _start_router(tls: str, config: Path, bundle: Path) -> subprocess.Popen:
    router = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "router",
            "--listen",
            tls,
            "--zenoh-config",
            str(config),
            "--credentials",
            str(bundle),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    port = int(tls.rsplit(":", 1)[1])
    deadline = time.monotonic() + 60
    while True:  # wait until the router accepts connections
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return router
        if router.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the router did not listen on {tls} (exit code {router.poll()})")
        time.sleep(0.1)


def _stop_router(router: subprocess.Popen) -> None:
    # A loaded host can take longer than 10 s to stop it; never leave it running.
    router.terminate()
    try:
        router.wait(timeout=10)
    except subprocess.TimeoutExpired:
        router.kill()
        router.wait()


@pytest.fixture
def secure(tmp_path, endpoint):
    certs = tmp_path / "certs"
    subprocess.run(
        ["bash", str(DEPLOY / "make-certs.sh"), str(certs), "127.0.0.1"],
        check=True,
        capture_output=True,
    )
    bundle = tmp_path / "creds"
    make_bundle(bundle, ["w0", "w1"])

    def localise(name: str) -> Path:
        path = tmp_path / name
        path.write_text((DEPLOY / name).read_text().replace('"certs/', f'"{certs}/'))
        return path

    tls = f"tls/127.0.0.1:{endpoint.rsplit(':', 1)[1]}"
    router_config = localise("router.json5")
    router = _start_router(tls, router_config, bundle)

    def client(user: str, credentials: Path | None = None, at: str = tls) -> ZenohSettings:
        """A client of the router logging in as `user` with the bundle's password."""
        file = "learner.json5" if user == "learner" else "worker.json5"
        name = f"{user}.json" if user in ("learner", "monitor") else f"worker-{user}.json"
        return ZenohSettings(
            mode="client",
            connect=[at],
            config_file=localise(file),
            credentials_file=credentials or bundle / name,
        )

    try:
        yield {"tls": tls, "client": client, "bundle": bundle, "router_config": router_config}
    finally:
        _stop_router(router)


def test_authorised_learner_and_workers_train_through_the_router(tmp_path, secure):
    config = small_config()
    learner = Learner(config, tmp_path / "run")
    train_over_zenoh(learner, secure["client"]("learner"), secure["client"])
    assert learner.algo.done and learner.samples_total == 8 * (2 + 3 + 3)


def test_client_without_credentials_cannot_connect(tmp_path, secure):
    bare = ZenohSettings(mode="client", connect=[secure["tls"]], config_file=None)
    with pytest.raises(zenoh.ZError):
        open_session(bare)
    wrong = tmp_path / "wrong.json"
    wrong.write_text('{"transport/auth/usrpwd": {"user": "w0", "password": "guess"}}')
    with pytest.raises(zenoh.ZError):
        open_session(secure["client"]("w0", credentials=wrong))


def test_worker_cannot_publish_a_policy(secure):
    received = []
    observer = open_session(secure["client"]("learner"))
    intruder = open_session(secure["client"]("w0"))
    try:
        observer.declare_subscriber("pigps/default/policy", lambda s: received.append(s))
        time.sleep(0.5)
        intruder.put("pigps/default/policy", b"a policy from a worker")
        observer.put("pigps/default/policy", b"the learner's policy")  # allowed: arrives
        deadline = time.monotonic() + 3
        while not received and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        intruder.close()
        observer.close()
    payloads = [s.payload.to_bytes() for s in received]
    assert payloads == [b"the learner's policy"]


def test_worker_a_s_credential_cannot_ask_or_submit_on_worker_b_s_keys(tmp_path, secure):
    config = small_config()
    learner = Learner(config, tmp_path / "run")
    senders: list[str | None] = []
    handle = learner.handle
    learner.handle = lambda endpoint, payload, sender=None: (
        senders.append(sender),
        handle(endpoint, payload, sender),
    )[1]
    server = LearnerServer(learner, secure["client"]("learner"))
    honest = ZenohLink(secure["client"]("w1"), config.run_id, "w1")
    mallory = open_session(secure["client"]("w0"))  # w0's credential, w1's keys
    try:
        asked = honest.request("jobs", encode(JobRequest(run_id=config.run_id)), 10)
        job = opened(learner, asked, (RolloutJob,))
        assert isinstance(job, RolloutJob) and senders == ["w1"]
        for endpoint in ("jobs", "results", "release", "hello"):
            replies = list(mallory.get(f"pigps/default/{endpoint}/w1", payload=b"x", timeout=2))
            assert replies == [], endpoint
        token = mallory.liveliness().declare_token("pigps/default/workers/w1")
        time.sleep(0.5)
        token.undeclare()
    finally:
        mallory.close()
        honest.close()
        server.close()
    assert senders == ["w1"]  # nothing sent with w0's credential reached the learner


def test_rotating_one_worker_s_password_leaves_the_others_alone(tmp_path, secure):
    bundle = secure["bundle"]
    old_w0 = (bundle / "worker-w0.json").read_bytes()
    old_w1 = (bundle / "worker-w1.json").read_bytes()
    make_bundle(bundle, [], rotate=["w0"])
    assert (bundle / "worker-w1.json").read_bytes() == old_w1
    assert (bundle / "worker-w0.json").read_bytes() != old_w0
    stale = tmp_path / "stale-w0.json"
    stale.write_bytes(old_w0)
    at = f"tls/127.0.0.1:{free_endpoint().rsplit(':', 1)[1]}"
    router = _start_router(at, secure["router_config"], bundle)  # restarted on the new file
    try:
        with pytest.raises(zenoh.ZError):
            open_session(secure["client"]("w0", credentials=stale, at=at))
        for user in ("w0", "w1"):
            open_session(secure["client"](user, at=at)).close()
    finally:
        _stop_router(router)


def test_a_worker_may_give_a_leased_job_back_through_the_router(tmp_path, secure):
    config = small_config()
    learner = Learner(config, tmp_path / "run")
    server = LearnerServer(learner, secure["client"]("learner"))
    link = ZenohLink(secure["client"]("w0"), config.run_id, "w0")
    try:
        request = JobRequest(run_id=config.run_id)
        job = opened(learner, link.request("jobs", encode(request), 10.0), (RolloutJob,))
        release = JobRelease(
            run_id=config.run_id,
            job_id=job.job_id,
            iteration=job.iteration,
            reason="test",
        )
        ack = opened(learner, link.request("release", encode(release), 10.0), (Ack,))
    finally:
        link.close()
        server.close()
    assert ack.status == "accepted" and learner.given_back == 1


def test_the_monitor_may_ask_for_status_only(tmp_path, secure):
    config = small_config()
    learner = Learner(config, tmp_path / "run")
    server = LearnerServer(learner, secure["client"]("learner"))
    monitor = open_session(secure["client"]("monitor"))
    try:
        status = query_status(monitor, Keys(config.run_id), 5.0, Verifier(learner.public_key))
        assert status is not None and status.task == "pointmass"
        asked = list(monitor.get("pigps/default/jobs/w0", payload=b"x", timeout=2))
        assert asked == []
    finally:
        monitor.close()
        server.close()
    assert learner.live_workers == set()
