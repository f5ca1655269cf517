import numpy as np
import pytest

from pigps.mdgps import RolloutRequest
from services.jobs import (
    MAX_WAIT_S,
    MIN_WAIT_S,
    JobBoard,
    Outcome,
    idle_wait_s,
    job_id,
    round_split,
    samples_per_job,
    split_request,
    split_samples,
)


def test_samples_split_into_pieces_that_differ_by_one_at_most():
    assert split_samples(10, 4) == [(0, 4), (4, 3), (7, 3)]
    assert split_samples(10, 5) == [(0, 5), (5, 5)]
    assert split_samples(10, 10) == split_samples(10, 99) == [(0, 10)]
    assert split_samples(3, 1) == [(0, 1), (1, 1), (2, 1)]
    for n in range(1, 30):
        for per_job in range(1, 12):
            pieces = split_samples(n, per_job)
            counts = [c for _, c in pieces]
            assert sum(counts) == n and max(counts) <= per_job
            assert max(counts) - min(counts) <= 1 and len(pieces) == -(-n // per_job)
            assert [f for f, _ in pieces] == list(np.cumsum([0, *counts[:-1]]))
    with pytest.raises(ValueError, match="per_job >= 1"):
        split_samples(10, 0)


def test_auto_gives_each_instance_a_piece_per_worker_it_has():
    assert samples_per_job("auto", workers=10, instances=5, n_samples=10, may_split=True) == 5
    assert samples_per_job("auto", 14, 5, 10, True) == 5  # 2 pieces; 4 workers left over
    assert samples_per_job("auto", 50, 5, 10, True) == 1
    assert samples_per_job("auto", 15, 5, 10, True) == 4  # 3 pieces: 4, 3, 3
    assert samples_per_job("auto", 9, 5, 10, True) is None  # one piece: whole jobs
    assert samples_per_job("auto", 50, 5, 10, may_split=False) is None  # camera, stale
    assert samples_per_job(None, 50, 5, 10, True) is None
    assert samples_per_job(3, 1, 5, 10, True) == 3  # a number is kept, whatever the fleet


def test_auto_splits_the_instances_left_over_once_each_worker_has_whole_jobs():
    whole = [None] * 5
    assert round_split("auto", 2, 5, 10, True) == [None] * 4 + [5]  # 2 whole + half each
    assert round_split("auto", 4, 5, 10, True) == [None] * 4 + [3]  # 1 whole + 3, 3, 2, 2
    assert round_split("auto", 4, 6, 10, True) == [None] * 4 + [5, 5]  # 2 left for 4
    assert round_split("auto", 3, 5, 10, True) == whole  # 2 left for 3: 2 pieces a worker
    assert round_split("auto", 5, 5, 10, True) == whole  # shares out evenly
    assert round_split("auto", 8, 5, 10, True) == whole  # no worker has a whole job
    assert round_split("auto", 1, 5, 10, True) == whole
    assert round_split("auto", 4, 5, 3, True) == whole  # 4 pieces of 3 samples: none
    assert round_split("auto", 2, 5, 10, may_split=False) == whole  # camera, stale
    assert round_split(None, 2, 5, 10, True) == whole
    assert round_split(3, 2, 5, 10, True) == [3] * 5  # a number is kept
    assert round_split("auto", 10, 5, 10, True) == [5] * 5  # as samples_per_job
    for workers in range(1, 12):
        for instances in range(1, 12):
            split = round_split("auto", workers, instances, 10, True)
            pieces = [1 if m is None else len(split_samples(10, m)) for m in split]
            if any(m is not None for m in split) and workers < instances:
                assert sum(pieces) % workers == 0  # every worker the same number of jobs


def test_a_request_split_into_jobs_names_its_pieces_and_their_whole():
    request = RolloutRequest(2, 1, np.zeros(2), "global", 10, 7, 1.0, 3)
    assert split_request(request, None) == [request]
    pieces = split_request(request, 4)
    assert [(p.first_sample, p.n_samples, p.whole_samples) for p in pieces] == [
        (0, 4, 10),
        (4, 3, 10),
        (7, 3, 10),
    ]
    assert {(p.seed, p.instance, p.iteration) for p in pieces} == {(7, 1, 2)}
    assert job_id(2, 1, 0, 4) == "it2:inst1:s4" and job_id(2, 1, 1, 0) == "it2:r1:inst1:s0"
    assert job_id(2, 1) == "it2:inst1" and job_id(2, 1, 1) == "it2:r1:inst1"


def test_a_board_of_pieces_completes_when_every_piece_is_in():
    ids = {job_id(0, i, 0, f): i for i in (0, 1) for f in (0, 5)}
    board = JobBoard(0, ids, lease_s=10.0)
    leased = [board.lease("w", now=0.0) for _ in range(4)]
    assert sorted(leased) == sorted(ids) and board.lease("w", 0.0) is None
    assert board.instance_of("it0:inst1:s5") == 1
    for jid in leased[:3]:
        assert board.complete_job(jid, "w") is Outcome.ACCEPTED
    assert not board.complete
    assert board.complete_job(leased[3], "w") is Outcome.ACCEPTED and board.complete


def test_leases_expire_and_are_requeued():
    board = JobBoard(3, [0, 1], lease_s=10.0)
    a = board.lease("w1", now=0.0)
    b = board.lease("w2", now=1.0)
    assert {a, b} == {job_id(3, 0), job_id(3, 1)}
    assert board.lease("w3", now=2.0) is None
    assert board.expire(now=10.5) == [a]
    assert board.lease("w3", now=10.5) == a
    assert board.complete_job(a, "w3") is Outcome.ACCEPTED
    assert board.complete_job(a, "w1") is Outcome.DUPLICATE  # the late first holder
    assert board.complete_job(b, "w1") is Outcome.NOT_HOLDER  # never leased to w1
    assert not board.complete
    assert board.complete_job(b, "w2") is Outcome.ACCEPTED
    assert board.complete and board.done == 2


def test_lost_worker_gives_its_jobs_back():
    board = JobBoard(0, [0, 1, 2], lease_s=100.0)
    board.lease("dead", 0.0)
    board.lease("dead", 0.0)
    board.lease("alive", 0.0)
    assert len(board.worker_lost("dead")) == 2
    assert board.pending == 2 and board.in_flight == 1


def test_unknown_and_other_iterations_jobs():
    board = JobBoard(1, [0], lease_s=1.0)
    assert board.complete_job(job_id(0, 0), "w") is Outcome.UNKNOWN
    assert board.complete_job("nonsense", "w") is Outcome.UNKNOWN


def test_a_job_done_before_its_lease_expiry_is_not_requeued():
    board = JobBoard(0, [0], lease_s=1.0)
    jid = board.lease("w", 0.0)
    board.complete_job(jid, "w")
    assert board.expire(5.0) == []
    assert board.lease("w", 5.0) is None


def test_reopen_redoes_an_unusable_submission():
    board = JobBoard(0, [0], lease_s=1.0)
    jid = board.lease("w", 0.0)
    board.complete_job(jid, "w")
    board.reopen(jid)
    assert not board.complete and board.lease("w", 0.0) == jid


def test_only_the_holder_gives_a_job_back_and_it_is_queued_first():
    board = JobBoard(0, [0, 1], lease_s=100.0)
    a = board.lease("w1", 0.0)
    assert board.give_back(a, "w2") is Outcome.NOT_HOLDER
    assert board.give_back("it0:inst9", "w1") is Outcome.UNKNOWN
    assert board.give_back(a, "w1") is Outcome.ACCEPTED
    assert board.give_back(a, "w1") is Outcome.DUPLICATE  # queued, no longer leased
    assert board.lease("w2", 1.0) == a and board.requeued == 1
    board.complete_job(a, "w2")
    assert board.give_back(a, "w2") is Outcome.DUPLICATE
    assert board.give_back(a, "w1") is Outcome.DUPLICATE  # an earlier holder, now done


def test_idle_workers_together_poll_at_the_rate_asked_within_bounds():
    assert idle_wait_s(1, 100.0) == MIN_WAIT_S
    assert idle_wait_s(50, 100.0) == 0.5  # 50 workers / 0.5 s = 100 requests a second
    assert idle_wait_s(10_000, 100.0) == MAX_WAIT_S
    assert idle_wait_s(50, 25.0) == MAX_WAIT_S


def test_jobs_never_leased_can_be_replaced_and_queue_last():
    board = JobBoard(0, [0, 1, 2], lease_s=10.0)
    assert board.lease("w0", 0.0) == "it0:inst0"
    with pytest.raises(ValueError, match="never leased"):
        board.replace(["it0:inst0"], {"it0:inst0:s0": 0})
    board.replace(["it0:inst1"], {"it0:inst1:s0": 1, "it0:inst1:s5": 1})
    assert [board.lease("w1", 0.0) for _ in range(3)] == [
        "it0:inst2",
        "it0:inst1:s0",
        "it0:inst1:s5",
    ]
    assert board.instance_of("it0:inst1:s5") == 1 and board.instance_of("it0:inst1") is None
    for jid, w in (
        ("it0:inst0", "w0"),
        ("it0:inst2", "w1"),
        ("it0:inst1:s0", "w1"),
        ("it0:inst1:s5", "w1"),
    ):
        assert board.complete_job(jid, w) == Outcome.ACCEPTED
    assert board.complete
