"""The learner's handlers, fed bytes directly: acks, idempotence, hostile input."""

import threading
import time

import msgpack
import numpy as np
import pytest

from pigps.driver import execute
from proto.arrays import WireArray
from proto.codec import encode
from proto.messages import (
    Ack,
    ErrorReply,
    JobRelease,
    JobRequest,
    NoJob,
    PolicyRequest,
    PolicyUpdate,
    RolloutJob,
    RunInfo,
    Status,
    StatusRequest,
    TrajectoryBatch,
    WorkerHello,
)
from services.checkpoint import read_instances, read_metrics
from services.config import load_config
from services.inprocess import LocalLink, train_local
from services.learner import Learner
from services.presets import preset
from services.summary import status_text
from tests.conftest import ask, opened, small_config
from workers.tasks import make_simulator
from workers.wire import request_from_job
from workers.worker import Worker

RUN = "default"


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


@pytest.fixture
def learner(tmp_path):
    return Learner(small_config(), tmp_path, clock=Clock())


def lease(learner, worker="w0") -> RolloutJob:
    job = ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob), worker)
    assert isinstance(job, RolloutJob)
    return job


def rollout(learner, job: RolloutJob, **override) -> TrajectoryBatch:
    batch = execute(
        make_simulator("pointmass", {}), request_from_job(job, learner.spec), learner.algo.policy
    )
    arrays = {k: WireArray.of(v) for k, v in batch.to_arrays().items()}
    fields = dict(
        run_id=RUN,
        policy_version=job.policy_version,
        job_id=job.job_id,
        iteration=job.iteration,
        instance=job.instance,
        **arrays,
    )
    fields.update(override)
    return TrajectoryBatch(**fields)


def submit(learner, batch, worker="w0") -> Ack:
    return ask(learner, "results", batch, (Ack,), worker)


def test_hello_policy_and_status(learner):
    info = ask(learner, "hello", WorkerHello(run_id=RUN), (RunInfo,))
    assert (info.task, info.T, info.dX, info.dU, info.dO) == ("pointmass", 100, 4, 2, 6)
    pol = ask(learner, "policy", PolicyRequest(run_id=RUN), (PolicyUpdate,))
    assert pol.policy_version == 0 and "cov" in pol.arrays
    st = ask(learner, "status", StatusRequest(run_id=RUN), (Status,))
    assert st.iteration == 0 and st.jobs_pending == 2 and not st.done


def test_submit_is_acked_once_and_duplicates_are_not_counted(learner):
    job = lease(learner)
    batch = rollout(learner, job)
    assert submit(learner, batch).status == "accepted"
    assert submit(learner, batch).status == "duplicate"
    assert learner._inbox.qsize() == 1


def test_expired_lease_is_redone_and_the_late_submit_is_a_duplicate(learner):
    first = lease(learner, "slow")
    learner.clock.now += learner.config.service.lease_s / 2
    lease(learner, "other")
    learner.clock.now += learner.config.service.lease_s / 2 + 1
    learner.step(timeout=0.0)  # expires leases
    again = lease(learner, "fast")
    assert again.job_id == first.job_id
    assert submit(learner, rollout(learner, again), "fast").status == "accepted"
    assert submit(learner, rollout(learner, first), "slow").status == "duplicate"
    assert submit(learner, rollout(learner, first), "other").reason.startswith("not_holder")


def test_an_instance_split_into_jobs_is_pi2_stepped_once_all_its_pieces_are_in(tmp_path):
    learner = Learner(
        small_config("service.samples_per_job=3", "service.audit_fraction=0"), tmp_path, Clock()
    )
    jobs = [lease(learner, f"w{i}") for i in range(6)]  # 2 instances x 8 samples as 3, 3, 2
    assert [(j.instance, j.first_sample, j.n_samples, j.whole_samples) for j in jobs] == [
        (i, f, n, 8) for i in (0, 1) for f, n in ((0, 3), (3, 3), (6, 2))
    ]
    assert jobs[1].job_id == "it0:inst0:s3"
    for i, job in reversed(list(enumerate(jobs[:3]))):  # in any order
        assert submit(learner, rollout(learner, job), f"w{i}").status == "accepted"
        learner.step(timeout=0.0)
        assert learner.samples_total == (8 if i == 0 else 0)
    ((_, update),) = learner.algo.updates
    assert update.instance == 0
    whole = execute(
        make_simulator("pointmass", {}),
        request_from_job(lease(Learner(small_config(), tmp_path / "whole"), "w0"), learner.spec),
        learner.algo.policy,
    )
    assert update.mean_cost == pytest.approx(whole.costs.sum(1).mean(), rel=0)


def test_a_piece_whose_lease_ran_out_is_redone_and_its_instance_counted_once(tmp_path):
    learner = Learner(
        small_config("service.samples_per_job=3", "service.audit_fraction=0"), tmp_path, Clock()
    )
    slow, *rest = (lease(learner, w) for w in ("slow", "w1", "w2"))  # inst0: s0, s3, s6
    whole = slow.model_copy(update={"n_samples": 8, "whole_samples": 0})  # all 8 samples
    assert submit(learner, rollout(learner, whole), "slow").reason.startswith("bad_arrays")
    for job, worker in zip(rest, ("w1", "w2"), strict=True):
        assert submit(learner, rollout(learner, job), worker).status == "accepted"
        learner.step(timeout=0.0)
    assert learner.samples_total == 0  # s0 is still out
    learner.clock.now += learner.config.service.lease_s + 1
    learner.step(timeout=0.0)  # expires its lease
    again = lease(learner, "fast")
    assert again.job_id == slow.job_id == "it0:inst0:s0"
    assert submit(learner, rollout(learner, again), "fast").status == "accepted"
    learner.step(timeout=0.0)
    assert learner.samples_total == 8
    assert submit(learner, rollout(learner, slow), "slow").status == "duplicate"
    learner.step(timeout=0.0)
    assert learner.samples_total == 8 and len(learner.algo.updates) == 1


def test_split_jobs_train_exactly_as_whole_ones(tmp_path):
    whole, _ = train_local(small_config("service.samples_per_job=null"), tmp_path / "whole")
    split, stats = train_local(small_config("service.samples_per_job=3"), tmp_path / "split")
    assert split.algo.done and split.samples_total == whole.samples_total
    assert sum(s.jobs for s in stats) == 3 * (2 + 3 + 3) + split.audits.run
    assert [r.mean_cost for r in split.reports] == [r.mean_cost for r in whole.reports]
    assert read_instances(tmp_path / "split") == read_instances(tmp_path / "whole")
    ours, theirs = split.algo.policy.to_arrays(), whole.algo.policy.to_arrays()
    for name in theirs:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)


def test_auto_split_gives_each_live_worker_a_job_and_changes_no_number(tmp_path):
    # 6 workers for 3 instances of 8 samples: pieces of 4; iteration 0's 2 instances in
    # pieces of 3, 3, 2 (it opens before any worker asks, and is laid out again once they
    # have, before its first lease).
    config = small_config("service.audit_fraction=0")  # samples_per_job=auto, the default

    def train(run_dir, workers: int) -> tuple[Learner, int]:
        learner, stats = train_local(config, run_dir, workers, all_live_first=True)
        return learner, sum(s.jobs for s in stats)

    split, jobs = train(tmp_path / "auto", 6)
    assert jobs == 2 * 3 + 2 * 3 + 2 * 3
    never = small_config("service.audit_fraction=0", "service.samples_per_job=null")
    whole, _ = train_local(never, tmp_path / "whole", 6)
    assert [r.mean_cost for r in split.reports] == [r.mean_cost for r in whole.reports]
    assert train(tmp_path / "few", 5)[1] == 2 * 2 + 3 + 3  # 5 // 3: one job per instance
    # 3 instances on 2 workers: one whole job each, the third instance halved.
    halved, jobs = train(tmp_path / "two", 2)
    assert jobs == 2 + 4 + 4
    assert [r.mean_cost for r in halved.reports] == [r.mean_cost for r in whole.reports]
    ours, theirs = halved.algo.policy.to_arrays(), whole.algo.policy.to_arrays()
    for name in theirs:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)


def test_an_instance_no_worker_has_taken_is_laid_out_again_when_a_worker_joins(tmp_path):
    learner = Learner(small_config("service.audit_fraction=0"), tmp_path, Clock())
    for job in [lease(learner, "w0") for _ in range(2)]:  # iteration 0: w0 alone
        assert submit(learner, rollout(learner, job)).status == "accepted"
    while learner.algo.iteration == 0:
        learner.step(timeout=0.1)
    first = lease(learner, "w0")  # iteration 1 opened for w0 alone: 3 whole jobs
    assert first.job_id == "it1:inst0"
    # w1 asks: of the instances nobody has taken, the last is halved for the 2 workers.
    jobs = [first, lease(learner, "w1"), lease(learner, "w0"), lease(learner, "w1")]
    assert [j.job_id for j in jobs] == ["it1:inst0", "it1:inst1", "it1:inst2:s0", "it1:inst2:s4"]
    for job, worker in zip(jobs, ("w0", "w1", "w0", "w1"), strict=True):
        assert submit(learner, rollout(learner, job), worker).status == "accepted"
    while learner.algo.iteration == 1:
        learner.step(timeout=0.1)
    assert learner.reports[1].samples == 3 * 8


def give_back(learner, job: RolloutJob, worker="w0", **override) -> Ack:
    fields = dict(
        run_id=RUN,
        job_id=job.job_id,
        iteration=job.iteration,
        reason="policy unavailable",
    )
    fields.update(override)
    return ask(learner, "release", JobRelease(**fields), (Ack,), worker)


def test_a_job_given_back_is_leased_again_at_once_and_only_by_its_holder(learner):
    first = lease(learner, "w0")
    second = lease(learner, "w1")
    assert give_back(learner, first, "w1").reason == "not_holder"  # never w1's lease
    no_job = ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob))
    assert isinstance(no_job, NoJob)  # both jobs still leased
    assert give_back(learner, first, "w0").status == "accepted"
    assert give_back(learner, first, "w0").status == "duplicate"  # queued again, not leased
    again = lease(learner, "w2")  # long before the lease would have run out
    assert again.job_id == first.job_id
    assert learner.given_back == 1 and learner.requeued_total == 1
    assert submit(learner, rollout(learner, second), "w1").status == "accepted"
    assert give_back(learner, second, "w1").status == "duplicate"  # done
    assert give_back(learner, first, "w2", iteration=3).reason == "future_iteration"
    assert give_back(learner, first, "w2", job_id="it0:inst99").reason == "unknown_job"
    assert learner.rejected["unknown_job"] == 1 and learner.rejected["future_iteration"] == 1
    assert learner.rejected["not_holder"] == 1


def test_flood_of_job_requests_gets_wait_once_all_are_leased(learner):
    replies = [
        ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob), f"w{i}")
        for i in range(200)
    ]
    assert sum(isinstance(r, RolloutJob) for r in replies) == 2
    assert all(r.reason == "wait" for r in replies if isinstance(r, NoJob))
    # Idle workers are told to pause longer as their number grows: the learner hears
    # about idle_polls_per_s (100) requests a second from all of them, 1 s at most.
    waits = [r.retry_after_s for r in replies if isinstance(r, NoJob)]
    assert waits[0] == 0.05 and waits == sorted(waits)
    assert waits[47] == 0.5 and waits[-1] == 1.0  # 50 ids had asked by then; 200


@pytest.mark.parametrize(
    ("override", "reason"),
    [
        ({"X": WireArray.of(np.zeros((8, 100, 5)))}, "bad_arrays"),
        ({"costs": WireArray.of(np.full((8, 100), np.nan))}, "bad_arrays"),
        ({"U": WireArray.of(np.zeros((8, 100, 2), dtype=np.float32) + np.inf)}, "bad_arrays"),
        ({"success": WireArray.of(np.zeros(8))}, "bad_arrays"),
        ({"policy_version": 5}, "policy_version"),
        ({"iteration": 7}, "future_iteration"),
        ({"job_id": "it0:inst99"}, "unknown_job"),
        ({"instance": 1}, "unknown_job"),
    ],
)
def test_bad_batches_are_rejected_with_counted_reasons(learner, override, reason):
    job = lease(learner)
    ack = submit(learner, rollout(learner, job, **override))
    assert ack.status == "rejected" and ack.reason.startswith(reason)
    assert learner.rejected[reason] == 1
    assert learner._inbox.qsize() == 0
    # The genuine batch is still accepted afterwards.
    assert submit(learner, rollout(learner, job)).status == "accepted"


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x00\xff" * 50, msgpack.packb({"kind": "batch"}), msgpack.packb([1, 2])],
)
@pytest.mark.parametrize("endpoint", ["hello", "policy", "jobs", "results", "release", "status"])
def test_garbage_gets_an_error_reply_not_a_crash(learner, endpoint, payload):
    reply = opened(learner, learner.handle(endpoint, payload, "w0"), (ErrorReply,))
    assert reply.reason
    assert sum(learner.rejected.values()) == 1


def test_other_runs_messages_are_rejected(learner):
    reply = learner.handle("jobs", encode(JobRequest(run_id="other")), "w0")
    assert isinstance(opened(learner, reply, (ErrorReply,)), ErrorReply)
    assert learner.rejected["run_id"] == 1


def test_stale_iteration_submit_is_a_duplicate_after_training(tmp_path):
    learner = Learner(small_config(), tmp_path, clock=Clock())
    jobs = [lease(learner, f"w{i}") for i in range(2)]
    batches = [rollout(learner, j) for j in jobs]
    for i, b in enumerate(batches):
        assert submit(learner, b, f"w{i}").status == "accepted"
    while learner.algo.iteration == 0:
        learner.step(timeout=0.1)
    assert submit(learner, batches[0]).status == "duplicate"


def test_local_wiring_trains_and_resumes_from_checkpoints(tmp_path):
    learner, stats = train_local(small_config(), tmp_path)
    assert learner.algo.done and learner.samples_total == 8 * (2 + 3 + 3)
    assert sum(s.jobs for s in stats) == 2 + 4 + 4  # 2 workers: the third instance halved
    rows = read_instances(tmp_path)  # each instance's pose and PI² step, per iteration
    assert [(int(r["iteration"]), int(r["instance"])) for r in rows] == [
        (0, 0),
        (0, 1),
        (1, 0),
        (1, 1),
        (1, 2),
        (2, 0),
        (2, 1),
        (2, 2),
    ]
    space = learner.spec.instances
    for report in learner.reports:
        mine = [r for r in rows if int(r["iteration"]) == report.iteration]
        poses = np.array([[float(r[n]) for n in space.names] for r in mine])
        assert all(space.contains(p) for p in poses)
        success = np.mean([float(r["success_rate"]) for r in mine])
        assert success == pytest.approx(report.success_rate)
    np.testing.assert_allclose(
        [float(rows[1][n]) for n in space.names], learner.algo.fixed_instances[1]
    )
    noise = [float(r["noise_std"]) for r in read_metrics(tmp_path)]
    assert len(noise) == 3 and all(n > 0 for n in noise)
    assert noise[-1] == pytest.approx(np.sqrt(np.mean(np.diag(learner.algo.policy.cov))))
    assert noise[-1] != noise[0]  # PI²'s covariance steps move it
    assert (tmp_path / "checkpoints" / "latest.json").exists()
    again = Learner(small_config(), tmp_path)
    assert again.algo.iteration == 3 and again.algo.done
    assert len(again.reports) == 3
    np.testing.assert_array_equal(
        again.algo.policy.mean_actions(np.ones((1, 6))),
        learner.algo.policy.mean_actions(np.ones((1, 6))),
    )


def test_a_time_input_policy_reaches_the_workers_and_trains(tmp_path):
    config = small_config("algorithm.policy.time_input=true")
    learner = Learner(config, tmp_path / "probe")
    worker = Worker(LocalLink(learner, "probe"), config.run_id, "probe", learner.public_key)
    info = worker.connect(threading.Event())
    assert info is not None and info.time_input
    assert worker.policy.horizon == learner.spec.T == learner.algo.policy.horizon
    trained, _ = train_local(config, tmp_path / "run")
    assert trained.algo.done and trained.algo.policy.horizon == trained.spec.T


def test_a_stop_during_the_fit_ends_it_without_a_checkpoint_or_metrics_row(tmp_path):
    learner = Learner(small_config(), tmp_path, clock=Clock())
    stop = threading.Event()
    learner._stop = stop  # what run(stop) installs
    for i, j in enumerate([lease(learner, f"w{i}") for i in range(2)]):
        assert submit(learner, rollout(learner, j), f"w{i}").status == "accepted"
    stop.set()
    while learner._inbox.qsize():
        assert learner.step(timeout=0.1) is None
    assert learner.algo.iteration == 0 and learner.algo.complete
    assert not (tmp_path / "metrics.csv").exists()
    assert not list(tmp_path.glob("checkpoints/iter_*"))
    learner.run(stop)  # returns at once: stopped
    assert Learner(small_config(), tmp_path).algo.iteration == 0  # the iteration is redone


def test_pi2_rounds_lease_a_second_round_before_the_fit(tmp_path):
    whole_jobs = "service.samples_per_job=null"  # 3 instances on 2 live workers: no split
    learner = Learner(small_config("algorithm.pi2_rounds=2", whole_jobs), tmp_path, Clock())
    for i, job in enumerate([lease(learner, f"w{i}") for i in range(2)]):  # one round
        assert submit(learner, rollout(learner, job), f"w{i}").status == "accepted"
    while learner.algo.iteration == 0:
        learner.step(timeout=0.1)
    first = [lease(learner, f"w{i}") for i in range(3)]
    assert [j.job_id for j in first] == ["it1:inst0", "it1:inst1", "it1:inst2"]
    batches = [rollout(learner, j) for j in first]
    for i, b in enumerate(batches):
        assert submit(learner, b, f"w{i}").status == "accepted"
    while learner.algo.round == 0:
        learner.step(timeout=0.1)
    second = [lease(learner, f"w{i}") for i in range(3)]
    assert [j.job_id for j in second] == ["it1:r1:inst0", "it1:r1:inst1", "it1:r1:inst2"]
    assert learner.algo.iteration == 1 and second[0].policy_version == first[0].policy_version
    assert second[0].seed != first[0].seed and second[0].controller is not None
    late = submit(learner, batches[0])  # a redone first-round job arriving late
    assert (late.status, learner.algo.iteration) == ("duplicate", 1)
    for i, j in enumerate(second):
        assert submit(learner, rollout(learner, j), f"w{i}").status == "accepted"
    while learner.algo.iteration == 1:
        learner.step(timeout=0.1)
    assert [r.samples for r in learner.reports] == [2 * 8, 2 * 3 * 8]


def test_pi2_rounds_train_locally_and_log_every_round(tmp_path):
    learner, stats = train_local(small_config("algorithm.pi2_rounds=2"), tmp_path)
    assert learner.algo.done and learner.samples_total == 8 * (2 + 2 * 3 + 2 * 3)
    # 2 workers: each round's third instance runs as two halves.
    assert sum(s.jobs for s in stats) == 2 + 2 * 4 + 2 * 4
    rows = read_instances(tmp_path)
    assert [(int(r["iteration"]), int(r["round"])) for r in rows[:8]] == [
        (0, 0),
        (0, 0),
        (1, 0),
        (1, 0),
        (1, 0),
        (1, 1),
        (1, 1),
        (1, 1),
    ]
    for report in learner.reports[1:]:
        mine = [r for r in rows if int(r["iteration"]) == report.iteration]
        assert len(mine) == 2 * 3
        for rnd, rate in ((0, report.success_rate), (1, report.refined_success_rate)):
            rates = [float(r["success_rate"]) for r in mine if int(r["round"]) == rnd]
            assert np.mean(rates) == pytest.approx(rate)
        # Both rounds of one iteration sample the same poses.
        poses = {tuple(float(r[n]) for n in learner.spec.instances.names) for r in mine}
        assert len(poses) == 3


def _reports(*costs: float, init: int = 2) -> list:
    from pigps.mdgps import IterationReport

    return [
        IterationReport(i, "init" if i < init else "global", 10, c, 0.0, 0.1, 1.0, 1.0, 1.0)
        for i, c in enumerate(costs)
    ]


def test_divergence_is_two_iterations_in_a_row_far_above_the_initialisation():
    from services.learner import divergence

    why = divergence(_reports(45, 55, 1.7e6, 3.1e6), 100.0, 2)
    assert why is not None and "1.7e+06, 3.1e+06 in iterations 2-3" in why and "50" in why
    assert divergence(_reports(45, 55, 1.7e6, 100.0), 100.0, 2) is None  # not in a row
    assert divergence(_reports(45, 55, 1.7e6), 100.0, 2) is None  # one is not two
    assert divergence(_reports(45, 55, 1.7e6), 100.0, 1) is not None
    assert divergence(_reports(10, 2000, 3000, init=0), 100.0, 2) is not None  # no init
    assert divergence(_reports(10, 2000, 900, init=0), 100.0, 2) is None
    assert divergence([], 100.0, 2) is None


def test_a_run_made_to_diverge_is_warned_about_and_stopped_when_asked(tmp_path):
    # The generic defaults on the point mass (no preset) diverge after initialisation.
    warned, _ = train_local(load_config(), tmp_path / "warned", workers=1)
    assert warned.algo.done and "diverging" in warned.warning
    assert "diverging" in warned.status().warning
    stopped, _ = train_local(
        load_config(overrides=["service.stop_on_divergence=true"]), tmp_path / "stopped", 1
    )
    assert not stopped.algo.done and stopped.diverged
    assert [r.iteration for r in stopped.reports] == [0, 1, 2, 3]  # two after the init
    preset_run, _ = train_local(
        load_config(overrides=["algorithm.iterations=4"], base=preset("pointmass")),
        tmp_path / "preset",
        1,
    )
    assert preset_run.warning == ""


def test_absurd_but_finite_values_are_refused_and_the_learner_trains_on(tmp_path):
    from proto.messages import Ack, TrajectoryBatch

    config = small_config("service.lease_s=1")  # the forger's lease runs out, is redone
    learner = Learner(config, tmp_path)
    job = ask(learner, "jobs", JobRequest(run_id=config.run_id), (RolloutJob,), "mallory")
    batch = execute(
        make_simulator("pointmass", {}), request_from_job(job, learner.spec), learner.algo.policy
    )
    arrays = batch.to_arrays()
    arrays["U"] = np.full_like(arrays["U"], 1e200)  # finite, and no simulator sends it
    forged = TrajectoryBatch(
        run_id=config.run_id,
        policy_version=job.policy_version,
        job_id=job.job_id,
        iteration=0,
        instance=job.instance,
        **{k: WireArray.of(v) for k, v in arrays.items()},
    )
    ack = ask(learner, "results", forged, (Ack,), "mallory")
    assert ack.status == "rejected" and "implausible_values: ['U']" in ack.reason
    assert learner.rejected["implausible_values"] == 1
    stop = threading.Event()
    honest = threading.Thread(
        target=Worker(LocalLink(learner, "w1"), config.run_id, "w1", learner.public_key).run,
        args=(stop,),
    )
    honest.start()
    learner.run(threading.Event())
    stop.set()
    honest.join()
    assert learner.algo.done  # alive, and the job redone by an honest worker


def test_a_batch_with_an_infinite_rollout_time_is_refused_at_decoding():
    from proto.codec import DecodeError
    from proto.messages import TrajectoryBatch

    z = WireArray.of(np.zeros(1))
    with pytest.raises(ValueError):
        TrajectoryBatch(
            run_id="r",
            job_id="it0:inst0",
            iteration=0,
            instance=0,
            X=z,
            U=z,
            O=z,
            costs=z,
            success=z,
            rollout_s=float("inf"),
        )
    assert issubclass(DecodeError, ValueError)


def test_status_survives_more_workers_than_it_lists(tmp_path):
    config = small_config()
    learner = Learner(config, tmp_path)
    for i in range(5000):
        learner.handle("jobs", encode(JobRequest(run_id=config.run_id)), f"ghost{i}")
    status = ask(learner, "status", StatusRequest(run_id=config.run_id), (Status,))
    assert status.workers_total == 5000 and len(status.live_workers) == 4096
    assert "and 4980 more" in status_text(status)


def test_a_batch_its_task_cannot_give_is_refused_though_its_sender_holds_the_job(learner):
    job = lease(learner, "w0")
    honest = rollout(learner, job)
    forged = honest.model_copy(
        update={
            "costs": WireArray.of(np.zeros((8, 100))),  # every sample free and a success
            "success": WireArray.of(np.ones(8, dtype=bool)),
        }
    )
    ack = submit(learner, forged, "w0")
    assert ack.status == "rejected" and ack.reason.startswith("impossible")
    assert "costs are not what the actions give" in ack.reason
    assert learner.rejected["impossible"] == 1 and learner._inbox.qsize() == 0
    assert submit(learner, honest, "w0").status == "accepted"


def test_a_batch_refused_from_two_workers_alike_stops_the_run_instead_of_stalling(learner):
    # A rollout repeats exactly: two workers sending the same refused batch means the
    # check refuses what the simulation produces, and re-queuing the job would never end.
    first = lease(learner, "w0")
    forged = rollout(learner, first).model_copy(update={"costs": WireArray.of(np.zeros((8, 100)))})
    for _ in range(3):  # one worker alone may lie: one credential must not stop a run
        assert submit(learner, forged, "w0").reason.startswith("impossible")
    assert not learner.diverged and "3 identical batches from w0" in learner.warning
    lease(learner, "w2")  # the other job
    learner.clock.now += learner.config.service.lease_s + 1
    learner.step(timeout=0.0)  # expires both leases
    again = lease(learner, "w1")
    if again.job_id != first.job_id:
        again = lease(learner, "w1")
    assert again.job_id == first.job_id
    other = forged.model_copy(update={"costs": WireArray.of(np.zeros((8, 100)) + 1e-3)})
    assert submit(learner, other, "w1").reason.startswith("impossible")
    assert not learner.diverged  # another lie is not the same batch
    assert submit(learner, forged, "w1").reason.startswith("impossible")
    assert learner.diverged
    assert f"job {first.job_id}: 4 identical batches from w0, w1" in learner.warning
    status = ask(learner, "status", StatusRequest(run_id=RUN), (Status,))
    assert "run stopped" in status.warning


def test_ids_that_only_asked_once_are_forgotten_after_a_lease(learner):
    for i in range(300):
        ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob), f"ghost{i}")
    learner.worker_joined("token-holder")
    assert len(learner.live_workers) == 301
    learner.clock.now += learner.config.service.lease_s + 1
    status = ask(learner, "status", StatusRequest(run_id=RUN), (Status,))
    assert status.live_workers == ["token-holder"] and status.workers_total == 1


def test_a_worker_asking_too_fast_is_refused_unread_and_others_are_not(learner):
    burst = 2 * learner.config.service.requests_per_s
    replies = [
        ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob, ErrorReply), "flooder")
        for _ in range(int(burst) + 50)
    ]
    refused = [r for r in replies if isinstance(r, ErrorReply)]
    assert len(refused) == 50 and all(r.reason.startswith("rate_limited") for r in refused)
    calm = ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob), "calm")
    assert isinstance(calm, NoJob) and calm.reason == "wait"  # the flooder holds both jobs
    learner.clock.now += 1.0  # a second later the flooder may ask again
    assert isinstance(
        ask(learner, "jobs", JobRequest(run_id=RUN), (RolloutJob, NoJob), "flooder"), NoJob
    )


def test_a_fit_that_fails_is_redone_and_the_run_equals_a_clean_one(tmp_path):
    config = small_config()
    learner = Learner(config, tmp_path / "failing")
    real = learner.algo.finish_iteration
    calls = []

    def fails_once(**kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise ValueError("fit: precision has non-finite values")  # what 1e200 once did
        return real(**kwargs)

    learner.algo.finish_iteration = fails_once  # the first fit only: then a new MDGPS
    stop = threading.Event()
    worker = Worker(LocalLink(learner, "w0"), config.run_id, "w0", learner.public_key)
    serving = threading.Thread(target=worker.run, args=(stop,))
    serving.start()
    learner.run(stop)
    stop.set()
    serving.join()
    assert learner.algo.done and len(calls) == 1 and learner.failed_fits == 0
    clean, _ = train_local(config, tmp_path / "clean", workers=1)
    assert [r.mean_cost for r in learner.reports] == [r.mean_cost for r in clean.reports]


def test_a_fit_that_always_fails_stops_the_run_after_three_tries(tmp_path, monkeypatch):
    from pigps.mdgps import MDGPS

    def broken(self, **kwargs):
        raise ValueError("fit: precision has non-finite values")

    monkeypatch.setattr(MDGPS, "finish_iteration", broken)
    learner, _ = train_local(small_config(), tmp_path, workers=1)
    assert learner.diverged and learner.failed_fits == 3 and "fit failed 3 times" in learner.warning


def test_rejections_are_logged_once_per_reason_per_interval_in_plain_text(caplog):
    import logging

    from services.logs import RejectionLog

    clock = Clock()
    rejections = RejectionLog(logging.getLogger("pigps.test"), interval_s=10, clock=clock)
    with caplog.at_level(logging.WARNING, logger="pigps.test"):
        for i in range(1000):
            rejections.note("jobs request", "unknown_kind", f"'evil\n\x1b[31m{i}'")
            clock.now += 0.05  # 50 s in all
        rejections.note("jobs request", "schema", "x")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 6 and sum("unknown_kind" in line for line in lines) == 5
    assert "(and 199 more since the last line)" in lines[1]
    assert all("\x1b" not in line and "\n" not in line for line in lines)


def test_tensorboard_events_hold_every_iteration_at_its_environment_steps(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    learner, _ = train_local(small_config("service.tensorboard=true"), tmp_path)
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert {"pigps/mean_cost", "pigps/return", "pigps/fit_s"} <= set(events.Tags()["scalars"])
    costs = events.Scalars("pigps/mean_cost")
    T = learner.spec.T
    assert [e.step for e in costs] == [8 * 2 * T, 8 * 5 * T, 8 * 8 * T]  # samples so far x T
    assert [e.value for e in costs] == pytest.approx([r.mean_cost for r in learner.reports])
    assert [e.value for e in events.Scalars("pigps/return")] == pytest.approx(
        [-r.mean_cost for r in learner.reports]
    )
    train_local(small_config(), tmp_path.parent / "off")
    assert not (tmp_path.parent / "off" / "tensorboard").exists()


class HeldJudge:
    """The learner's physics judge, held at each batch until `release` is set."""

    def __init__(self, physics):
        self.physics, self.judging, self.release = physics, threading.Event(), threading.Event()

    def implausible(self, *args):
        self.judging.set()
        assert self.release.wait(10), "never released"
        return self.physics.implausible(*args)


def _submit_in_thread(learner, batch, worker) -> tuple[threading.Thread, list]:
    acks: list = []
    thread = threading.Thread(target=lambda: acks.append(submit(learner, batch, worker)))
    thread.start()
    return thread, acks


def test_leases_go_on_while_a_batch_is_judged(learner):
    held = learner.judge.physics = HeldJudge(learner.judge.physics)
    first = lease(learner, "w0")
    thread, acks = _submit_in_thread(learner, rollout(learner, first), "w0")
    assert held.judging.wait(10)
    assert lease(learner, "w1").job_id != first.job_id  # not held behind the judge
    held.release.set()
    thread.join(10)
    assert [a.status for a in acks] == ["accepted"] and learner._inbox.qsize() == 1


def test_batches_are_decoded_side_by_side_but_judged_one_at_a_time(learner):
    # The physics judge may be a simulator (a gym task's replays the batch): never two
    # batches in it at once. Decoding and the value checks need no such care.
    held = learner.judge.physics = HeldJudge(learner.judge.physics)
    entered = []
    judge = held.implausible
    held.implausible = lambda *args: entered.append(threading.get_ident()) or judge(*args)
    workers = ("w0", "w1")
    jobs = [lease(learner, w) for w in workers]
    submits = [
        _submit_in_thread(learner, rollout(learner, j), w)
        for j, w in zip(jobs, workers, strict=True)
    ]
    assert held.judging.wait(10)
    time.sleep(0.2)  # the second batch, decoded by now, waits at the judge
    assert len(entered) == 1
    held.release.set()
    for thread, _ in submits:
        thread.join(10)
    assert len(entered) == 2 and learner._inbox.qsize() == 2
    assert all(acks[0].status == "accepted" for _, acks in submits)


def test_a_worker_quarantined_while_its_batch_is_judged_gets_it_refused(learner):
    # An audit settled by the compute thread meanwhile: the judged batch must not count.
    held = learner.judge.physics = HeldJudge(learner.judge.physics)
    job = lease(learner, "liar")
    thread, acks = _submit_in_thread(learner, rollout(learner, job), "liar")
    assert held.judging.wait(10)
    learner._quarantine("liar", "an audited job")
    held.release.set()
    thread.join(10)
    assert acks[0].status == "rejected" and acks[0].reason.startswith("quarantined")
    assert learner._inbox.qsize() == 0
