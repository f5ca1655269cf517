import socket

import pytest

# Before any test module imports mujoco: the workers package picks its GL backend (EGL),
# which mujoco reads once, at its first import (tests/workers/test_render.py needs it).
import workers  # noqa: F401
from services.config import RunConfig, load_config

SMALL = [
    "algorithm.iterations=3",
    "algorithm.init_iterations=1",
    "algorithm.n_samples=8",
    "algorithm.policy.steps=30",
    "algorithm.instances_per_iteration=3",
    "task_options.fixed_instances=2",
]


def small_config(*overrides: str) -> RunConfig:
    return load_config(overrides=[*SMALL, *overrides])


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def endpoint() -> str:
    return free_endpoint()


def ask(handler, endpoint: str, message, expect, sender: str = "w0"):
    """`message` to `handler` (a Learner or ImageCollector) as worker `sender`; its signed
    reply, opened with the handler's public key."""
    from proto.codec import encode
    from proto.keys import WORKER_ENDPOINTS
    from proto.signing import Verifier

    who = sender if endpoint in WORKER_ENDPOINTS else None
    reply = handler.handle(endpoint, encode(message), who)
    return Verifier(handler.public_key).open(reply, expect, message.run_id)


def opened(handler, reply: bytes, expect, run_id: str = "default"):
    """A signed reply of `handler`, opened."""
    from proto.signing import Verifier

    return Verifier(handler.public_key).open(reply, expect, run_id)
