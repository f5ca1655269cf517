"""The `pigps` command line: thin wrappers over the services.

The product's commands live here; other packages add theirs through the `pigps.cli`
entry point group (the lab's experiments and diagnostics: `lab.cli.register`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from services.cli_support import (
    ConfigOpt,
    CredentialsOpt,
    LogOpt,
    RunDirArg,
    SetOpt,
    check_task,
    load_plugins,
    load_run_config,
    stop_event,
)
from services.eval_defaults import EVAL_POSES, SPLITS, split_of

app = typer.Typer(
    help="Path Integral Guided Policy Search as a distributed rollout service.",
    no_args_is_help=True,
    add_completion=False,
)


@app.command()
def train(
    task: Annotated[str, typer.Argument(help="A task of `pigps tasks`: door, gym:Reacher-v5...")],
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, max=256)] = 2,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    run_dir: Annotated[Path | None, typer.Option(help="Run directory (resumes one).")] = None,
    log_level: LogOpt = "INFO",
    evaluate: Annotated[bool, typer.Option(help="Evaluate the final policy at the end.")] = True,
) -> None:
    """Train locally: the learner and N worker processes, Zenoh peers on loopback."""
    from services.launcher import launch
    from services.rundir import RunDirInUse

    check_task(task)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    from proto.keys import name_from

    cfg = load_run_config(config, [f"run_id={name_from(task)}-{stamp}", *(set_ or [])], task)
    run_dir = run_dir or Path("runs") / cfg.run_id
    try:
        code = launch(cfg, run_dir, workers, log_level=log_level)
    except RunDirInUse as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    if code == 0 and evaluate:
        from services.summary import summarise_run

        ordered = cfg.task_definition().spec.instances.ordered
        where = "test poses" if ordered else "test instances"
        typer.echo(f"evaluating the final policy on the {where}", err=True)
        typer.echo(summarise_run(run_dir))
    raise typer.Exit(code)


@app.command()
def pretrain(
    task: Annotated[str, typer.Argument(help="door or bottle.")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    run_dir: Annotated[
        Path | None, typer.Option(help="Run directory (runs/pretrain-TASK).")
    ] = None,
    data_dir: Annotated[Path, typer.Option(help="Image cache.")] = Path("runs/datasets"),
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, max=256)] = 2,
) -> None:
    """Pre-train the vision layers: render labelled camera images, fit the paper's CNN."""
    from rich.console import Console
    from rich.progress import Progress

    from services.pretrain import pretrain_run

    if task not in ("door", "bottle"):
        raise typer.BadParameter(f"task must be door or bottle, got {task!r}", param_hint="TASK")
    cfg = load_run_config(config, set_, task)
    run_dir = run_dir or Path("runs") / f"pretrain-{task}"
    with Progress(console=Console(stderr=True)) as progress:
        images = progress.add_task("rendering images", total=None)
        epochs = progress.add_task("pre-training", total=cfg.vision.epochs)

        def epoch(i: int, loss: float, obj: float, hand: float) -> None:
            progress.update(
                epochs,
                completed=i,
                description=f"pre-training: held-out error "
                f"{100 * obj:.1f} cm object, {100 * hand:.1f} cm hand",
            )

        try:
            summary = pretrain_run(
                cfg,
                run_dir,
                data_dir,
                workers,
                on_batch=lambda d, n: progress.update(images, completed=d, total=n),
                on_epoch=epoch,
            )
        except FloatingPointError as exc:  # diverged: the images are cached, the layers not
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
    typer.echo(json.dumps(summary, indent=1))


@app.command()
def demos(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    run_dir: Annotated[
        Path, typer.Option(help="Run directory to write demos.safetensors into.")
    ] = Path("runs/default"),
) -> None:
    """Record the scripted demonstrations of the run's task (its initial controllers)."""
    from workers.demos import record_run_demos

    poses, success = record_run_demos(load_run_config(config, set_), run_dir)
    if not success.all():
        failed = [list(p) for p, ok in zip(poses, success, strict=True) if not ok]
        typer.echo(f"warning: demonstrations failed on poses {failed}", err=True)
    typer.echo(f"recorded {len(poses)} demonstrations ({success.mean():.0%} succeed) in {run_dir}")


@app.command()
def learner(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    run_dir: Annotated[
        Path, typer.Option(help="Run directory: config, checkpoints, metrics.")
    ] = Path("runs/default"),
    log_file: Annotated[bool, typer.Option(help="Also log to RUN_DIR/learner.log.")] = True,
    credentials: CredentialsOpt = None,
    log_level: LogOpt = "INFO",
) -> None:
    """Serve a run: hand out rollout jobs, run PI² and the global fit, publish policies."""
    import torch

    from pigps.threads import pin_blas_threads
    from services.logs import setup_logging
    from services.rundir import RunDirInUse
    from services.serve import serve_learner

    cfg = load_run_config(config, set_)
    setup_logging(log_level, run_dir / "learner.log" if log_file else None)
    torch.set_num_threads(1)  # PI² steps beside the rollouts; the fit: fit_thread_count()
    pin_blas_threads(cfg.service.blas_threads)
    try:
        learner = serve_learner(cfg, run_dir, stop_event(), credentials)
    except RunDirInUse as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    raise typer.Exit(0 if learner.algo.done else 1)


@app.command()
def worker(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    id_: Annotated[str | None, typer.Option("--id", help="Worker id (default: host-pid).")] = None,
    max_jobs: Annotated[int | None, typer.Option(min=1, help="Exit after this many jobs.")] = None,
    credentials: CredentialsOpt = None,
    learner_key: Annotated[
        str | None,
        typer.Option(
            help="The learner's public key (hex, or a file of it: RUN_DIR/learner.pub) "
            "when there is no credentials bundle."
        ),
    ] = None,
    log_level: LogOpt = "INFO",
) -> None:
    """Serve rollouts: pull jobs from the learner, simulate, submit until acked."""
    from proto.keys import check_name
    from services.config import named_task
    from services.credentials import client_side, load_verifier
    from services.logs import setup_logging
    from workers.main import default_worker_id, serve_worker

    cfg = load_run_config(config, set_)
    worker_id = id_ or default_worker_id()
    try:
        check_name("worker id", worker_id)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--id") from None
    settings = cfg.worker_zenoh
    try:
        if credentials is not None:
            settings = client_side(settings, credentials, worker_id)
            verifier = load_verifier(learner_key or str(credentials))
        elif learner_key is not None:
            verifier = load_verifier(learner_key)
        else:
            raise typer.BadParameter(
                "a worker verifies everything the learner sends: give --credentials DIR "
                "(a bundle of `pigps credentials`) or --learner-key (RUN_DIR/learner.pub)",
                param_hint="--credentials",
            )
    except (ValueError, FileNotFoundError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--credentials") from None
    setup_logging(log_level)
    stats = serve_worker(
        settings,
        cfg.run_id,
        worker_id,
        verifier,
        stop_event(),
        timeout=cfg.service.query_timeout_s,
        max_jobs=max_jobs,
        expected_task=(task := named_task(config, set_)),
        expected_options=cfg.task_options.model_dump() if task is not None else None,
    )
    typer.echo(json.dumps(stats.__dict__), err=True)


@app.command()
def router(
    listen: Annotated[list[str] | None, typer.Option(help="Endpoint(s) to listen on.")] = None,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(exists=True, dir_okay=False, help="Zenoh JSON5 config: TLS, users, ACL."),
    ] = None,
    credentials: CredentialsOpt = None,
    log_level: LogOpt = "INFO",
) -> None:
    """A Zenoh router for runs across hosts (a zenoh-python session in router mode)."""
    from proto.settings import ZenohSettings
    from services.credentials import listening_side
    from services.logs import setup_logging
    from services.transport import run_router

    setup_logging(log_level)
    settings = ZenohSettings(
        mode="router", listen=listen or ["tcp/0.0.0.0:7447"], config_file=zenoh_config
    )
    if credentials is not None:
        settings = listening_side(settings, credentials)
    run_router(settings, stop_event())


@app.command()
def credentials(
    bundle: Annotated[Path, typer.Argument(help="Directory to write (or extend) the bundle in.")],
    workers: Annotated[
        str, typer.Option(help="Worker ids (a,b,c) or a count N (worker-0 .. worker-N-1).")
    ] = "",
    rotate: Annotated[
        str, typer.Option(help="Worker ids to give new passwords; no other changes.")
    ] = "",
) -> None:
    """Make per-worker credentials: passwords, the access rules tying each worker to its
    own keys, and the learner's signing key (mode 600; never commit the directory)."""
    from services.credentials import make_bundle

    ids = [f"worker-{i}" for i in range(int(workers))] if workers.isdigit() else workers.split(",")
    try:
        known = make_bundle(bundle, [w for w in ids if w], [w for w in rotate.split(",") if w])
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo(f"{bundle}: credentials for {len(known)} worker(s): {', '.join(known)}")


@app.command()
def status(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the raw status as JSON.")] = False,
    timeout: Annotated[float, typer.Option(min=0.1)] = 5.0,
    credentials: CredentialsOpt = None,
) -> None:
    """Ask a running learner for iteration, phase, jobs, workers, success and throughput."""
    from services.credentials import client_side, load_verifier
    from services.summary import status_text
    from services.transport import StatusRefused, fetch_status

    cfg = load_run_config(config, set_)
    settings, verifier = cfg.worker_zenoh, None
    if credentials is not None:  # log in as the monitor, and check the learner's signature
        settings = client_side(settings, credentials, "monitor")
        verifier = load_verifier(str(credentials))
    try:
        st = fetch_status(settings, cfg.run_id, timeout, verifier)
    except StatusRefused as exc:
        typer.echo(f"the learner of run {cfg.run_id!r} refused the status request: {exc}", err=True)
        raise typer.Exit(1) from None
    if st is None:
        hint = (
            ""
            if credentials
            else " (a run of `pigps train` wants --credentials RUN_DIR/credentials)"
        )
        typer.echo(
            f"no learner of run {cfg.run_id!r} answered at {cfg.worker_zenoh.connect}{hint}",
            err=True,
        )
        raise typer.Exit(1)
    if as_json:
        typer.echo(st.model_dump_json(indent=2))
        return
    typer.echo(status_text(st))


@app.command("tasks")
def tasks_() -> None:
    """List the installed tasks (entry points `pigps.tasks`) and what each counts as success."""
    from pigps.tasks.plugin import TaskPlugin
    from pigps.tasks.registry import HOW_TO_ADD, installed

    for plugin in installed():
        if isinstance(plugin, TaskPlugin):
            success = f" Success: {plugin.success}." if plugin.success else ""
            typer.echo(f"{plugin.name:12s} {plugin.summary}{success}")
        else:
            typer.echo(f"{plugin.prefix + ':<id>':12s} {plugin.summary}")
    typer.echo(f"({HOW_TO_ADD})")


@app.command("config")
def config_(
    task: Annotated[str, typer.Argument(help="door, bottle or pointmass.")],
    set_: SetOpt = None,
) -> None:
    """Print the task's effective preset as a TOML run config, every setting described."""
    from services.config import describe

    check_task(task)
    typer.echo(describe(load_run_config(None, set_, task)))


@app.command("eval")
def eval_(
    run_dir: RunDirArg,
    split: Annotated[
        str | None,
        typer.Option(
            help="validation: the poses that choose settings (never reported); test: the 30 "
            "report poses (the default); others: 100 more report poses. Sets --seed."
        ),
    ] = None,
    poses: Annotated[
        int | None, typer.Option(min=1, help="Random poses of the full range (the split's).")
    ] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Seed of the poses, not --split.")] = None,
    iteration: Annotated[int | None, typer.Option(help="Checkpoint (default: the latest).")] = None,
    demonstrated: Annotated[bool, typer.Option(help="On the demonstrated poses instead.")] = False,
    scenes: Annotated[
        str,
        typer.Option(
            help="Camera runs: as-trained, plain (the task's own colours and light) or "
            "randomised (visual randomisation's, drawn per pose)."
        ),
    ] = "as-trained",
) -> None:
    """Success rate of a run's noiseless policy on random (or demonstrated) poses; writes JSON."""
    from services.evaluate import evaluate
    from services.summary import eval_file_name, evaluation_text, instance_word

    if split is not None and seed is not None:
        raise typer.BadParameter("give --split or --seed, not both", param_hint="--split")
    if split is not None and split not in SPLITS:
        raise typer.BadParameter(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    chosen = SPLITS[split or "test"] if seed is None else None
    seed = chosen.seed if chosen else seed
    poses = poses or (chosen.poses if chosen else EVAL_POSES)
    try:
        result = evaluate(run_dir, poses, seed, iteration, demonstrated, scenes)
    except (FileNotFoundError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="RUN_DIR") from None
    result["split"] = None if demonstrated else split_of(seed)
    path = run_dir / eval_file_name(poses, seed, iteration, demonstrated, scenes)
    path.write_text(json.dumps(result, indent=2))
    name = result["split"]
    word = instance_word(result)
    where = "demonstrated poses" if demonstrated else f"{name or 'random'} {word} (seed {seed})"
    if scenes != "as-trained":
        where += f", {scenes} scenes"
    typer.echo(evaluation_text(result, where, path, by_parameter=not demonstrated))


@app.command()
def replay(
    run_dir: RunDirArg,
    pose: Annotated[str | None, typer.Option(help="x,y,yaw (default: the nominal pose).")] = None,
    out: Annotated[Path | None, typer.Option(help="GIF to write (RUN_DIR/replay.gif).")] = None,
    iteration: Annotated[int | None, typer.Option(help="Checkpoint (default: the latest).")] = None,
    camera: Annotated[str, typer.Option(help="Camera: overview or shoulder.")] = "overview",
) -> None:
    """Render a run's policy on one pose to an animated GIF (offscreen, EGL)."""
    from services.evaluate import parse_pose
    from services.evaluate import replay as render

    try:
        chosen = None if pose is None else parse_pose(pose)
        path, success = render(run_dir, chosen, out or run_dir / "replay.gif", iteration, camera)
    except (FileNotFoundError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo(f"wrote {path} ({'success' if success else 'failure'})")


def main() -> None:
    load_plugins(app)
    app()


if __name__ == "__main__":
    main()
