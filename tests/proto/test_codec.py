"""Strict decoding: everything hostile is a DecodeError with a reason, never a crash."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto.arrays import WireArray
from proto.codec import DecodeError, Limits, decode, encode
from proto.keys import Keys
from proto.messages import (
    ALL_MESSAGES,
    Ack,
    JobRequest,
    RolloutJob,
    TrajectoryBatch,
    batch_arrays,
)

RUN = "run-1"


def _batch(n=3, T=4, **override):
    rng = np.random.default_rng(0)
    arrays = dict(
        X=rng.normal(size=(n, T, 4)),
        U=rng.normal(size=(n, T, 2)),
        O=rng.normal(size=(n, T, 6)),
        costs=rng.uniform(size=(n, T)),
        success=np.array([True, False, True][:n]),
    )
    arrays.update(override)
    return TrajectoryBatch(
        run_id=RUN,
        job_id="it0:inst1",
        iteration=0,
        instance=1,
        **{k: WireArray.of(v) for k, v in arrays.items()},
    )


def test_round_trip_preserves_arrays_exactly():
    msg = _batch()
    back = decode(encode(msg), [TrajectoryBatch], RUN)
    assert back == msg
    arrays = batch_arrays(back, 3, 4, 4, 2, 6)
    np.testing.assert_array_equal(arrays["X"], msg.X.numpy())


def test_job_with_controller_round_trips():
    job = RolloutJob(
        run_id=RUN,
        job_id="it2:inst0",
        iteration=2,
        instance=0,
        params=WireArray.of(np.array([1.0, 2.0])),
        mode="local",
        n_samples=10,
        seed=7,
        noise_scale=1.0,
        noise_smoothing=2.0,
        controller={"K": WireArray.of(np.zeros((5, 2, 4))), "k": WireArray.of(np.zeros((5, 2)))},
    )
    assert decode(encode(job), [RolloutJob], RUN) == job


def test_job_noise_smoothing_is_bounded():
    fields = dict(
        run_id=RUN,
        job_id="it0:inst0",
        iteration=0,
        instance=0,
        params=WireArray.of(np.zeros(2)),
        mode="global",
        n_samples=4,
        seed=1,
        noise_scale=1.0,
    )
    assert RolloutJob(**fields).noise_smoothing == 0.0
    for bad in (-1.0, 1e6):
        with pytest.raises(ValueError):
            RolloutJob(**fields, noise_smoothing=bad)


def test_every_message_kind_is_registered_once():
    kinds = [m.model_fields["kind"].default for m in ALL_MESSAGES]
    assert len(kinds) == len(set(kinds))


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=2048))
def test_random_bytes_never_crash(data):
    with pytest.raises(DecodeError):
        decode(data, ALL_MESSAGES, RUN)


def test_truncated_message_is_malformed():
    data = encode(_batch())
    for cut in (1, 10, len(data) // 2, len(data) - 1):
        with pytest.raises(DecodeError) as err:
            decode(data[:cut], [TrajectoryBatch], RUN)
        assert err.value.reason in ("malformed", "schema")


def test_oversized_message_is_refused_before_parsing():
    data = encode(_batch())
    with pytest.raises(DecodeError, match="oversized"):
        decode(data, [TrajectoryBatch], RUN, Limits(max_message_bytes=100))


def test_oversized_array_is_refused_while_parsing():
    data = encode(_batch())
    with pytest.raises(DecodeError) as err:
        decode(data, [TrajectoryBatch], RUN, Limits(max_array_bytes=16))
    assert err.value.reason == "malformed"


def _tampered(**changes):
    obj = msgpack.unpackb(encode(_batch()), raw=False)
    obj.update(changes)
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"kind": "pickle"}, "unknown_kind"),
        ({"kind": "ack"}, "unexpected_kind"),
        ({"run_id": "other-run"}, "run_id"),
        ({"protocol_version": 999}, "protocol_version"),
        ({"extra_field": 1}, "schema"),
        ({"iteration": -1}, "schema"),
        ({"iteration": "0"}, "schema"),
        ({"worker_id": "a/b"}, "schema"),
        ({"X": {"dtype": "float64", "shape": [3, 4, 4], "data": b"\0" * 8}}, "schema"),
        ({"X": {"dtype": "object", "shape": [1], "data": b"\0" * 8}}, "schema"),
    ],
)
def test_schema_violations_have_reasons(changes, reason):
    with pytest.raises(DecodeError) as err:
        decode(_tampered(**changes), [TrajectoryBatch], RUN)
    assert err.value.reason == reason


def test_ext_types_are_refused():
    data = msgpack.packb({"kind": "ack", "x": msgpack.ExtType(1, b"evil")}, use_bin_type=True)
    with pytest.raises(DecodeError, match="malformed"):
        decode(data, [Ack], RUN)


def test_top_level_must_be_a_map():
    with pytest.raises(DecodeError, match="not a map"):
        decode(msgpack.packb([1, 2, 3]), [Ack], RUN)


@pytest.mark.parametrize(
    "override",
    [{"X": np.full((3, 4, 4), np.nan)}, {"costs": np.full((3, 4), np.inf)}],
)
def test_non_finite_arrays_are_refused(override):
    msg = decode(encode(_batch(**override)), [TrajectoryBatch], RUN)
    with pytest.raises(ValueError, match="non-finite"):
        batch_arrays(msg, 3, 4, 4, 2, 6)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"X": np.zeros((3, 4, 5))}, "shape"),
        ({"U": np.zeros((3, 4, 2), dtype=np.int64)}, "dtype"),
        ({"success": np.ones(3)}, "dtype"),
    ],
)
def test_wrong_shapes_and_dtypes_are_refused(override, match):
    msg = decode(encode(_batch(**override)), [TrajectoryBatch], RUN)
    with pytest.raises(ValueError, match=match):
        batch_arrays(msg, 3, 4, 4, 2, 6)


def test_message_construction_validates_too():
    with pytest.raises(ValueError):
        JobRequest(run_id="bad run id")


def test_keys_refuse_wildcards_and_separators():
    keys = Keys("run-1")
    assert keys.jobs == "pigps/run-1/jobs"
    assert keys.worker_id_of(keys.worker("w-3")) == "w-3"
    assert keys.learner_token("1f2e") == "pigps/run-1/learner/1f2e"
    assert keys.learner_tokens == "pigps/run-1/learner/*"
    for bad in ("a/b", "*", "x$y", ""):
        with pytest.raises(ValueError):
            Keys(bad)
        with pytest.raises(ValueError):
            keys.worker(bad)
        with pytest.raises(ValueError):
            keys.learner_token(bad)


def test_a_bomb_of_empty_containers_is_refused_before_it_is_built():
    """~48 MB of nested empty maps, every container within the per-container limits: it
    decoded to millions of dicts (4.8 GB for 60 MB) before the schema check saw it."""
    import subprocess
    import sys

    code = (
        "import msgpack, resource\n"
        "from proto.codec import decode, DecodeError\n"
        "from proto.messages import TrajectoryBatch\n"
        "bomb = msgpack.packb([[[{}] * 4096] * 4096] * 3)\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n"
        "    decode(bomb, (TrajectoryBatch,), 'default')\n"
        "except DecodeError as exc:\n"
        "    print(exc.reason, len(bomb))\n"
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    reason, size, grown = out.stdout.split()
    assert reason == "too_many_containers" and int(size) > 40 * 2**20
    assert int(grown) < 100  # MB of peak memory beyond the payload itself
