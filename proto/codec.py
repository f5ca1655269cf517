"""The one codec: pydantic messages <-> msgpack bytes. Strict on the way in, never pickle."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import msgpack
from pydantic import ValidationError

from proto.messages import KINDS, Message
from proto.version import PROTOCOL_VERSION


@dataclass(frozen=True)
class Limits:
    """Upper bounds applied before and while decoding."""

    max_message_bytes: int = 64 * 1024 * 1024
    max_array_bytes: int = 64 * 1024 * 1024
    max_string: int = 4096
    max_items: int = 4096
    # Every map and array decoded, nested ones included: a message has a few dozen, and a
    # "bomb" of millions of empty containers must stop before it is built (~100 B each).
    max_containers: int = 100_000


class _TooManyContainers(Exception):
    """Raised inside msgpack's hooks to stop a decode that builds too much."""


class DecodeError(ValueError):
    """A message refused; `reason` is a short stable code to count by."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


def encode(message: Message) -> bytes:
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def decode(
    data: bytes,
    expect: Iterable[type[Message]],
    run_id: str,
    limits: Limits = Limits(),
) -> Message:
    """Decode `data` into one of the `expect`ed message types, or raise DecodeError."""
    if len(data) > limits.max_message_bytes:
        raise DecodeError("oversized", f"{len(data)} bytes > {limits.max_message_bytes}")
    built = [0]

    def count(container):
        built[0] += 1
        if built[0] > limits.max_containers:
            raise _TooManyContainers
        return container

    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=limits.max_array_bytes,
            max_str_len=limits.max_string,
            max_array_len=limits.max_items,
            max_map_len=limits.max_items,
            max_ext_len=0,
            object_hook=count,
            list_hook=count,
        )
    except _TooManyContainers:
        raise DecodeError("too_many_containers", f"over {limits.max_containers}") from None
    except Exception as exc:  # msgpack raises many types on hostile input
        raise DecodeError("malformed", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise DecodeError("malformed", f"top level is {type(obj).__name__}, not a map")
    kind = obj.get("kind")
    cls = KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError("unknown_kind", repr(kind)[:64])
    expected = tuple(expect)
    if cls not in expected:
        raise DecodeError("unexpected_kind", f"{kind} (expected {[c.__name__ for c in expected]})")
    if obj.get("protocol_version") != PROTOCOL_VERSION:
        raise DecodeError(
            "protocol_version", f"{obj.get('protocol_version')!r} != {PROTOCOL_VERSION}"
        )
    if obj.get("run_id") != run_id:
        raise DecodeError("run_id", f"{str(obj.get('run_id'))[:64]!r} is not this run")
    try:
        return cls.model_validate(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise DecodeError("schema", f"{where}: {first.get('msg', '')}"[:300]) from None
