"""The `pigps` command line: thin wrappers over the services."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="Path Integral Guided Policy Search as a distributed rollout service.",
    no_args_is_help=True,
    add_completion=False,
)
experiment = typer.Typer(help="Reproduce the paper's experiments.", no_args_is_help=True)
app.add_typer(experiment, name="experiment")


def _command_line() -> str:
    return "pigps " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise typer.BadParameter(f"seeds must be comma-separated integers, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds):
        raise typer.BadParameter(f"need at least one non-negative seed, got {text!r}")
    return seeds


@experiment.command("pointmass")
def experiment_pointmass(
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds per grid point.")] = "0,1,2",
    iterations: Annotated[int, typer.Option(min=2, help="Iterations per run.")] = 50,
    samples: Annotated[int, typer.Option(min=2, help="Samples per iteration.")] = 30,
    fit_steps: Annotated[int, typer.Option(min=1, help="Gradient steps per fit.")] = 200,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes.")] = 2,
    out: Annotated[Path, typer.Option(help="Where raw results go.")] = Path("runs/pointmass"),
    docs: Annotated[Path, typer.Option(help="Where the table and figures go.")] = Path("docs"),
) -> None:
    """PI-GPS vs PI-GPS-W vs REPS on the point mass (paper V-B), with a grid search."""
    from services.experiments import pointmass

    specs = pointmass.grid(parse_seeds(seeds), iterations, samples, fit_steps)
    results = pointmass.run_grid(specs, workers)
    report = pointmass.write_report(results, out, docs, _command_line())
    typer.echo(f"wrote {report}")


def main() -> None:  # pragma: no cover
    app()
