"""`pigps train`: the learner and N workers as separate processes on this machine.

The embedded default: Zenoh peers on loopback, the learner listening on a free port,
the workers connecting to it, no router, no multicast. Progress comes from the
learner's status queryable; Ctrl-C, SIGTERM or SIGHUP to the launcher (or the end of
training) stops every process.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from proto.keys import Keys
from proto.messages import Status
from proto.session import open_session
from proto.settings import ZenohSettings
from services.checkpoint import DEMOS, VISION
from services.config import RunConfig, save_config
from services.credentials import client_side, load_verifier, make_bundle
from services.jobs import round_split, split_samples
from services.rundir import lock_run_dir
from services.transport import StatusRefused, query_status

log = logging.getLogger("pigps.launcher")
CREDENTIALS = "credentials"  # the run's bundle (services.credentials), in its directory
_CLI = [sys.executable, "-m", "services.cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def local_config(config: RunConfig, port: int) -> RunConfig:
    """The run's config with the learner listening on, and the workers connecting to, `port`.

    The workers start before the learner listens (during the demonstrations), so on the
    loopback they try every 100 ms: with the retry's usual doubling to 1 s they joined
    0.32 s after the learner opened, on average (`python -m benchmarks.bench_service
    --join`), against 0.06 s."""
    endpoint = f"tcp/127.0.0.1:{port}"
    worker = {"connect": [endpoint], "connect_retry_max_ms": 100}
    return config.model_copy(
        update={
            "learner_zenoh": config.learner_zenoh.model_copy(update={"listen": [endpoint]}),
            "worker_zenoh": config.worker_zenoh.model_copy(update=worker),
        }
    )


def _stop(procs: list[subprocess.Popen], grace_s: float, natural_s: float = 0.0) -> None:
    """Let processes exit for `natural_s`, then SIGTERM, then SIGKILL after `grace_s`."""
    deadline = time.monotonic() + natural_s
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class _Terminated(Exception):
    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _stop_exception(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else _Terminated(signum)


@contextlib.contextmanager
def _termination_raises() -> Iterator[Callable[[], contextlib.AbstractContextManager]]:
    """Inside, the first SIGINT, SIGTERM or SIGHUP raises KeyboardInterrupt or _Terminated
    (later ones are ignored, so a second Ctrl-C cannot cut the stopping short): by
    default SIGTERM and SIGHUP end the launcher at once and leave its learner and
    workers running. Yields `deferred`: a signal during `with deferred():` is raised
    when the block ends, so a child started there is on the stop list first."""
    if threading.current_thread() is not threading.main_thread():
        yield contextlib.nullcontext  # signal handlers can only be set from the main thread
        return
    watched = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    held: list[int] = []
    deferring = False

    def terminate(signum: int, frame: object) -> None:
        for s in watched:
            signal.signal(s, signal.SIG_IGN)
        if deferring:
            held.append(signum)
            return
        raise _stop_exception(signum)

    @contextlib.contextmanager
    def deferred() -> Iterator[None]:
        nonlocal deferring
        deferring = True
        try:
            yield
        finally:
            deferring = False
        if held:
            raise _stop_exception(held[0])

    previous = {s: signal.signal(s, terminate) for s in watched}
    try:
        yield deferred
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _describe(status: Status | None) -> str:
    if status is None:
        return "waiting for the learner"
    success = "-" if status.last_success_rate is None else f"{status.last_success_rate:.0%}"
    return (
        f"{status.phase:<12} success {success:>4}  {status.samples_per_s:6.1f} samples/s  "
        f"workers {len(status.live_workers)}  jobs {status.jobs_in_flight} in flight"
        + ("  DIVERGING" if status.warning else "")
    )


def jobs_per_round(config: RunConfig, workers: int) -> int:
    """The jobs of a global-sampling round with `workers` live (`Learner._round_split`)."""
    instances, n = config.algorithm.instances_per_iteration, config.algorithm.n_samples
    setting = config.service.samples_per_job
    split = round_split(setting, workers, instances, n, config.may_split_jobs())
    return sum(1 if most is None else len(split_samples(n, most)) for most in split)


def launch(
    config: RunConfig,
    run_dir: Path,
    workers: int,
    log_level: str = "INFO",
    console: Console | None = None,
) -> int:
    """Run a whole training locally; returns the learner's exit code (0 when done).
    RunDirInUse, before anything is written, if a learner serves `run_dir` already."""
    lock_run_dir(run_dir).release()  # its learner takes the lock; this only looks
    console = console or Console(stderr=True)
    jobs = jobs_per_round(config, workers)
    if workers > jobs:
        console.print(
            f"[yellow]{workers} workers for {jobs} jobs an iteration "
            f"({config.algorithm.instances_per_iteration} instances, service.samples_per_job="
            f"{config.service.samples_per_job}): {workers - jobs} will sit idle"
        )
    config = local_config(config, free_port())
    config_path = save_config(config, run_dir)
    common = ["--config", str(config_path), "--log-level", log_level]
    # Each worker logs in with its own password, and verifies the learner's signature.
    bundle = run_dir / CREDENTIALS
    ids = [f"worker-{i}" for i in range(workers)]
    make_bundle(bundle, ids)
    secured = ["--credentials", str(bundle)]

    procs: list[subprocess.Popen] = []
    with _termination_raises() as deferred:

        def start(args: list[str], log_name: str) -> subprocess.Popen:
            out = (run_dir / log_name).open("ab")
            with deferred():
                proc = subprocess.Popen(
                    [*_CLI, *args, *common], stdout=out, stderr=subprocess.STDOUT
                )
                procs.append(proc)
            return proc

        def start_workers() -> list[subprocess.Popen]:
            return [start(["worker", "--id", w, *secured], f"{w}.log") for w in ids]

        try:
            # Workers start up (imports, a simulator) while the demonstrations are recorded
            # and wait for the learner, so its first iteration does not wait for them;
            # pre-training runs workers of its own first.
            pool = [] if _needs_pretrain(config, run_dir) else start_workers()
            code = _record_demos(config, config_path, run_dir, console)
            if code == 0:
                code = _pretrain(config, config_path, run_dir, workers, console)
            if code != 0:
                _stop(procs, grace_s=10.0)
                return code
            learner = start(
                ["learner", "--run-dir", str(run_dir), "--no-log-file", *secured], "learner.log"
            )
            pool = pool or start_workers()
            (run_dir / "processes.json").write_text(
                json.dumps({"learner": learner.pid, "workers": [p.pid for p in pool]})
            )
            _watch(config, learner, pool, console, bundle)
        except (KeyboardInterrupt, _Terminated) as stop:
            why = "interrupted" if isinstance(stop, KeyboardInterrupt) else f"{stop} received"
            console.print(f"[yellow]{why}: stopping the learner and the workers")
            _stop(procs, grace_s=10.0)
            return 128 + (stop.signum if isinstance(stop, _Terminated) else signal.SIGINT)
        except BaseException:  # e.g. a worker that cannot start: stop those that did
            _stop(procs, grace_s=10.0)
            raise
    # Training is over: workers hear 'done' and exit; stop any that do not.
    _stop([p for p in procs if p is not learner], grace_s=10.0, natural_s=10.0)
    code = learner.wait()
    if code == 0:
        console.print(f"training done: run directory {run_dir}", soft_wrap=True)
    else:
        console.print(
            f"[red]learner exited with {code}: see {run_dir / 'learner.log'}", soft_wrap=True
        )
    return code


def _record_demos(config: RunConfig, config_path: Path, run_dir: Path, console: Console) -> int:
    """Record the task's demonstrations into the run directory unless they are there."""
    definition = config.task_definition()
    if definition.initial_controllers is not None or (run_dir / DEMOS).exists():
        return 0
    console.print(f"recording the {config.task} demonstrations")
    demos = subprocess.run(
        [*_CLI, "demos", "--config", str(config_path), "--run-dir", str(run_dir)],
        capture_output=True,
        text=True,
    )
    if demos.returncode != 0:
        console.print(f"[red]recording the demonstrations failed:\n{demos.stderr[-2000:]}")
    return demos.returncode


def _needs_pretrain(config: RunConfig, run_dir: Path) -> bool:
    """A camera run whose run directory has no trained vision layers yet."""
    vision = getattr(config.task_options, "observation", "state") == "vision"
    return vision and not (run_dir / VISION).exists()


def _pretrain(
    config: RunConfig, config_path: Path, run_dir: Path, workers: int, console: Console
) -> int:
    """Pre-train a camera run's vision layers into the run directory unless they are there."""
    if not _needs_pretrain(config, run_dir):
        return 0
    console.print(f"pre-training the {config.task} vision layers (pigps pretrain)")
    args = ["pretrain", config.task, "--config", str(config_path), "--run-dir", str(run_dir)]
    done = subprocess.run([*_CLI, *args, "--workers", str(workers)], capture_output=True, text=True)
    if done.returncode != 0:
        console.print(f"[red]pre-training failed:\n{done.stderr[-2000:]}")
    else:
        summary = json.loads(done.stdout)
        for d in summary.get("diverged", []):  # absent in older caches
            console.print(f"[yellow]{d['error']}: trained again at half the learning rate")
        objects = summary.get("by_kind", {}).get("objects")  # absent in older caches
        at_rest = ""
        if objects:
            at_rest = f"; {100 * objects['object_error_m']:.1f} cm on the object images"
        console.print(
            f"vision layers: held-out error {100 * summary['object_error_m']:.1f} cm (object), "
            f"{100 * summary['hand_error_m']:.1f} cm (hand) on {summary['held_out']} images"
            + at_rest,
            soft_wrap=True,
        )
    return done.returncode


def _watch(
    config: RunConfig,
    learner: subprocess.Popen,
    pool: list[subprocess.Popen],
    console: Console,
    bundle: Path | None = None,
) -> None:
    """Progress from the learner's status until the learner exits: a bar on a terminal,
    a line per iteration (and phase) in a log, which a bar would cut to its width."""
    keys = Keys(config.run_id)
    watcher = ZenohSettings(connect=list(config.worker_zenoh.connect))
    verifier = None
    if bundle is not None:  # log in as the monitor; check the learner's signature
        watcher = client_side(watcher, bundle, "monitor")
        verifier = load_verifier(str(bundle))
    total = config.algorithm.iterations
    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(watcher))
        progress = bar = None
        if console.is_terminal:
            progress = stack.enter_context(
                Progress(
                    TextColumn("[bold]{task.fields[task_name]}"),
                    BarColumn(),
                    TextColumn("iteration {task.completed}/{task.total}"),
                    TextColumn("{task.description}"),
                    TimeElapsedColumn(),
                    console=console,
                )
            )
            bar = progress.add_task("starting", total=total, task_name=config.task)
        status: Status | None = None
        refused, said, warned = False, None, ""
        while learner.poll() is None:
            if not refused:
                try:
                    status = query_status(session, keys, 1.0, verifier) or status
                except StatusRefused as exc:  # e.g. the learner runs other pigps code
                    refused = True
                    console.print(
                        f"[red]the learner refused the status request ({exc}); "
                        "training goes on without progress"
                    )
            if status is not None and status.warning and status.warning != warned:
                warned = status.warning
                console.print(f"[red]warning: {warned}", soft_wrap=True)
            if progress is not None:
                if status is not None:
                    progress.update(bar, completed=status.iteration)
                progress.update(bar, description=_describe(status))
            elif status is not None and (status.iteration, status.phase) != said:
                said = (status.iteration, status.phase)
                console.print(
                    f"{config.task} iteration {status.iteration}/{total}  {_describe(status)}",
                    soft_wrap=True,
                )
            if any(p.poll() is not None and p.returncode != 0 for p in pool):
                dead = [p.pid for p in pool if p.poll() is not None and p.returncode != 0]
                console.print(f"[yellow]worker process(es) {dead} exited with an error")
                pool = [p for p in pool if p.poll() is None]
            time.sleep(0.5)
