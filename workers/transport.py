"""The worker side's only Zenoh module: requests to the learner, liveliness, policy pushes."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from proto.keys import Keys
from proto.session import open_session
from proto.settings import ZenohSettings
from workers.worker import LinkError

log = logging.getLogger("pigps.worker.transport")


class ZenohLink:
    """A worker's session: declares its liveliness token, keeps the newest policy push."""

    def __init__(
        self,
        settings: ZenohSettings,
        run_id: str,
        worker_id: str,
        stop: threading.Event | None = None,
    ):
        """`stop`: a client session waits for its router until it answers or this is set
        (`proto.session.open_session`)."""
        self.keys = Keys(run_id)
        self.worker_id = worker_id
        self.session = open_session(settings, stop)
        self.mode = settings.mode
        self._latest: bytes | None = None
        self._lock = threading.Lock()
        self._subscriber = self.session.declare_subscriber(self.keys.policy, self._on_policy)
        self._token = self.session.liveliness().declare_token(self.keys.worker(worker_id))

    def _on_policy(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()  # copy out and return: never block a callback
        with self._lock:
            self._latest = data

    def latest_policy(self) -> bytes | None:
        with self._lock:
            return self._latest

    def request(self, endpoint: str, payload: bytes, timeout: float) -> bytes:
        key = self.keys.request_key(endpoint, self.worker_id)
        started = time.monotonic()
        try:
            for reply in self.session.get(key, payload=payload, timeout=timeout):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                log.warning("error reply on %s: %s", endpoint, reply.err)
        except zenoh.ZError as exc:
            raise LinkError(f"{endpoint}: {exc}") from exc
        if time.monotonic() - started < timeout / 2:
            # Zenoh ends a query at once when no queryable matches its key.
            raise LinkError(
                f"nothing answers on {key} (learner not reachable yet, or not serving this "
                f"run){self._behind_a_router()}"
            )
        raise LinkError(f"no reply on {key} within {timeout:.1f}s")

    def _behind_a_router(self) -> str:
        """A hint when this session is a peer whose only links are to routers: with
        pigps's peer settings (no scouting, no gossip) a router passes nothing from one
        peer to another, so the learner behind it is never reached."""
        info = self.session.info
        if self.mode != "peer" or list(info.peers_zid()) or not list(info.routers_zid()):
            return ""
        return (
            "; this worker is a peer linked only to a router, which passes no peer's queries "
            'on to another peer: behind a router, give workers and learner mode = "client"'
        )

    def close(self) -> None:
        self._token.undeclare()
        self._subscriber.undeclare()
        self.session.close()

    def __enter__(self) -> ZenohLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
