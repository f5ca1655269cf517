"""How to reach the other side: Zenoh session settings as plain data (no zenoh import)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohSettings(BaseModel):
    """The embedded default: peers on loopback, the learner listening, no router, no scouting."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode.")
    listen: list[str] = Field(
        default_factory=list,
        description="Endpoints to listen on; none: nowhere, unless config_file says where.",
    )
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to.")
    multicast_scouting: bool = Field(False, description="Discover peers by UDP multicast.")
    gossip: bool = Field(
        False,
        description=(
            "Peers pass on each other's addresses and connect to one another (Zenoh's "
            "default). Off: a session reaches only its `connect` endpoints, so workers do "
            "not mesh (128 meshed worker peers spent ~170 CPU ms a job, docs/benchmarks.md)."
        ),
    )
    lease_ms: int = Field(
        10_000, ge=500, description="Link lease: a silent peer is dropped after this long."
    )
    connect_retry_max_ms: int = Field(
        1000,
        ge=100,
        description=(
            "Longest wait between two tries to reach a `connect` endpoint that does not "
            "answer (from 100 ms, doubling): how soon a worker started before its learner, "
            "or cut off from it, gets through. Zenoh's own default is 4000."
        ),
    )
    shared_memory: bool = Field(
        False,
        description=(
            "Zenoh's shared-memory transport (its default): messages over 3 KB between "
            "sessions on one host go through a 16 MB pool each session locks in memory. "
            "Off: 128 workers on one host cost 4-7 CPU ms a job against 10-17 "
            "(docs/benchmarks.md)."
        ),
    )
    max_message_bytes: int = Field(
        256 * 1024 * 1024, ge=1024, description="Largest message a link accepts."
    )
    config_file: Path | None = Field(
        None,
        description=(
            "A Zenoh JSON5 config (TLS, user/password, access control) loaded first; "
            "the fields above are applied on top of it."
        ),
    )
    credentials_file: Path | None = Field(
        None,
        description=(
            "A JSON map of Zenoh config paths to values (user and password, the access "
            "rules) written by `pigps credentials`; applied last."
        ),
    )

    def items(self) -> list[tuple[str, str]]:
        """(key, JSON5 value) pairs for `zenoh.Config.insert_json5`."""
        pairs = [
            ("mode", json.dumps(self.mode)),
            ("scouting/multicast/enabled", json.dumps(self.multicast_scouting)),
            ("scouting/gossip/enabled", json.dumps(self.gossip)),
            ("transport/link/tx/lease", json.dumps(self.lease_ms)),
            ("transport/link/tx/keep_alive", json.dumps(4)),
            ("transport/link/rx/max_message_size", json.dumps(self.max_message_bytes)),
            ("transport/shared_memory/enabled", json.dumps(self.shared_memory)),
        ]
        if self.listen or self.config_file is None:
            # Even none: Zenoh's default has a peer listen on every interface.
            pairs.append(("listen/endpoints", json.dumps(self.listen)))
        if self.connect:
            pairs.append(("connect/endpoints", json.dumps(self.connect)))
            retry = {
                "period_init_ms": min(100, self.connect_retry_max_ms),
                "period_max_ms": self.connect_retry_max_ms,
                "period_increase_factor": 2,
            }
            pairs.append(("connect/retry", json.dumps(retry)))
        return pairs
