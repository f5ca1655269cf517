"""The learner side's only Zenoh module: queryables, policy publication, membership, router.

Queries wait in Zenoh's own bounded channels, one an endpoint, drained by our threads:
Zenoh's threads never run Python, so they never wait on the interpreter lock (nor block:
a full channel drops its oldest query, whose asker gets no reply and asks again; a
blocked Zenoh thread would stall the link and, with congestion control BLOCK, get a
slow peer's link closed). Each endpoint has threads of its own: a lease never waits
behind a burst of batches nor behind a slow status request. Liveliness events, rare,
still come by a callback that only queues them.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections import deque
from typing import TYPE_CHECKING

import zenoh

from proto.codec import decode, encode
from proto.keys import Keys
from proto.messages import ENDPOINTS, ErrorReply, Signed, Status, StatusRequest
from proto.session import SessionStopped, open_session
from proto.settings import ZenohSettings
from proto.signing import Verifier

if TYPE_CHECKING:  # the router and `pigps status` need no learner (nor torch)
    from services.learner import Learner

log = logging.getLogger("pigps.transport")

SERVICE_TIMES_KEPT = 100_000  # per endpoint: what `service_times` remembers
# Threads answering leases: a lease takes the learner well under a millisecond, but its
# reply and the query's end wait on the interpreter lock beside the batches and the PI²
# steps; with one thread, 128 workers' leases queued 107-185 ms at the p99, with three
# 23-42 ms (docs/benchmarks.md, "Where a lease waits").
SERVE_THREADS = 3
REQUESTS_QUEUED = 4096  # per endpoint, before the oldest is dropped
# Batches waiting: a worker has one out at a time, and a door batch is 0.6 MB, a camera
# run's with images 16 MB: at most 4 GB waiting, however many workers send.
BATCHES_QUEUED = 256
# Before serving, a learner looks for another's liveliness token on the run's key. A
# learner that died without closing (a lost host) keeps its token until Zenoh's lease on
# its link runs out (`lease_ms`), so a token still there is asked about again until the
# lease and this margin have passed before the new learner gives up.
LEASE_MARGIN_S = 2.0
LEARNER_PROBE_S = 1.0  # how long one look waits for answers
# Two learners that look in the same instant both find the key free. Each then holds its
# token this long and looks again: longer than twice a token takes to reach the other
# (milliseconds on a LAN, through a router), so both see both, and the token of the
# lower Zenoh id keeps the run.
LEARNER_SETTLE_S = 0.5


class LearnerAlreadyServing(RuntimeError):
    """Another learner holds the run's liveliness token on this Zenoh network."""


class LearnerServer:
    """Serves a `Learner` over Zenoh until `close()`."""

    def __init__(
        self,
        learner: Learner,
        settings: ZenohSettings,
        threads: int = 2,
        serve_threads: int = SERVE_THREADS,
        stop: threading.Event | None = None,
    ):
        """`threads`: how many decode and judge batches; `serve_threads` answer leases;
        every other endpoint has one thread. `stop`: a client session waits for its
        router until it answers or this is set (`proto.session.open_session`)."""
        self.learner = learner
        self.keys = Keys(learner.config.run_id)
        self._events: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        # endpoint -> the latest requests' seconds from taking them to the reply
        self.service_times: dict[str, deque[float]] = {
            endpoint: deque(maxlen=SERVICE_TIMES_KEPT) for endpoint in ENDPOINTS
        }
        self.session = open_session(settings, stop)
        try:
            self._token = self._claim_run(settings.lease_ms / 1000 + LEASE_MARGIN_S, stop)
        except BaseException:
            self.session.close()
            raise
        # DROP, not BLOCK: a frozen worker must not stall the learner's publication
        # (BLOCK waits on a full queue). Nothing depends on the push arriving: a worker
        # checks each job's policy version and queries the policy when it differs.
        self._publisher = self.session.declare_publisher(
            self.keys.policy, congestion_control=zenoh.CongestionControl.DROP
        )
        self._outgoing: queue.Queue[bytes] = queue.Queue()
        # Each endpoint's queries wait in a Zenoh channel, not a Python callback: Zenoh's
        # threads never wait on the interpreter lock, and our threads wait in `recv`
        # without it. A full channel drops its oldest query (the asker times out and asks
        # again) rather than block Zenoh's threads.
        self._queryables = {
            endpoint: self.session.declare_queryable(
                self.keys.serving_key(endpoint),
                zenoh.handlers.RingChannel(
                    BATCHES_QUEUED if endpoint == "results" else REQUESTS_QUEUED
                ),
                complete=True,
            )
            for endpoint in ENDPOINTS
        }
        self._liveliness = self.session.liveliness().declare_subscriber(
            self.keys.workers, lambda sample: self._events.put(sample), history=True
        )
        counts = {e: 1 for e in ENDPOINTS} | {"results": threads, "jobs": serve_threads}
        self._threads = [
            threading.Thread(
                target=self._serve, args=(endpoint,), name=f"pigps-{endpoint}-{i}", daemon=True
            )
            for endpoint, count in counts.items()
            for i in range(count)
        ] + [
            threading.Thread(target=self._membership, name="pigps-members", daemon=True),
            threading.Thread(target=self._publish_loop, name="pigps-publish", daemon=True),
        ]
        for t in self._threads:
            t.start()
        learner.on_policy = self.publish
        log.info("learner serving %s on %s", self.keys.root, settings.listen or settings.connect)

    def _claim_run(self, grace_s: float, stop: threading.Event | None) -> zenoh.LivelinessToken:
        """The run's learner token, once no other learner holds one: two learners serving
        one run would lease its jobs twice and split its batches between them.
        LearnerAlreadyServing if another's token is still there after `grace_s`, or if
        another learner claimed the run in the same instant and won the tie."""
        own = self.keys.learner_token(str(self.session.info.zid()))
        waiting = stop if stop is not None else threading.Event()
        deadline = time.monotonic() + grace_s
        for look in itertools.count():
            if not self._learner_tokens():
                break
            if time.monotonic() >= deadline:
                raise LearnerAlreadyServing(
                    f"another learner already serves run {self.keys.run_id!r} on this Zenoh "
                    f"network (its liveliness token under {self.keys.learner}): stop it, or "
                    "give this run another run_id"
                )
            if look == 0:
                log.warning(
                    "another learner holds %s; waiting up to %.0f s in case it has just died",
                    self.keys.learner,
                    grace_s,
                )
            if waiting.wait(0.5):
                raise SessionStopped("stopped while another learner held the run")
        token = self.session.liveliness().declare_token(own)
        if waiting.wait(LEARNER_SETTLE_S):
            token.undeclare()
            raise SessionStopped("stopped while claiming the run")
        rivals = sorted(k for k in self._learner_tokens() if k != own)
        if rivals and rivals[0] < own:
            token.undeclare()
            raise LearnerAlreadyServing(
                f"another learner claimed run {self.keys.run_id!r} in the same instant "
                f"({rivals[0]}) and keeps it: stop one of them before starting another"
            )
        return token

    def _learner_tokens(self) -> set[str]:
        """The keys of the learner tokens of this run on the network."""
        replies = self.session.liveliness().get(self.keys.learner_tokens, timeout=LEARNER_PROBE_S)
        return {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}

    def _serve(self, endpoint: str) -> None:
        channel = self._queryables[endpoint].handler
        while True:
            try:
                query = channel.recv()
            except zenoh.ZError:  # undeclared: closing
                return
            taken = time.perf_counter()
            payload = query.payload.to_bytes() if query.payload is not None else b""
            # Who asks is the key's last chunk, which access control ties to a credential.
            sender = self.keys.sender_of(endpoint, str(query.key_expr))
            try:
                query.reply(query.key_expr, self.learner.handle(endpoint, payload, sender))
            except zenoh.ZError as exc:  # the asker went away
                log.warning("could not reply on %s: %s", endpoint, exc)
            finally:
                query.drop()
                self.service_times[endpoint].append(time.perf_counter() - taken)

    def _membership(self) -> None:
        while not self._stop.is_set():
            try:
                sample = self._events.get(timeout=0.1)
            except queue.Empty:
                continue
            worker = self.keys.worker_id_of(str(sample.key_expr))
            if worker is None:
                continue
            if sample.kind == zenoh.SampleKind.DELETE:
                self.learner.worker_left(worker)
            else:
                self.learner.worker_joined(worker)

    def publish(self, policy_bytes: bytes) -> None:
        """Queue a policy publication; the compute thread never waits on the network."""
        self._outgoing.put(policy_bytes)

    def _publish_loop(self) -> None:
        while not self._stop.is_set():
            try:
                payload = self._outgoing.get(timeout=0.1)
            except queue.Empty:
                continue
            while not self._outgoing.empty():  # only the newest version matters
                payload = self._outgoing.get_nowait()
            self._publisher.put(payload)

    def close(self) -> None:
        self._stop.set()
        for q in self._queryables.values():
            q.undeclare()  # ends each serving thread's `recv`, once its request is answered
        for t in self._threads:
            t.join(timeout=2.0)
        self._liveliness.undeclare()
        self._publisher.undeclare()
        self._token.undeclare()
        self.session.close()


class StatusRefused(RuntimeError):
    """The learner answered the status request with an error (another protocol version,
    another run): its reason."""


def fetch_status(
    settings: ZenohSettings, run_id: str, timeout: float = 5.0, verifier: Verifier | None = None
) -> Status | None:
    """Ask a running learner for its status; None if no learner answered in time;
    StatusRefused if it answered with an error."""
    keys = Keys(run_id)
    with open_session(settings) as session:
        return query_status(session, keys, timeout, verifier)


def query_status(
    session: zenoh.Session, keys: Keys, timeout: float, verifier: Verifier | None = None
) -> Status | None:
    """The first status reply; checked with `verifier` when given. Without one it is
    shown unverified, signed or not (it changes nothing): `pigps status` without
    credentials, or a learner of another version refusing the request."""
    payload = encode(StatusRequest(run_id=keys.run_id))
    for reply in session.get(keys.status, payload=payload, timeout=timeout):
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            expect = (Status, ErrorReply)
            if verifier is not None:
                msg = verifier.open(data, expect, keys.run_id)
            else:
                msg = decode(data, (*expect, Signed), keys.run_id)
                if isinstance(msg, Signed):
                    msg = decode(msg.body, expect, keys.run_id)
            if isinstance(msg, ErrorReply):
                raise StatusRefused(msg.reason)
            assert isinstance(msg, Status)
            return msg
    return None


def run_router(settings: ZenohSettings, stop: threading.Event) -> None:
    """A zenoh-python session in router mode routes for clients until `stop` is set."""
    settings = settings.model_copy(update={"mode": "router"})
    with open_session(settings):
        log.info("router listening on %s", settings.listen)
        stop.wait()
