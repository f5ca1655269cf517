"""What the `pigps` commands share: their common options, config loading with the
command line's errors, stop signals, and the plugins that add commands."""

from __future__ import annotations

import shlex
import sys
import threading
from pathlib import Path
from typing import Annotated

import typer

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", "-c", exists=True, dir_okay=False, help="TOML/YAML/JSON run config."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set", "-s", help="Override a config value: KEY=VALUE, e.g. algorithm.epsilon=0.5."
    ),
]
LogOpt = Annotated[str, typer.Option(help="Log level (DEBUG, INFO, WARNING).")]
CredentialsOpt = Annotated[
    Path | None,
    typer.Option(
        exists=True,
        file_okay=False,
        help="A credentials bundle of `pigps credentials`: passwords, access rules, keys.",
    ),
]


def command_line() -> str:
    return "pigps " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def load_run_config(config: Path | None, overrides: list[str] | None, task: str | None = None):
    """`services.config.resolve_config`, its errors as the command line's."""
    from pydantic import ValidationError

    from services.config import config_errors, resolve_config

    try:
        return resolve_config(config, overrides or [], task)
    except ValidationError as exc:
        raise typer.BadParameter(config_errors(exc), param_hint="--config/--set") from None
    except (ValueError, OSError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--config/--set") from None


def check_task(task: str) -> None:
    """An installed task (`pigps tasks`), or the command line's error naming those that are."""
    from pigps.tasks.registry import task_plugin

    try:
        task_plugin(task)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="TASK") from None


def stop_event() -> threading.Event:
    from services.serve import stop_on_signals

    stop = threading.Event()
    stop_on_signals(stop)
    return stop


RunDirArg = Annotated[
    Path, typer.Argument(exists=True, file_okay=False, help="A run directory of `pigps train`.")
]


def load_plugins(target: typer.Typer) -> None:
    """Register the commands of every installed `pigps.cli` entry point into `target`.

    A plugin that fails to load is reported and left out: the product's commands work
    without it.
    """
    from importlib.metadata import entry_points

    for point in entry_points(group="pigps.cli"):
        try:
            point.load()(target)
        except Exception as exc:  # a broken plugin must not take the product down
            print(f"pigps: the {point.name!r} commands are unavailable: {exc}", file=sys.stderr)
