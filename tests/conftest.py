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
