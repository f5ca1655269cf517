"""The lab's commands: the paper's experiments and the diagnostics of a run.

`register(app)` adds them to the `pigps` command line (it is the `pigps.cli` entry
point of pyproject.toml); the product's commands never import this package.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from proto.keys import name_from
from services.cli_support import RunDirArg, SetOpt, check_task, command_line, load_run_config
from services.config import parse_override
from services.eval_defaults import (
    EVAL_POSES,
    EVAL_SEED,
    FINAL_POSES,
    FINAL_SEED,
    check_report_seed,
)
from services.summary import counts_text

PANEL = "Lab: the paper's experiments and diagnostics"

experiment = typer.Typer(help="Reproduce the paper's experiments.", no_args_is_help=True)


def steps(run_dir: RunDirArg) -> None:
    """Where global sampling's gains go, pose by pose; writes RUN_DIR/steps.json.

    On each global iteration's poses: the sampled policy, the policy PI² stepped it to
    (the fit's targets), the fitted policy and the final one, all noiseless.
    """
    from rich.progress import Progress

    from lab.diagnose import format_outcomes, pose_count, step_outcomes

    try:
        total = pose_count(run_dir)
        with Progress(transient=True) as progress:
            bar = progress.add_task("rolling out", total=total)
            result = step_outcomes(run_dir, on_pose=lambda: progress.advance(bar))
    except (FileNotFoundError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="RUN_DIR") from None
    (run_dir / "steps.json").write_text(json.dumps(result, indent=2))
    typer.echo(format_outcomes(result))
    typer.echo(f"wrote {run_dir / 'steps.json'}")


def rounds(run_dir: RunDirArg) -> None:
    """What the later PI² rounds of an `algorithm.pi2_rounds` run changed, pose by pose.

    How often their samples cost less, or succeed more or less often, than round 0's.
    """
    from lab.diagnose import round_gains

    try:
        gains = round_gains(run_dir)
    except (FileNotFoundError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="RUN_DIR") from None
    for later, g in sorted(gains.items()):
        typer.echo(
            f"round {later} against round 0 on {g['poses']} poses: cheaper on {g['cheaper']}, "
            f"succeeds more often on {g['more_successful']}, less often on {g['less_successful']}"
        )


def poses(
    run_dirs: Annotated[
        list[Path],
        typer.Argument(exists=True, file_okay=False, help="Run directories evaluated alike."),
    ],
    file: Annotated[
        str, typer.Option(help="The evaluation in each run (a `pigps eval` JSON file).")
    ] = "eval.json",
    show: Annotated[int, typer.Option(min=1, help="How many poses to list.")] = 10,
    teacher: Annotated[
        bool, typer.Option(help="Also roll out the scripted demonstration on each pose listed.")
    ] = False,
) -> None:
    """The test poses several evaluated runs fail most.

    From each run's `pigps eval` result: how many runs succeed on each pose, how the
    others ended, and (--teacher) whether the scripted demonstration places it.
    """
    from lab.diagnose import hardest_poses, teacher_success

    evaluations = []
    for run_dir in run_dirs:
        path = run_dir / file
        if not path.exists():
            raise typer.BadParameter(
                f"{path} does not exist: run `pigps eval` first", param_hint="RUN_DIRS"
            )
        try:
            evaluations.append(json.loads(path.read_text()))
        except json.JSONDecodeError as exc:
            raise typer.BadParameter(f"{path}: {exc}", param_hint="--file") from None
    try:
        rows = hardest_poses(evaluations)[:show]
        taught = None
        if teacher:
            from rich.progress import Progress

            with Progress(transient=True) as progress:
                bar = progress.add_task("teacher", total=len(rows))
                taught = teacher_success(
                    run_dirs[0], [r["pose"] for r in rows], on_pose=lambda: progress.advance(bar)
                )
    except (KeyError, TypeError) as exc:
        raise typer.BadParameter(f"not a `pigps eval` result: {exc}", param_hint="--file") from None
    except (FileNotFoundError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="RUN_DIRS") from None
    for i, row in enumerate(rows):
        pose = ", ".join(f"{v:.3f}" for v in row["pose"])
        ended = counts_text(row["failures"])
        line = f"({pose})  succeeds in {row['successes']} of {row['runs']} runs"
        if ended:
            line += f"; failed: {ended}"
        if taught is not None:
            line += f"; teacher {'succeeds' if taught[i] else 'fails'}"
        typer.echo(line)


def parse_ints(text: str, what: str = "seeds", minimum: int = 0) -> list[int]:
    try:
        values = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise typer.BadParameter(f"{what} must be comma-separated integers, got {text!r}") from None
    if not values or any(v < minimum for v in values):
        raise typer.BadParameter(f"{what}: need at least one, each >= {minimum}, got {text!r}")
    return values


def parse_seeds(text: str) -> list[int]:
    return parse_ints(text)


def parse_floats(text: str, what: str, zero: bool = False) -> list[float]:
    """'1,2.5' -> [1.0, 2.5], each > 0 (>= 0 with `zero`); BadParameter otherwise."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"{what}: comma-separated numbers, got {text!r}") from None
    if not values or not all(v > 0 or (zero and v == 0) for v in values):
        least = ">= 0" if zero else "> 0"
        raise typer.BadParameter(f"{what}: at least one, each {least}, got {text!r}")
    return values


@experiment.command("pointmass")
def experiment_pointmass(
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds per grid point.")] = "0,1,2",
    iterations: Annotated[int, typer.Option(min=2, help="Iterations per run.")] = 50,
    samples: Annotated[int, typer.Option(min=2, help="Samples per iteration.")] = 30,
    fit_steps: Annotated[int, typer.Option(min=1, help="Gradient steps per fit.")] = 200,
    policies: Annotated[
        str, typer.Option(help="Comma-separated: network (2 x 40 ReLU), linear (the control).")
    ] = "network,linear",
    noise_smoothing: Annotated[
        float,
        typer.Option(
            min=0, max=50, help="Exploration noise's Gaussian filter, in steps (0: white)."
        ),
    ] = 3.0,
    covariance_damping: Annotated[
        float, typer.Option(min=0, help="PI² covariance damping (0: none).")
    ] = 2.0,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes.")] = 2,
    name: Annotated[str, typer.Option(help="Report name under docs/.")] = "pointmass",
    out: Annotated[Path, typer.Option(help="Where raw results go.")] = Path("runs/pointmass"),
    docs: Annotated[Path, typer.Option(help="Where the table and figures go.")] = Path("docs"),
) -> None:
    """PI-GPS vs PI-GPS-W vs REPS on the point mass (paper V-B), with a grid search."""
    from lab.experiments import pointmass

    kinds = [p.strip() for p in policies.split(",") if p.strip()]
    if not kinds or set(kinds) - set(pointmass.POLICIES):
        raise typer.BadParameter(
            f"policies are {', '.join(pointmass.POLICIES)}, got {policies!r}",
            param_hint="--policies",
        )
    specs = pointmass.grid(
        parse_seeds(seeds),
        iterations,
        samples,
        fit_steps,
        kinds,
        noise_smoothing,
        covariance_damping,
    )
    results = pointmass.run_grid(specs, workers)
    report = pointmass.write_report(results, out, docs, command_line(), name)
    typer.echo(f"wrote {report}")


@experiment.command("gym")
def experiment_gym(
    env: Annotated[str, typer.Argument(help="A Gymnasium id: Reacher-v5, Pusher-v5...")],
    methods: Annotated[str, typer.Option(help="Comma-separated: pigps, sac, ppo.")] = (
        "pigps,sac,ppo"
    ),
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds.")] = "0,1,2",
    baseline_seeds: Annotated[
        list[str] | None,
        typer.Option(help="METHOD=SEEDS (sac=0,1), repeated: a baseline's own seeds."),
    ] = None,
    budget: Annotated[
        int | None,
        typer.Option(min=1, help="Environment steps per run (Reacher 100k, Pusher 300k)."),
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Workers / parallel SB3 runs.")] = 2,
    set_: SetOpt = None,
    name: Annotated[str | None, typer.Option(help="Report name (default gym_ENV).")] = None,
    out: Annotated[Path, typer.Option(help="Where raw results go.")] = Path("runs/gym"),
    docs: Annotated[Path, typer.Option(help="Where the table and figures go.")] = Path("docs"),
) -> None:
    """PI-GPS on a Gymnasium MuJoCo env against SB3's SAC and PPO at equal environment steps."""
    from lab.experiments import gymnasium

    chosen = [m.strip() for m in methods.split(",") if m.strip()]
    if not chosen or set(chosen) - set(gymnasium.METHODS):
        raise typer.BadParameter(
            f"methods are {', '.join(gymnasium.METHODS)}, got {methods!r}", param_hint="--methods"
        )
    load_run_config(None, set_, f"gym:{env}")  # an unknown env or bad override fails here
    budget = budget or gymnasium.BUDGETS.get(env)
    if budget is None:
        raise typer.BadParameter(f"no default budget for {env}: give --budget")
    sb3_seeds = {}
    for item in baseline_seeds or []:
        method, sep, listed = item.partition("=")
        if not sep or method not in gymnasium.METHODS or method == "pigps":
            raise typer.BadParameter(f"METHOD=SEEDS for sac or ppo, got {item!r}")
        sb3_seeds[method] = parse_seeds(listed)
    result = gymnasium.run(
        env, chosen, parse_seeds(seeds), budget, out, workers, set_ or [], sb3_seeds
    )
    slug = env.split("-v")[0].lower()
    report = gymnasium.write_report(result, out, docs, command_line(), name or f"gym_{slug}")
    typer.echo(f"wrote {report}")


@experiment.command("single")
def experiment_single(
    cases: Annotated[str, typer.Option(help="Comma-separated: door-along, door-away, bottle.")] = (
        "door-along,door-away,bottle"
    ),
    optimisers: Annotated[str, typer.Option(help="Comma-separated: pi2, lqr.")] = "pi2",
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds.")] = "0,1,2,3,4",
    epsilon: Annotated[
        str,
        typer.Option(
            help="KL bound per step; several (comma-separated): each case's is chosen on "
            "--validation-seeds."
        ),
    ] = "1",
    cov_floor: Annotated[
        str,
        typer.Option(help="Least noise variance a PI² step leaves (Nm^2); several: chosen too."),
    ] = "1e-4",
    covariance_damping: Annotated[
        str,
        typer.Option(
            help="Damping of the PI² covariance update (> 0); several: chosen too. "
            "Empty: each task preset's."
        ),
    ] = "",
    covariance_about: Annotated[
        str,
        typer.Option(
            help="The mean PI²'s covariance is taken about: new (the paper's), old "
            "(PI²-CMA); both (new,old): chosen too."
        ),
    ] = "new",
    noise_smoothing: Annotated[
        str,
        typer.Option(
            help="Width (steps) of the exploration noise's filter over time (>= 0); several: "
            "chosen too. Empty: each task preset's."
        ),
    ] = "",
    validation_seeds: Annotated[
        str, typer.Option(help="Seeds that choose among several settings (never reported).")
    ] = "100,101,102",
    choose_by: Annotated[
        str,
        typer.Option(help="mean: mean success; held: seeds holding 90%, then mean success."),
    ] = "mean",
    variance: Annotated[
        list[str] | None,
        typer.Option(
            help="CASE=V, repeated: that case's initial noise variance (Nm^2); several "
            "(CASE=V1,V2): chosen too."
        ),
    ] = None,
    task_option: Annotated[
        list[str] | None,
        typer.Option(help="KEY=VALUE, repeated: a task option of every case's simulator."),
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes.")] = 2,
    name: Annotated[str, typer.Option(help="Report name under docs/.")] = "single_instance",
    out: Annotated[Path, typer.Option(help="Where raw results go.")] = Path("runs/single"),
    docs: Annotated[Path, typer.Option(help="Where the table and figures go.")] = Path("docs"),
) -> None:
    """Adapt a demonstration to a displaced door or bottle (paper V-B): PI² (and LQR)."""
    from lab.experiments import single

    chosen = [c.strip() for c in cases.split(",") if c.strip()]
    unknown = sorted(set(chosen) - set(single.CASES))
    if unknown or not chosen:
        raise typer.BadParameter(f"unknown cases {unknown}; known: {sorted(single.CASES)}")
    opts = [o.strip() for o in optimisers.split(",") if o.strip()]
    if not opts or set(opts) - {"pi2", "lqr"}:
        raise typer.BadParameter(f"optimisers must be pi2 and/or lqr, got {optimisers!r}")
    variances = {}
    for item in variance or []:
        case, _, value = item.partition("=")
        try:
            variances[case.strip()] = [float(v) for v in value.split(",")]
        except ValueError:
            raise typer.BadParameter(
                f"CASE=V with V a number (or several, V1,V2), got {item!r}"
            ) from None
        if case.strip() not in chosen or not min(variances[case.strip()]) > 0:
            raise typer.BadParameter(
                f"{item!r}: the case must be one of --cases ({', '.join(chosen)}), V > 0",
                param_hint="--variance",
            )
    epsilons = parse_floats(epsilon, "--epsilon")
    floors = parse_floats(cov_floor, "--cov-floor")
    dampings = (
        parse_floats(covariance_damping, "--covariance-damping") if covariance_damping else []
    )
    smoothings = (
        parse_floats(noise_smoothing, "--noise-smoothing", zero=True) if noise_smoothing else []
    )
    try:
        task_options = dict(parse_override(item) for item in task_option or [])
        single.check_task_options(chosen, task_options)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--task-option") from None
    abouts = [a.strip() for a in covariance_about.split(",") if a.strip()]
    if not abouts or set(abouts) - set(single.ABOUT):
        raise typer.BadParameter(
            f"one or both of {', '.join(single.ABOUT)}, got {covariance_about!r}",
            param_hint="--covariance-about",
        )
    if choose_by not in single.CRITERIA:
        raise typer.BadParameter(
            f"--choose-by is one of {', '.join(single.CRITERIA)}, got {choose_by!r}"
        )
    try:
        calibrations, results, tuning = single.run_all(
            chosen,
            opts,
            parse_seeds(seeds),
            epsilons,
            workers,
            variances,
            parse_seeds(validation_seeds),
            floors,
            choose_by,
            dampings,
            abouts,
            task_options,
            smoothings,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--validation-seeds") from None
    report = single.write_report(calibrations, results, out, docs, command_line(), name, tuning)
    typer.echo(f"wrote {report}")


@experiment.command("generalization")
def experiment_generalization(
    task: Annotated[str, typer.Argument(help="door or bottle.")],
    seeds: Annotated[str, typer.Option(help="Comma-separated training seeds.")] = "0",
    poses: Annotated[int, typer.Option(min=1, help="Test poses per evaluation.")] = EVAL_POSES,
    eval_seed: Annotated[int, typer.Option(min=0, help="Seed of the test poses.")] = EVAL_SEED,
    final_poses: Annotated[
        int, typer.Option(min=0, help="Other test poses for each final policy (0: none).")
    ] = FINAL_POSES,
    final_seed: Annotated[int, typer.Option(min=0, help="Seed of those poses.")] = FINAL_SEED,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes per run.")] = 2,
    observation: Annotated[
        str,
        typer.Option(
            help="state, or vision: the policy sees the camera's feature points "
            "(task_options.observation; the vision layers are pre-trained first)."
        ),
    ] = "state",
    set_: SetOpt = None,
    name: Annotated[
        str | None,
        typer.Option(help="Report name (default generalization_TASK, _vision from the camera)."),
    ] = None,
    out: Annotated[Path, typer.Option(help="Where the runs go.")] = Path("runs/generalization"),
    docs: Annotated[Path, typer.Option(help="Where the table and figures go.")] = Path("docs"),
) -> None:
    """Global vs local policy sampling on random poses (paper V-C), via the service."""
    from lab.experiments import generalization

    if task not in ("door", "bottle"):
        raise typer.BadParameter(f"task must be door or bottle, got {task!r}", param_hint="TASK")
    if observation not in ("state", "vision"):
        raise typer.BadParameter(
            f"observation is state or vision, got {observation!r}", param_hint="--observation"
        )
    if observation == "vision":
        set_ = ["task_options.observation=vision", *(set_ or [])]
    name = name or f"generalization_{task}" + ("_vision" if observation == "vision" else "")
    runs_dir = out / name  # finished runs here are reused, so each report has its own
    try:
        check_report_seed(eval_seed)
        generalization.check_final_seed(final_poses, final_seed, eval_seed)
        check_report_seed(final_seed, "the other poses")
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--eval-seed/--final-seed") from None
    result = generalization.run(
        task,
        parse_seeds(seeds),
        runs_dir,
        poses,
        eval_seed,
        workers,
        set_ or [],
        final_poses,
        final_seed,
    )
    (runs_dir / "result.json").write_text(json.dumps(result))
    report = generalization.write_report(result, docs, command_line(), name, runs_dir)
    typer.echo(f"wrote {report}")


@experiment.command("variants")
def experiment_variants(
    task: Annotated[str, typer.Argument(help="A task of `pigps tasks`: door, gym:Reacher-v5...")],
    variant: Annotated[
        list[str],
        typer.Option(help="'NAME: KEY=VALUE ...', repeated: the preset with these overrides."),
    ],
    seeds: Annotated[str, typer.Option(help="Comma-separated training seeds.")] = "0,1",
    workers: Annotated[int, typer.Option(min=1, help="Worker processes per run.")] = 2,
    set_: SetOpt = None,
    name: Annotated[str | None, typer.Option(help="Report name (default variants_TASK).")] = None,
    choose_by: Annotated[
        str,
        typer.Option(
            help="success (rate) or return (minus the mean cost) chooses; fastest: the "
            "quickest run whose validation success is within one s.e. of the preset's."
        ),
    ] = "success",
    out: Annotated[Path, typer.Option(help="Where the runs go.")] = Path("runs/variants"),
    docs: Annotated[Path, typer.Option(help="Where the report goes.")] = Path("docs"),
) -> None:
    """Variants of the preset: chosen on validation poses, reported on the test poses."""
    from lab.experiments import variants

    if choose_by not in variants.CRITERIA:
        raise typer.BadParameter(
            f"one of {', '.join(variants.CRITERIA)}, got {choose_by!r}", param_hint="--choose-by"
        )
    check_task(task)
    try:
        parsed = [variants.parse_variant(v) for v in variant]
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--variant") from None
    for v in [None, *parsed]:  # bad overrides fail here, not hours into the runs
        load_run_config(None, [*(set_ or []), *(v.overrides if v else ())], task)
    name = name or "variants_" + name_from(task).replace("-", "_").lower()
    runs_dir = out / name
    try:
        result = variants.run(
            task, parsed, parse_seeds(seeds), runs_dir, workers, set_ or [], choose_by
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--variant") from None
    (runs_dir / "result.json").write_text(json.dumps(result))
    report = variants.write_report(result, docs, command_line(), name, runs_dir)
    typer.echo(f"chose {variants.choose(result)} on the validation poses; wrote {report}")


@experiment.command("imitation")
def experiment_imitation(
    task: Annotated[str, typer.Argument(help="door or bottle.")],
    train_poses: Annotated[
        str, typer.Option(help="Comma-separated numbers of teacher-labelled training poses.")
    ] = "5,25,50,150",
    samples: Annotated[int, typer.Option(min=1, help="Teacher rollouts per training pose.")] = 2,
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds.")] = "0,1",
    poses: Annotated[int, typer.Option(min=1, help="Test poses per evaluation.")] = EVAL_POSES,
    eval_seed: Annotated[int, typer.Option(min=0, help="Seed of the test poses.")] = EVAL_SEED,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes.")] = 2,
    set_: SetOpt = None,
    name: Annotated[str | None, typer.Option(help="Report name (default imitation_TASK).")] = None,
    out: Annotated[Path, typer.Option(help="Where raw results go.")] = Path("runs/imitation"),
    docs: Annotated[Path, typer.Option(help="Where the table and figures go.")] = Path("docs"),
) -> None:
    """The imitation ceiling: the preset's network fit to the scripted teacher on P poses."""
    from lab.experiments import imitation

    if task not in ("door", "bottle"):
        raise typer.BadParameter(f"task must be door or bottle, got {task!r}", param_hint="TASK")
    try:
        check_report_seed(eval_seed)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--eval-seed") from None
    sizes = parse_ints(train_poses, "train poses", minimum=1)
    load_run_config(None, set_, task)  # bad overrides fail here, not in a worker process
    specs = [
        imitation.ImitationSpec(task, p, samples, s, poses, eval_seed, tuple(set_ or []))
        for p in sizes
        for s in parse_seeds(seeds)
    ]
    results = imitation.run_grid(specs, workers)
    report = imitation.write_report(results, out, docs, command_line(), name or f"imitation_{task}")
    typer.echo(f"wrote {report}")


def register(app: typer.Typer) -> None:
    """Add the lab's commands to `app` (once; a second call changes nothing)."""
    if any(group.typer_instance is experiment for group in app.registered_groups):
        return
    for command in (steps, rounds, poses):
        app.command(rich_help_panel=PANEL)(command)
    app.add_typer(experiment, name="experiment", rich_help_panel=PANEL)
