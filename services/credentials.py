"""Credentials of a deployment: one user and password per worker, the access rules that
tie each worker's credential to its own keys, and the learner's signing key.

`make_bundle(DIR, workers)` writes (mode 600, never committed):

- `users.txt`: the `user:password` dictionary of whoever accepts connections (the learner
  on the loopback default, the router across hosts);
- `access.json`: that side's Zenoh settings: the dictionary and the access rules;
- `learner.json`, `monitor.json`, `worker-<id>.json`: each client's user and password;
- `learner-signing.pem` and `learner.pub`: the key the learner signs everything with,
  and the public half every worker verifies with.

A `*.json` here is a map of Zenoh config paths to values (`ZenohSettings.credentials_file`),
applied after the session's own settings. Running it again adds new workers and keeps
every existing password; `rotate` gives the named workers new ones and touches no other.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from pathlib import Path

from proto.keys import WORKER_ENDPOINTS, check_name
from proto.settings import ZenohSettings
from proto.signing import Signer, Verifier

SIGNING_KEY = "learner-signing.pem"
PUBLIC_KEY = "learner.pub"
USERS = "users.txt"
ACCESS = "access.json"
RESERVED = ("learner", "monitor")


def _write_private(path: Path, data: bytes) -> None:
    """Write `data` readable by its owner only, replacing `path` atomically."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    tmp.replace(path)


def load_signer(path: Path, run_id: str, create: bool = False) -> Signer:
    """The signing key at `path` (PEM); made, with its `learner.pub` beside it, if absent
    and `create`."""
    if path.exists():
        return Signer.from_pem(path.read_bytes(), run_id)
    if not create:
        raise FileNotFoundError(f"no signing key at {path}: make one with `pigps credentials`")
    signer = Signer.generate(run_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_private(path, signer.pem())
    (path.parent / PUBLIC_KEY).write_text(signer.public_hex + "\n")
    return signer


def run_signer(run_dir: Path, run_id: str) -> Signer:
    """A run's own signing key, made on its first start (no credentials bundle given)."""
    return load_signer(run_dir / SIGNING_KEY, run_id, create=True)


def load_verifier(key: str) -> Verifier:
    """A learner's public key given as hex, as a file of hex, or as a credentials bundle
    (a directory holding `learner.pub`)."""
    path = Path(key)
    if path.is_dir():
        path = path / PUBLIC_KEY
    if path.is_file():
        return Verifier.from_file(path)
    try:
        return Verifier(key)
    except ValueError:
        raise ValueError(
            f"--learner-key {key!r} is neither a file, a credentials directory nor a key in hex"
        ) from None


def _rules(workers: Iterable[str]) -> dict:
    """Zenoh access control: the learner may do anything under pigps/; each worker may
    ask on its own keys and the shared ones, hold its own liveliness token and receive
    policies; the monitor may ask for status. Everything else is denied."""

    def rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict:
        return {
            "id": rid,
            "messages": messages,
            "flows": flows,
            "permission": "allow",
            "key_exprs": keys,
        }

    shared = ["pigps/*/policy", "pigps/*/status", "pigps/*/vision"]
    rules = [
        rule(
            "learner",
            [
                "put",
                "delete",
                "declare_subscriber",
                "declare_queryable",
                "query",
                "reply",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            ["ingress", "egress"],
            ["pigps/**"],
        ),
        # What reaches a worker or the monitor from the learner: its declarations, its
        # policy publications.
        rule(
            "from-learner",
            ["declare_queryable", "declare_liveliness_subscriber"],
            ["egress"],
            ["pigps/**"],
        ),
        rule("policy-out", ["put"], ["egress"], ["pigps/*/policy"]),
        rule("shared-ask", ["query"], ["ingress"], shared),
        rule("shared-answer", ["reply"], ["egress"], shared),
        rule("policy-listen", ["declare_subscriber"], ["ingress"], ["pigps/*/policy"]),
        rule("status-ask", ["query"], ["ingress"], ["pigps/*/status"]),
        rule("status-answer", ["reply"], ["egress"], ["pigps/*/status"]),
    ]
    subjects = [
        {"id": "learner", "usernames": ["learner"]},
        {"id": "monitor", "usernames": ["monitor"]},
    ]
    policies = [
        {"rules": ["learner"], "subjects": ["learner"]},
        {"rules": ["from-learner", "status-ask", "status-answer"], "subjects": ["monitor"]},
    ]
    common = ["from-learner", "policy-out", "shared-ask", "shared-answer", "policy-listen"]
    for worker in workers:
        own = [f"pigps/*/{endpoint}/{worker}" for endpoint in WORKER_ENDPOINTS]
        rules += [
            rule(f"ask-{worker}", ["query"], ["ingress"], own),
            rule(f"answer-{worker}", ["reply"], ["egress"], own),
            rule(
                f"token-{worker}", ["liveliness_token"], ["ingress"], [f"pigps/*/workers/{worker}"]
            ),
        ]
        subjects.append({"id": f"worker-{worker}", "usernames": [worker]})
        policies.append(
            {
                "rules": [*common, f"ask-{worker}", f"answer-{worker}", f"token-{worker}"],
                "subjects": [f"worker-{worker}"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _read_users(path: Path) -> dict[str, str]:
    if not path.exists():
        return {}
    users = {}
    for line in path.read_text().splitlines():
        user, sep, password = line.partition(":")
        if sep:
            users[user] = password
    return users


def make_bundle(out: Path, workers: Iterable[str], rotate: Iterable[str] = ()) -> list[str]:
    """Write (or extend) the credentials bundle in `out` for `workers`; give the workers
    of `rotate` new passwords. Returns every worker the bundle now holds."""
    workers, rotate = list(workers), set(rotate)
    for worker in [*workers, *rotate]:
        check_name("worker id", worker)
        if worker in RESERVED:
            raise ValueError(f"{worker!r} is reserved; name the worker otherwise")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    users = _read_users(out / USERS)
    unknown = rotate - set(users)
    if unknown:
        raise ValueError(f"no credentials to rotate for {sorted(unknown)} in {out}")
    for user in [*RESERVED, *workers]:
        if user not in users:
            users[user] = secrets.token_urlsafe(24)
    for user in rotate:
        users[user] = secrets.token_urlsafe(24)
    _write_private(out / USERS, "".join(f"{u}:{p}\n" for u, p in users.items()).encode())
    known = [u for u in users if u not in RESERVED]

    def client(user: str) -> bytes:
        auth = {"user": user, "password": users[user]}
        return json.dumps({"transport/auth/usrpwd": auth}, indent=2).encode()

    for user in RESERVED:
        _write_private(out / f"{user}.json", client(user))
    for worker in known:
        if worker in workers or worker in rotate or not (out / f"worker-{worker}.json").exists():
            _write_private(out / f"worker-{worker}.json", client(worker))
    access = {
        "transport/auth/usrpwd": {"dictionary_file": USERS},  # beside this file
        "access_control": _rules(known),
    }
    _write_private(out / ACCESS, json.dumps(access, indent=2).encode())
    load_signer(out / SIGNING_KEY, "bundle", create=True)
    return known


def worker_file(bundle: Path, worker: str) -> Path:
    path = bundle / f"worker-{check_name('worker id', worker)}.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{bundle} holds no credentials for worker {worker!r}: add them with "
            f"`pigps credentials {bundle} --workers {worker}`"
        )
    return path


def listening_side(settings: ZenohSettings, bundle: Path) -> ZenohSettings:
    """Settings of whoever accepts connections (the loopback learner, the router): the
    dictionary and the access rules; a learner that connects to a router instead logs in
    as `learner`."""
    accepts = settings.mode == "router" or (settings.mode == "peer" and bool(settings.listen))
    name = ACCESS if accepts else "learner.json"
    return settings.model_copy(update={"credentials_file": _bundle_file(bundle, name)})


def client_side(settings: ZenohSettings, bundle: Path, user: str) -> ZenohSettings:
    """Settings of a worker (`user` is its id) or of the monitor (`pigps status`)."""
    name = "monitor.json" if user == "monitor" else worker_file(bundle, user).name
    return settings.model_copy(update={"credentials_file": _bundle_file(bundle, name)})


def _bundle_file(bundle: Path, name: str) -> Path:
    path = (bundle / name).resolve()
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: make the bundle with `pigps credentials`")
    return path
