"""The learner's PI² steps in a process of their own (`service.pi2_process`).

`pigps.pi2.pi2_step` is the learner's costliest work per batch, and all of it holds the
interpreter lock: in the learner's process it makes the threads that answer leases and
take batches wait (docs/benchmarks.md, "Many workers"). Here it runs in a child process
(spawned: a Zenoh session does not survive a fork), which the learner's compute thread
waits on without the lock. The child runs the same function on the same arrays, so every
number is as in process. The arrays go over a pipe between the learner and its own
child, never over the network. Should the child die, the step runs in process instead
and the child is started again for the next one.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
from multiprocessing.connection import Connection
from typing import Any

from pigps.pi2 import PI2Result, pi2_step
from pigps.threads import pin_blas_threads

log = logging.getLogger("pigps.pi2_process")


def _serve(conn: Connection, blas_threads: int) -> None:
    """The child: PI² steps until the pipe closes; each reply is (ok, result or error)."""
    pin_blas_threads(blas_threads)  # the learner's count: a limit set at run time is not inherited
    while True:
        try:
            args, kwargs = conn.recv()
        except (EOFError, OSError):
            return
        try:
            reply: tuple[bool, Any] = (True, pi2_step(*args, **kwargs))
        except ValueError as exc:
            reply = (False, str(exc))
        conn.send(reply)


class Pi2Process:
    """A callable with `pi2_step`'s signature that runs it in a child process."""

    def __init__(self, blas_threads: int = 1) -> None:
        self.blas_threads = blas_threads
        self._lock = threading.Lock()
        self._conn: Connection | None = None
        self._child: mp.process.BaseProcess | None = None
        self.steps = 0  # run by a child
        self.fallbacks = 0  # run in process because the child had died

    def _start(self) -> Connection:
        context = mp.get_context("spawn")
        parent, child = context.Pipe()
        process = context.Process(
            target=_serve, args=(child, self.blas_threads), daemon=True, name="pigps-pi2"
        )
        process.start()
        child.close()
        self._conn, self._child = parent, process
        return parent

    def __call__(self, *args: Any, **kwargs: Any) -> PI2Result:
        with self._lock:
            try:
                conn = self._conn or self._start()
                conn.send((args, kwargs))
                ok, value = conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                log.warning("the PI² process is gone (%s): this step runs in process", exc)
                self.fallbacks += 1
                self._discard()
                return pi2_step(*args, **kwargs)
        if not ok:
            raise ValueError(value)
        self.steps += 1
        return value

    def _discard(self) -> None:
        if self._conn is not None:
            self._conn.close()
        if self._child is not None:
            self._child.join(timeout=5)
            if self._child.is_alive():
                self._child.kill()
        self._conn = self._child = None

    def close(self) -> None:
        with self._lock:
            self._discard()
