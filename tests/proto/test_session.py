import json
import time

import zenoh

from proto.session import open_session, zenoh_config
from proto.settings import ZenohSettings
from tests.conftest import free_endpoint


def test_a_connecting_side_retries_quickly_up_to_its_ceiling():
    settings = ZenohSettings(connect=["tcp/127.0.0.1:7447"], connect_retry_max_ms=800)
    retry = json.loads(zenoh_config(settings).get_json("connect/retry"))
    assert retry == {"period_init_ms": 100, "period_max_ms": 800, "period_increase_factor": 2}


def test_a_listening_side_keeps_zenohs_retry():
    settings = ZenohSettings(listen=["tcp/127.0.0.1:7447"])
    assert json.loads(zenoh_config(settings).get_json("connect/retry")) is None


def test_a_session_listens_only_where_told_and_does_not_gossip():
    conf = zenoh_config(ZenohSettings(connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(conf.get_json("listen/endpoints")) == []  # not Zenoh's tcp/[::]:0
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False


def test_a_config_files_listen_endpoints_stay_unless_the_settings_name_some(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    kept = zenoh_config(ZenohSettings(config_file=path))
    assert json.loads(kept.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    named = zenoh_config(ZenohSettings(config_file=path, listen=["tcp/127.0.0.1:7998"]))
    assert json.loads(named.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]


def _peers(session: zenoh.Session) -> int:
    return len(list(session.info.peers_zid()))


def test_workers_reach_their_learner_and_not_each_other():
    # Zenoh's defaults would have every peer listen and, told of the others by the
    # learner, connect to each of them: a mesh of n^2 links (benchmarks/bench_many_workers).
    endpoint = free_endpoint()
    learner = open_session(ZenohSettings(listen=[endpoint]))
    workers = [open_session(ZenohSettings(connect=[endpoint])) for _ in range(3)]
    try:
        deadline = time.monotonic() + 10
        while _peers(learner) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _peers(learner) == 3
        time.sleep(0.5)  # time enough for gossip to have meshed them
        assert [_peers(w) for w in workers] == [1, 1, 1]
    finally:
        for session in [*workers, learner]:
            session.close()


def test_shared_memory_is_off_unless_asked_for_and_large_messages_arrive_either_way():
    # Zenoh's default locks a 16 MB pool per session: 128 workers on one host paid
    # 10-17 CPU ms a job for it, against 4-7 (benchmarks/bench_many_workers --compare-shm).
    for shared in (False, True):
        conf = zenoh_config(ZenohSettings(shared_memory=shared))
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is shared
        endpoint = free_endpoint()
        server = open_session(ZenohSettings(listen=[endpoint], shared_memory=shared))
        client = open_session(ZenohSettings(connect=[endpoint], shared_memory=shared))
        payload = bytes(range(256)) * 4096  # 1 MB: above the 3 KB shared-memory threshold
        queryable = server.declare_queryable(
            "t/echo", lambda q: q.reply(q.key_expr, q.payload.to_bytes()[::-1])
        )
        try:
            deadline, replies = time.monotonic() + 10, []
            while not replies and time.monotonic() < deadline:
                replies = [r.ok.payload.to_bytes() for r in client.get("t/echo", payload=payload)]
            assert replies == [payload[::-1]]
        finally:
            queryable.undeclare()
            client.close()
            server.close()


def test_a_client_waits_for_its_router_and_gives_up_when_stopped():
    import threading

    import pytest

    from proto.session import SessionStopped

    endpoint = free_endpoint()
    client = ZenohSettings(mode="client", connect=[endpoint], connect_retry_max_ms=200)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_session(client)  # without `stop`, as Zenoh has it: at once
    stop = threading.Event()
    started = time.monotonic()
    threading.Timer(0.5, stop.set).start()
    with pytest.raises(SessionStopped):
        open_session(client, stop)
    assert time.monotonic() - started >= 0.5  # it kept trying until stopped

    opened: dict = {}

    def router_later() -> None:
        time.sleep(0.5)
        opened["router"] = open_session(ZenohSettings(mode="router", listen=[endpoint]))

    router = threading.Thread(target=router_later)
    router.start()
    session = open_session(client, threading.Event())  # returns once the router is up
    router.join()
    try:
        server = opened["router"]
        server.declare_queryable("t/q", lambda query: query.reply("t/q", b"here"))
        deadline, got = time.monotonic() + 10, None
        while got is None and time.monotonic() < deadline:
            for reply in session.get("t/q", timeout=1.0):
                got = reply.ok.payload.to_bytes() if reply.ok else None
        assert got == b"here"
    finally:
        session.close()
        opened["router"].close()


def test_a_waiting_client_names_endpoints_set_in_its_json5_file(tmp_path):
    """A deployment's endpoints live in its JSON5 file, not in `connect`: the wait's
    warning and its end still say where the client is knocking."""
    import threading

    import pytest

    from proto.session import SessionStopped, connect_endpoints, zenoh_config

    endpoint = free_endpoint()
    config_file = tmp_path / "worker.json5"
    config_file.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]}}))
    client = ZenohSettings(mode="client", config_file=config_file, connect_retry_max_ms=100)
    assert client.connect == []
    assert connect_endpoints(zenoh_config(client)) == [endpoint]
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    with pytest.raises(SessionStopped, match=endpoint.replace(".", r"\.")):
        open_session(client, stop)
