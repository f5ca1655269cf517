"""The one Zenoh config builder: `ZenohSettings` -> an open session, for both sides.

The learner's (`services.transport`) and the workers' (`workers.transport`) sessions, the
router and `pigps status` all open theirs here, so a setting means the same everywhere.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import zenoh

from proto.settings import ZenohSettings

log = logging.getLogger("pigps.session")
WARN_EVERY_S = 10.0  # while no router answers, how often a waiting session says so


class SessionStopped(RuntimeError):
    """Stopped while waiting: for a router to answer (`open_session` with `stop`), or
    for another learner's token to go (`services.transport.LearnerServer`)."""


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The JSON5 file of `settings.config_file` (TLS, users, ACL), if any, with the
    settings' own fields applied on top, then those of `settings.credentials_file`."""
    if settings.config_file is not None:
        conf = zenoh.Config.from_file(str(settings.config_file))
    else:
        conf = zenoh.Config()
    for key, value in settings.items():
        conf.insert_json5(key, value)
    if settings.credentials_file is not None:
        try:
            overlay = json.loads(settings.credentials_file.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"credentials file {settings.credentials_file}: {exc}") from None
        if not isinstance(overlay, dict):
            raise ValueError(f"credentials file {settings.credentials_file}: not a JSON map")
        for key, value in overlay.items():
            auth = value if key == "transport/auth/usrpwd" and isinstance(value, dict) else {}
            if "dictionary_file" in auth:  # relative to the file: a bundle may be moved
                path = settings.credentials_file.parent / str(auth["dictionary_file"])
                value = {**auth, "dictionary_file": str(path.resolve())}
            conf.insert_json5(key, json.dumps(value))
    return conf


def connect_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a session of `conf` connects to, wherever they were set: the JSON5
    file of a deployment or the settings' `connect`."""
    endpoints = json.loads(conf.get_json("connect/endpoints"))
    if isinstance(endpoints, dict):  # Zenoh also takes them per mode: {router: [...], ...}
        endpoints = [e for mode in endpoints.values() for e in mode]
    return [str(e) for e in endpoints]


def open_session(settings: ZenohSettings, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a session. A client's open fails at once when no router answers (Zenoh's
    `connect/timeout_ms` is 0 for clients); with `stop` it retries instead, from 100 ms
    doubling to `connect_retry_max_ms`, until a router answers or `stop` is set
    (`SessionStopped`), as a peer waits for its learner: workers may start before their
    router, or while it is down."""
    if stop is None or settings.mode != "client":
        return zenoh.open(zenoh_config(settings))
    wait, since, warned = 0.1, time.monotonic(), -WARN_EVERY_S
    where = ", ".join(connect_endpoints(zenoh_config(settings))) or "(no connect endpoints)"
    while True:
        try:
            return zenoh.open(zenoh_config(settings))
        except zenoh.ZError as exc:
            # zenoh-python has one error type; only "no endpoint answered" is worth a retry.
            if "Unable to connect" not in str(exc):
                raise
            waited = time.monotonic() - since
            if waited - warned >= WARN_EVERY_S:
                log.warning("no router answers at %s yet (%.0f s); retrying", where, waited)
                warned = waited
        if stop.wait(wait):
            raise SessionStopped(f"stopped before a router answered at {where}")
        wait = min(2 * wait, settings.connect_retry_max_ms / 1000)
