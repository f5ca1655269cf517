"""Audited rollouts: a worker that sends batches of the wrong noise (physically
consistent, so no plausibility check sees it) is caught by another worker's run of the
same job, settled by the learner's own run, quarantined, and its jobs redone."""

import threading

import numpy as np
import pytest

from services.audit import Audit, Audits, audit_id, audited_id, choose, same_batch
from services.inprocess import LocalLink, train_local
from services.learner import Learner
from tests.conftest import small_config
from workers.worker import Worker


class WrongNoise(Worker):
    """A test build of the worker with a fault: it rolls out every job with the next
    seed's noise, and submits it as the job's."""

    def _serve(self, job, stop):
        super()._serve(job.model_copy(update={"seed": job.seed + 1}), stop)


def _train(learner: Learner, workers: list[Worker]) -> None:
    stop = threading.Event()
    threads = [threading.Thread(target=w.run, args=(stop,)) for w in workers]
    for t in threads:
        t.start()
    try:
        learner.run(threading.Event())
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=60)


# Split: the liar's pieces of an instance are redone, the honest workers' pieces kept.
@pytest.mark.parametrize("split", [[], ["service.samples_per_job=3"]])
def test_a_worker_with_wrong_batches_is_quarantined_and_the_run_equals_a_clean_one(tmp_path, split):
    config = small_config("service.audit_fraction=1", *split)
    learner = Learner(config, tmp_path / "audited")
    key = learner.public_key
    pool = [Worker(LocalLink(learner, w), config.run_id, w, key) for w in ("w0", "w1")]
    pool.append(WrongNoise(LocalLink(learner, "liar"), config.run_id, "liar", key))
    _train(learner, pool)
    assert learner.algo.done
    assert learner.quarantined == {"liar"}
    assert learner.audits.refereed >= 1 and learner.audits.run >= 1
    assert "liar" in learner.status().quarantined
    clean, _ = train_local(small_config("service.audit_fraction=0"), tmp_path / "clean")
    assert learner.samples_total == clean.samples_total
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in clean.reports]
    ours, theirs = learner.algo.policy.to_arrays(), clean.algo.policy.to_arrays()
    for name in theirs:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)


def test_honest_workers_agree_with_each_other_and_with_the_learner(tmp_path):
    config = small_config("service.audit_fraction=1")
    learner = Learner(config, tmp_path)
    key = learner.public_key
    _train(learner, [Worker(LocalLink(learner, w), config.run_id, w, key) for w in ("a", "b")])
    assert learner.algo.done and learner.quarantined == set()
    assert learner.audits.run == 2 + 4 + 4  # a job each; each round's third instance halved
    assert learner.audits.refereed == 0


def test_a_lone_worker_is_audited_by_the_learner_itself(tmp_path):
    config = small_config("service.audit_fraction=1")
    learner = Learner(config, tmp_path)
    liar = WrongNoise(LocalLink(learner, "liar"), config.run_id, "liar", learner.public_key)
    stop = threading.Event()
    serving = threading.Thread(target=liar.run, args=(stop,))
    serving.start()
    try:
        while "liar" not in learner.quarantined:
            learner.step(timeout=0.1)
    finally:
        stop.set()
        serving.join(timeout=60)
    assert learner.audits.refereed == 1 and learner.audits.run == 0
    assert learner.samples_total == 0  # nothing of its was used


def test_the_audited_jobs_are_drawn_from_the_seed():
    jids = [f"it0:inst{i}" for i in range(1000)]
    drawn = choose(jids, 0.05, (0, 3, 0))
    assert drawn == choose(list(reversed(jids)), 0.05, (0, 3, 0))
    assert 20 < len(drawn) < 80 and drawn != choose(jids, 0.05, (0, 4, 0))
    assert choose(jids, 0.0, (0, 0, 0)) == set() and choose(jids, 1.0, (0, 0, 0)) == set(jids)
    assert audited_id(audit_id("it1:r1:inst2")) == "it1:r1:inst2" and audited_id("it1") is None


def test_batches_are_compared_bit_for_bit_and_an_audit_goes_to_another_worker():
    a = {"X": np.zeros((2, 3)), "success": np.zeros(2, bool)}
    assert same_batch(a, {k: v.copy() for k, v in a.items()})
    assert not same_batch(a, {"X": a["X"] + 1e-300, "success": a["success"]})
    assert not same_batch(a, {"X": np.zeros((3, 2)), "success": a["success"]})
    audits = Audits(lease_s=10)
    audits.hold(Audit("it0:inst0", b"job", "w0", None, a, queued_at=0.0))
    assert audits.lease("w0", 1.0) is None  # never its own batch's
    assert audits.lease("w1", 1.0) == b"job" and audits.lease("w2", 2.0) is None
    assert audits.lease("w2", 11.5) == b"job"  # w1's lease ran out
    assert audits.unattended(12.0, {"w0"}, wait_s=60) == []  # leased to w2
    audits.worker_lost("w2")
    assert [x.jid for x in audits.unattended(12.0, {"w0"}, wait_s=60)] == ["it0:inst0"]
    assert audits.unattended(12.0, {"w0", "w3"}, wait_s=60) == []  # w3 may take it


def test_the_learner_reruns_a_door_job_as_a_worker_does_at_any_fit_threads(tmp_path):
    # At 2 torch threads a door rollout differs from the same rollout at 1 (workers run
    # on 1): a referee at the learner's fit_threads would quarantine honest workers.
    import torch

    from pigps.driver import execute
    from proto.messages import JobRequest, RolloutJob
    from services.config import load_config
    from tests.conftest import ask
    from workers.demos import record_run_demos
    from workers.tasks import make_simulator
    from workers.wire import request_from_job

    config = load_config(
        overrides=[
            "task=door",
            "task_options.demos=2",
            "algorithm.init_iterations=0",
            "algorithm.after_init=global",
            "algorithm.iterations=1",
            "algorithm.instances_per_iteration=1",
            "algorithm.n_samples=10",
        ]
    )
    record_run_demos(config, tmp_path)
    learner = Learner(config, tmp_path)
    job = ask(learner, "jobs", JobRequest(run_id=config.run_id), (RolloutJob,))
    sim = make_simulator(config.task, config.task_options)
    request = request_from_job(job, sim.spec)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        honest = execute(sim, request, learner.algo.policy).to_arrays()
        torch.set_num_threads(2)
        at_two = execute(sim, request, learner.algo.policy).to_arrays()
        refereed = learner._rerun(job.job_id)
        assert torch.get_num_threads() == 2  # the learner's own setting is kept
    finally:
        torch.set_num_threads(threads)
    assert not same_batch(honest, at_two)  # what the referee must not do
    assert same_batch(honest, refereed)
