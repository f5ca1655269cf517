"""Across hosts for real: learner, router and workers in network namespaces joined by
veth pairs (the loopback never carries the run), TLS and a password per worker, and a
partition made by taking the workers' link down for longer than a lease.

Needs root and `ip netns` (skipped otherwise). Traffic stays in 10.77.0.0/24 inside the
namespaces this test makes and removes.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from proto.settings import ZenohSettings
from services.config import save_config
from services.credentials import SIGNING_KEY, load_signer, make_bundle
from services.learner import Learner
from services.transport import LearnerServer
from tests.conftest import small_config
from tests.integration.conftest import assert_like_an_undisturbed_run, kill_all

ROOT = Path(__file__).resolve().parents[2]
ROUTER_IP, LEARNER_IP, WORKERS_IP = "10.77.0.1", "10.77.0.2", "10.77.0.3"
PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


def _netns_usable() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    probe = f"pgprobe{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
    except (subprocess.CalledProcessError, OSError):
        return False
    _ip("netns", "del", probe)
    return True


pytestmark = pytest.mark.skipif(not _netns_usable(), reason="needs root and ip netns")


class Hosts:
    """A router namespace with a bridge, the workers' namespace on it, and this process's
    own namespace (the learner's host) on it through a veth pair."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:5]
        self.router, self.workers = f"pgr{tag}", f"pgw{tag}"
        self.learner_link, self.workers_link = f"pgl{tag}", "pgw0"
        _ip("netns", "add", self.router)
        _ip("netns", "add", self.workers)
        r = ["-n", self.router]
        _ip(*r, "link", "add", "br0", "type", "bridge")
        _ip(*r, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        _ip(*r, "link", "set", "br0", "up")
        _ip(
            "link",
            "add",
            self.learner_link,
            "type",
            "veth",
            "peer",
            "name",
            "l0",
            "netns",
            self.router,
        )
        _ip("addr", "add", f"{LEARNER_IP}/24", "dev", self.learner_link)
        _ip("link", "set", self.learner_link, "up")
        w = ["-n", self.workers]
        _ip(
            *w,
            "link",
            "add",
            self.workers_link,
            "type",
            "veth",
            "peer",
            "name",
            "w0",
            "netns",
            self.router,
        )
        _ip(*w, "addr", "add", f"{WORKERS_IP}/24", "dev", self.workers_link)
        _ip(*w, "link", "set", self.workers_link, "up")
        for port in ("l0", "w0"):
            _ip(*r, "link", "set", port, "master", "br0")
            _ip(*r, "link", "set", port, "up")

    def spawn(self, namespace: str, args: list[str], log) -> subprocess.Popen:
        command = ["ip", "netns", "exec", namespace, sys.executable, "-m", "services.cli", *args]
        return subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)

    def workers_link_up(self, up: bool) -> None:
        _ip("-n", self.workers, "link", "set", self.workers_link, "up" if up else "down")

    def remove(self) -> None:
        for ns in (self.router, self.workers):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "link", "del", self.learner_link], capture_output=True)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    made = Hosts()
    try:
        yield made
    finally:
        made.remove()


def _wait_for_router(router: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as probe:  # from the learner's host, over the veth
            probe.settimeout(1.0)
            if probe.connect_ex((ROUTER_IP, PORT)) == 0:
                return
        if router.poll() is not None:
            break
        time.sleep(0.2)
    pytest.fail(f"the router did not listen on {ROUTER_IP}:{PORT} (exit {router.poll()})")


def test_a_partition_across_namespaces_loses_and_double_counts_nothing(tmp_path, hosts):
    certs, bundle = tmp_path / "certs", tmp_path / "creds"
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-certs.sh"), str(certs), ROUTER_IP],
        check=True,
        capture_output=True,
    )
    make_bundle(bundle, ["w0", "w1"])

    def localise(name: str) -> Path:
        path = tmp_path / name
        text = (ROOT / "deploy" / name).read_text()
        path.write_text(text.replace('"certs/', f'"{certs}/'))
        return path

    tls = f"tls/{ROUTER_IP}:{PORT}"
    learner_json5, worker_json5 = localise("learner.json5"), localise("worker.json5")
    config = small_config(
        "task_options.step_delay_s=0.004",
        f'learner_zenoh={{"mode": "client", "connect": ["{tls}"], '
        f'"config_file": "{learner_json5}"}}',
        f'worker_zenoh={{"mode": "client", "connect": ["{tls}"], "config_file": "{worker_json5}"}}',
        # Loose enough for a loaded 2-core host: at 2 s and 3 s, replies through the TLS
        # router came late under a full suite and the leases kept expiring.
        "service.query_timeout_s=4",
        "service.lease_s=6",
    )
    cfg = save_config(config, tmp_path / "cfg")
    log = (tmp_path / "processes.log").open("wb")
    listen = ["--listen", f"tls/0.0.0.0:{PORT}", "--zenoh-config", str(localise("router.json5"))]
    router = hosts.spawn(hosts.router, ["router", *listen, "--credentials", str(bundle)], log)
    _wait_for_router(router)
    learner = Learner(
        config, tmp_path / "run", signer=load_signer(bundle / SIGNING_KEY, config.run_id)
    )
    settings = config.learner_zenoh.model_copy(update={"credentials_file": bundle / "learner.json"})
    assert isinstance(settings, ZenohSettings) and settings.connect == [tls]
    server = LearnerServer(learner, settings)
    stop = threading.Event()
    compute = threading.Thread(target=learner.run, args=(stop,))
    workers = [
        hosts.spawn(
            hosts.workers,
            ["worker", "--config", str(cfg), "--id", f"w{i}", "--credentials", str(bundle)],
            log,
        )
        for i in range(2)
    ]
    compute.start()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (
            learner.algo.iteration >= 1 and learner.board is not None and learner.board.in_flight
        ):
            time.sleep(0.01)
        assert learner.algo.iteration >= 1, "the run never got going across the namespaces"
        hosts.workers_link_up(False)  # the partition, for longer than a lease
        time.sleep(2 * config.service.lease_s)
        hosts.workers_link_up(True)
        compute.join(timeout=240)
        assert not compute.is_alive(), "the run did not recover from the partition"
        for w in workers:
            assert w.wait(timeout=60) == 0
    finally:
        stop.set()
        server.close()
        kill_all([router, *workers])
    assert learner.requeued_total >= 1  # the workers' leases ran out while cut off
    assert_like_an_undisturbed_run(learner, config)
    assert learner.rejected == {}
