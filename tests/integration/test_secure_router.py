"""Through `pigps router` with TLS, user/password and access control (deploy/ configs).

Certificates are made by the test (deploy/make-certs.sh), never committed.
"""

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from proto.codec import decode, encode
from proto.messages import Ack, JobRelease, JobRequest, RolloutJob
from proto.session import open_session
from proto.settings import ZenohSettings
from services.learner import Learner
from services.transport import LearnerServer
from tests.conftest import small_config
from tests.integration.conftest import train_over_zenoh
from workers.transport import ZenohLink

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


@pytest.fixture
def secure(tmp_path, endpoint):
    certs = tmp_path / "certs"
    subprocess.run(
        ["bash", str(DEPLOY / "make-certs.sh"), str(certs), "127.0.0.1"],
        check=True,
        capture_output=True,
    )
    (tmp_path / "credentials.txt").write_text("learner:pw-learner\nworker:pw-worker\n")

    def localise(name: str, password: str | None = None) -> Path:
        text = (DEPLOY / name).read_text().replace('"certs/', f'"{certs}/')
        text = text.replace('"credentials.txt"', f'"{tmp_path / "credentials.txt"}"')
        if password is not None:
            text = text.replace('"change-me-learner"', f'"{password}"')
            text = text.replace('"change-me-worker"', f'"{password}"')
        path = tmp_path / name
        path.write_text(text)
        return path

    port = endpoint.rsplit(":", 1)[1]
    tls = f"tls/127.0.0.1:{port}"
    router = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "router",
            "--listen",
            tls,
            "--zenoh-config",
            str(localise("router.json5")),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )

    def client(name: str, password: str) -> ZenohSettings:
        return ZenohSettings(mode="client", connect=[tls], config_file=localise(name, password))

    try:
        deadline = time.monotonic() + 60
        while True:  # wait until the router accepts connections
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", int(port))) == 0:
                    break
            if router.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the router did not listen on {tls} (exit code {router.poll()})")
            time.sleep(0.1)
        yield {"tls": tls, "client": client}
    finally:
        # A loaded host can take longer than 10 s to stop it; never leave it running.
        router.terminate()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()


def test_authorised_learner_and_workers_train_through_the_router(tmp_path, secure):
    config = small_config()
    learner = Learner(config, tmp_path / "run")
    train_over_zenoh(
        learner,
        secure["client"]("learner.json5", "pw-learner"),
        secure["client"]("worker.json5", "pw-worker"),
    )
    assert learner.algo.done and learner.samples_total == 8 * (2 + 3 + 3)


def test_client_without_credentials_cannot_connect(secure):
    bare = ZenohSettings(mode="client", connect=[secure["tls"]], config_file=None)
    with pytest.raises(zenoh.ZError):
        open_session(bare)
    with pytest.raises(zenoh.ZError):
        open_session(secure["client"]("worker.json5", "wrong-password"))


def test_worker_cannot_publish_a_policy(secure):
    received = []
    observer = open_session(secure["client"]("learner.json5", "pw-learner"))
    intruder = open_session(secure["client"]("worker.json5", "pw-worker"))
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


def test_a_worker_may_give_a_leased_job_back_through_the_router(tmp_path, secure):
    config = small_config()
    learner = Learner(config, tmp_path / "run")
    server = LearnerServer(learner, secure["client"]("learner.json5", "pw-learner"))
    link = ZenohLink(secure["client"]("worker.json5", "pw-worker"), config.run_id, "w0")
    try:
        request = JobRequest(run_id=config.run_id, worker_id="w0")
        job = decode(link.request("jobs", encode(request), 10.0), (RolloutJob,), config.run_id)
        release = JobRelease(
            run_id=config.run_id,
            worker_id="w0",
            job_id=job.job_id,
            iteration=job.iteration,
            reason="test",
        )
        ack = decode(link.request("release", encode(release), 10.0), (Ack,), config.run_id)
    finally:
        link.close()
        server.close()
    assert ack.status == "accepted" and learner.given_back == 1
