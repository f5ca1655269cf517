"""A stranger's client sends garbage to every key the learner serves, during training.

Everything is rejected with a counted reason, the learner stays up, and the run's
result equals that of an undisturbed in-process run with the same seeds.
"""

import logging
import os
import threading
import time

import msgpack
import numpy as np

from pigps.driver import execute, train_in_process
from pigps.mdgps import MDGPS
from proto.arrays import WireArray, pack_arrays
from proto.codec import encode
from proto.keys import Keys
from proto.messages import (
    ENDPOINTS,
    Ack,
    JobRelease,
    JobRequest,
    PolicyUpdate,
    RolloutJob,
    Status,
    StatusRequest,
    TrajectoryBatch,
)
from proto.session import open_session
from proto.settings import ZenohSettings
from proto.signing import Signer, Verifier
from proto.version import PROTOCOL_VERSION
from services.learner import Learner
from services.transport import LearnerServer
from tests.conftest import small_config
from tests.integration.conftest import train_over_zenoh
from workers.tasks import make_simulator
from workers.wire import request_from_job


def _batch(run_id: str, **override) -> bytes:
    rng = np.random.default_rng(0)
    fields = dict(
        run_id=run_id,
        job_id="it0:inst0",
        iteration=0,
        instance=0,
        X=WireArray.of(rng.normal(size=(8, 100, 4))),
        U=WireArray.of(rng.normal(size=(8, 100, 2))),
        O=WireArray.of(rng.normal(size=(8, 100, 6))),
        costs=WireArray.of(np.ones((8, 100))),
        success=WireArray.of(np.zeros(8, dtype=bool)),
    )
    fields.update(override)
    return encode(TrajectoryBatch(**fields))


def _garbage(run_id: str) -> list[tuple[str, bytes]]:
    valid = encode(JobRequest(run_id=run_id))
    nan = np.full((8, 100), np.nan)
    hostile = [
        os.urandom(256),
        valid[: len(valid) // 2],
        b"\x00" * (2 * 1024 * 1024),  # over the learner's decode limit below
        msgpack.packb(
            {"kind": "batch", "protocol_version": PROTOCOL_VERSION, "run_id": run_id, "x": 1}
        ),
        msgpack.packb({"kind": "rce", "payload": "__import__('os')"}),
        encode(JobRequest(run_id="another-run")),
        _batch(run_id, X=WireArray.of(np.zeros((8, 100, 5)))),
        _batch(run_id, U=WireArray.of(np.zeros((8, 100, 2), dtype=np.int64))),
        _batch(run_id, costs=WireArray.of(nan)),
        _batch(run_id, iteration=99, job_id="it99:inst0"),
        _batch(run_id, job_id="it0:inst77"),
        _batch(run_id, policy_version=42),
        _batch(run_id),  # well-formed, for a real job that was never leased to mallory
        encode(JobRelease(run_id=run_id, job_id="it0:inst77", iteration=0)),
    ]
    keys = list(ENDPOINTS)
    return [(k, h) for h in hostile for k in keys]


def test_hostile_client_is_rejected_and_changes_nothing(tmp_path, endpoint, caplog):
    # Short leases: the flooder's leased jobs are never run and must time out quickly.
    config = small_config(
        "service.max_message_mb=1", "service.lease_s=2", "task_options.step_delay_s=0.003"
    )
    learner = Learner(config, tmp_path)
    keys = Keys(config.run_id)
    garbage = _garbage(config.run_id)
    floods = []
    replies: list = []
    status_reply: list = []

    def attack() -> None:  # runs once the learner serves
        with open_session(ZenohSettings(connect=[endpoint])) as attacker:
            # While paused, iteration 0 cannot finish: its job ids stay current, so a
            # malformed batch is judged on its arrays, not waved off as stale.
            for endpoint_name, payload in garbage:
                key = keys.request_key(endpoint_name, "mallory")
                replies.extend(attacker.get(key, payload=payload, timeout=10.0))
            learner.paused = False
            flood = encode(JobRequest(run_id=config.run_id))
            # The flooder grabs a job before the workers start, so its lease must expire.
            flooder = keys.request_key("jobs", "flooder")
            floods.extend(attacker.get(flooder, payload=flood, timeout=10.0))
            workers_start.set()
            while learner.algo.iteration < 2 and len(floods) < 5000:
                # Grabs a job whenever one is free and never runs it: its lease must expire.
                floods.extend(attacker.get(flooder, payload=flood, timeout=10.0))
                time.sleep(0.002)
            replies.extend(floods)
            ask = encode(StatusRequest(run_id=config.run_id))
            status_reply.extend(attacker.get(keys.status, payload=ask, timeout=5))

    learner.paused = True
    workers_start = threading.Event()
    with caplog.at_level(logging.INFO, logger="pigps"):
        train_over_zenoh(
            learner,
            ZenohSettings(listen=[endpoint]),
            ZenohSettings(connect=[endpoint]),
            during=attack,
            workers_start=workers_start,
        )
    # Rejections are logged once per reason per 10 s: a few lines, not one per request.
    rejections = [r for r in caplog.records if r.getMessage().startswith("rejected")]
    assert len(rejections) < 5 * len(set(learner.rejected)), len(rejections)
    assert sum(len(r.getMessage()) for r in caplog.records) < 2**20

    assert learner.algo.done
    assert learner.requeued_total >= 1, "the flood overlapped training: its leases expired"
    assert status_reply and status_reply[0].ok is not None, "the learner stopped answering"
    assert len(replies) == len(garbage) + len(floods), "every request got exactly one reply"
    assert all(r.ok is not None for r in replies), "replies are answers, not transport errors"
    for reason in (
        "malformed",
        "oversized",
        "unknown_kind",
        "run_id",
        "schema",
        "unexpected_kind",
        "future_iteration",
        "unknown_job",
        "policy_version",
        "not_holder",  # its misshapen batches too: who sends is checked before what
    ):
        assert learner.rejected[reason] > 0, (reason, learner.rejected)
    # The stranger's noise changed nothing: same results as an undisturbed run.
    alg = config.algorithm
    task = config.task_definition()
    reference = MDGPS(alg, task.spec, task.fixed_instances, task.initial_controllers)
    expected = train_in_process(reference, make_simulator(config.task, {}))
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in expected]
    assert learner.samples_total == sum(r.samples for r in expected)


def test_forged_policies_on_the_policy_key_are_refused_and_training_goes_on(tmp_path, endpoint):
    """Through a router, as across hosts: a forger that reaches the workers' subscription.

    (Peers on loopback do not relay: a stranger connected to the learner alone never
    reaches the workers, which is not the case this test is about.)"""
    config = small_config()
    learner = Learner(config, tmp_path)
    poisoned = {k: v + 3 if ".bias" in k else v for k, v in learner.algo.policy.to_arrays().items()}
    impostor = Signer.generate(config.run_id)
    client = ZenohSettings(mode="client", connect=[endpoint])

    def forge() -> None:  # an unsigned and a wrongly signed copy of each version, +3 biases
        with open_session(client) as attacker:
            publisher = attacker.declare_publisher(Keys(config.run_id).policy)
            while not learner.algo.done:
                update = PolicyUpdate(
                    run_id=config.run_id,
                    policy_version=learner.algo.policy_version,
                    iteration=learner.algo.iteration,
                    arrays=pack_arrays(poisoned),
                )
                publisher.put(encode(update))
                publisher.put(impostor.seal(update))
                forging.set()  # the workers start once the forgeries flow
                time.sleep(0.005)

    forging = threading.Event()
    with open_session(ZenohSettings(mode="router", listen=[endpoint])):
        stats = train_over_zenoh(
            learner,
            client,
            client,
            during=forge,
            workers_start=forging,
        )
    assert sum(s.refused_policies for s in stats) > 0
    alg, task = config.algorithm, config.task_definition()
    reference = MDGPS(alg, task.spec, task.fixed_instances, task.initial_controllers)
    expected = train_in_process(reference, make_simulator(config.task, {}))
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in expected]


def test_well_formed_lies_over_zenoh_are_refused_and_the_learner_trains_on(tmp_path, endpoint):
    config = small_config()
    learner = Learner(config, tmp_path)
    keys = Keys(config.run_id)
    verifier = Verifier(learner.public_key)
    server = LearnerServer(learner, ZenohSettings(listen=[endpoint]))
    try:
        with open_session(ZenohSettings(connect=[endpoint])) as liar:

            def ask(endpoint_name: str, sender: str, message, expect):
                key = keys.request_key(endpoint_name, sender)
                reply = next(iter(liar.get(key, payload=encode(message), timeout=10.0)))
                return verifier.open(reply.ok.payload.to_bytes(), expect, config.run_id)

            job = ask("jobs", "w0", JobRequest(run_id=config.run_id), (RolloutJob,))
            release = JobRelease(run_id=config.run_id, job_id=job.job_id, iteration=0)
            assert ask("release", "mallory", release, (Ack,)).reason == "not_holder"
            batch = execute(
                make_simulator("pointmass", {}),
                request_from_job(job, learner.spec),
                learner.algo.policy,
            ).to_arrays()
            batch["U"] = np.full_like(batch["U"], 1e200)
            absurd = TrajectoryBatch(
                run_id=config.run_id,
                job_id=job.job_id,
                iteration=0,
                instance=job.instance,
                **{k: WireArray.of(v) for k, v in batch.items()},
            )
            ack = ask("results", "w0", absurd, (Ack,))
            assert ack.status == "rejected" and ack.reason.startswith("implausible_values")
            flood = encode(JobRequest(run_id=config.run_id))
            learner.paused = True  # the ghosts are answered 'wait': none holds a job
            for i in range(5000):
                list(liar.get(keys.request_key("jobs", f"ghost{i}"), payload=flood, timeout=10))
            status = ask("status", "", StatusRequest(run_id=config.run_id), (Status,))
            assert status.workers_total == 5001 and len(status.live_workers) == 4096
            assert ask("release", "w0", release, (Ack,)).status == "accepted"  # redone now
            learner.paused = False
    finally:
        server.close()
    train_over_zenoh(learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint]))
    assert learner.algo.done  # alive, and every job redone by honest workers
