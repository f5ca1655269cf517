"""Paper V-B, single-instance comparisons: adapt a demonstration to a displaced object.

The demonstration recorded on the nominal pose becomes the initial linear-Gaussian
controller; the object is displaced; the local controller is optimised for a few
iterations of 10 samples on that one pose. The initial noise of each case is set by
hand, as in the paper, to a variance with which at least 10% of samples touch the
object; a calibration on samples of their own seed (distinct from the runs') checks
and reports the touch and success rates of every candidate variance.
"""

from __future__ import annotations

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from lab import reports
from lab.progress import ExperimentProgress
from services.presets import preset

VARIANCES = (1.0, 3.0, 5.0, 10.0)  # candidates shown in the calibration table
CALIBRATION_SEED = 10_000
CALIBRATION_SAMPLES = 60


@dataclass(frozen=True)
class Case:
    """One displaced-object experiment: displacement (dx, dy, dyaw in degrees)."""

    name: str
    task: str
    displacement: tuple[float, float, float]
    iterations: int
    variance: float  # initial torque-noise variance, Nm^2 on every joint
    samples: int = 10

    @property
    def noise_smoothing(self) -> float:
        """The task preset's (pigps/tasks/presets.py says why); 0 (white noise) without one."""
        return float(preset(self.task)["algorithm"].get("noise_smoothing", 0.0))

    @property
    def covariance_damping(self) -> float:
        """The task preset's damping of PI² covariance updates; 0 without one."""
        return float(preset(self.task)["algorithm"].get("covariance_damping", 0.0))


CASES = {
    "door-along": Case("door, +5 cm along the door", "door", (0.0, 0.05, 0.0), 10, 3.0),
    "door-away": Case("door, +5 cm away from the robot", "door", (0.05, 0.0, 0.0), 10, 1.0),
    "bottle": Case("bottle, +5 cm and 30 deg", "bottle", (0.05, 0.0, 30.0), 15, 5.0),
    # Smooth dynamics and a smooth cost: where a model-based optimiser should shine.
    "pointmass": Case("point mass (no demonstration)", "pointmass", (0.0, 0.0, 0.0), 10, 1.0),
}


@dataclass(frozen=True)
class Run:
    case: str
    optimiser: str
    seed: int
    variance: float
    epsilon: float
    cov_floor: float = 1e-4
    damping: float | None = None  # of the PI² covariance update; None: the task preset's
    about: str = "new"  # the mean PI²'s covariance is taken about: "new" or "old"
    task_options: tuple[tuple[str, object], ...] = ()  # (key, value) pairs for the simulator
    smoothing: float | None = None  # of the exploration noise, in steps; None: the preset's

    @property
    def covariance_damping(self) -> float:
        return CASES[self.case].covariance_damping if self.damping is None else self.damping

    @property
    def noise_smoothing(self) -> float:
        return CASES[self.case].noise_smoothing if self.smoothing is None else self.smoothing


def _setup(case: Case, task_options: tuple[tuple[str, object], ...] = ()):
    from workers.tasks import make_simulator

    task = make_simulator(case.task, dict(task_options))
    if case.task == "pointmass":
        return task, task.spec.instances.center, task.initial_controller(case.variance)
    dx, dy, dyaw = case.displacement
    target = task.nominal + np.array([dx, dy, np.deg2rad(dyaw)])
    demo = task.demonstration(task.nominal, 1.0)
    return task, target, demo


def _with_variance(controller, variance: float):
    T, dU = controller.k.shape
    return controller.with_feedforward(controller.k, np.tile(variance * np.eye(dU), (T, 1, 1)))


def calibrate(case_key: str, task_options: tuple[tuple[str, object], ...] = ()) -> dict:
    """Touch and success rates of every candidate variance on the calibration samples."""
    import torch

    from pigps.actors import controller_actor
    from pigps.samples import standard_noise

    torch.set_num_threads(1)
    case = CASES[case_key]
    task, target, demo = _setup(case, task_options)
    rates = {}
    if case.task == "pointmass":  # only the arm tasks report touches
        return {"case": case_key, "variance": case.variance, "rates": rates}
    for variance in VARIANCES:
        noise = standard_noise(
            CALIBRATION_SEED,
            CALIBRATION_SAMPLES,
            task.spec.T,
            task.spec.dU,
            smoothing=case.noise_smoothing,
        )
        batch = task.rollout(target, controller_actor(_with_variance(demo, variance)), noise)
        rates[variance] = (float(task.last_touched.mean()), float(batch.success.mean()))
    return {"case": case_key, "variance": case.variance, "rates": rates}


def run_one(run: Run) -> dict:
    import torch

    from pigps.actors import controller_actor
    from pigps.local import optimise_local, pi2_optimiser
    from pigps.mdgps import derive_seed
    from pigps.samples import standard_noise

    torch.set_num_threads(1)
    case = CASES[run.case]
    task, target, demo = _setup(case, run.task_options)
    trace: list[dict] = []
    if run.optimiser == "pi2":
        optimiser = pi2_optimiser(
            run.epsilon, run.cov_floor, run.covariance_damping, about_old_mean=run.about == "old"
        )
    elif run.optimiser == "lqr":
        from pigps.lqr import lqr_optimiser

        optimiser = lqr_optimiser(run.epsilon, task.spec, trace=trace)
    else:
        raise ValueError(f"unknown optimiser {run.optimiser!r}")

    def sample(controller, iteration: int):
        noise = standard_noise(
            derive_seed(run.seed, iteration),
            case.samples,
            task.spec.T,
            task.spec.dU,
            smoothing=run.noise_smoothing,
        )
        return task.rollout(target, controller_actor(controller), noise)

    _, history = optimise_local(
        _with_variance(demo, run.variance), sample, optimiser, case.iterations
    )
    return {
        "run": asdict(run),
        "success": [h.success_rate for h in history],
        "cost": [h.mean_cost for h in history],
        "exploration": [h.exploration for h in history],
        "trace": trace,
    }


def check_task_options(cases: list[str], task_options: dict) -> None:
    """ValueError naming the option if a case's task does not have it or refuses its value."""
    from pigps.tasks.registry import read_options

    for task in {CASES[c].task for c in cases}:
        read_options(task, task_options)


VALIDATION_SEEDS = (100, 101, 102)  # choose the KL bound; the report's seeds only report


def run_all(
    cases: list[str],
    optimisers: list[str],
    seeds: list[int],
    epsilons: list[float],
    workers: int,
    variances: dict[str, list[float]] | None = None,
    validation_seeds: list[int] | None = None,
    cov_floors: list[float] | None = None,
    choose_by: str = "mean",
    dampings: list[float] | None = None,
    abouts: list[str] | None = None,
    task_options: dict | None = None,
    smoothings: list[float] | None = None,
) -> tuple[list[dict], list[dict], list[dict]]:
    """Calibrate each case's noise; with several `epsilons`, `cov_floors`, `dampings`
    (of the covariance update; none: each task preset's), `abouts` (the mean the
    covariance is taken about, ABOUT's keys; none: "new") or `smoothings` (of the
    exploration noise, in steps; none: each task preset's; the calibration keeps the
    preset's), run each combination on the
    validation seeds and choose one per case and optimiser (`_choose`, by `choose_by`);
    then run every case x optimiser x seed with its choice. `variances` replaces a
    case's initial noise variance (case -> Nm^2, several: chosen too); `task_options`
    set up every case's simulator (`check_task_options`).
    -> (calibrations, results, tuning); ValueError if the seed sets overlap."""
    floors = list(cov_floors or [1e-4])
    damps: list[float | None] = list(sorted(dampings)) if dampings else [None]
    centres = list(abouts or ["new"])
    if set(centres) - set(ABOUT):
        raise ValueError(f"the covariance is about one of {sorted(ABOUT)}, got {centres}")
    smooths: list[float | None] = list(sorted(smoothings)) if smoothings else [None]
    settings = [
        (e, f, d, a, m)
        for e in sorted(epsilons)
        for f in sorted(floors)
        for d in damps
        for a in sorted(centres, reverse=True)  # "new", the paper's, first
        for m in smooths
    ]
    grid = len(settings) * max([len(v) for v in (variances or {}).values()] + [1])
    validation = list(validation_seeds or VALIDATION_SEEDS) if grid > 1 else []
    if set(validation) & set(seeds):
        raise ValueError(
            f"validation seeds {validation} and report seeds {seeds} must differ: the "
            "seeds that choose the KL bound are not reported"
        )
    options = tuple(sorted((task_options or {}).items()))
    check_task_options(cases, dict(options))  # refused here, not in a worker process
    ctx = multiprocessing.get_context("spawn")
    with ExperimentProgress() as progress, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        cal_task = progress.add_task("calibrating the initial noise", total=len(cases))
        calibrations = []
        for c in pool.map(partial(calibrate, task_options=options), cases):
            calibrations.append(c)
            progress.advance(cal_task)
        variance = {c["case"]: [c["variance"]] for c in calibrations} | (variances or {})

        def run_many(runs: list[Run], what: str) -> list[dict]:
            bar = progress.add_task(what, total=len(runs))
            done = []
            for r in pool.map(run_one, runs):
                done.append(r)
                progress.advance(bar)
            return done

        tuning: list[dict] = []
        chosen = {(c, o): (variance[c][0], *settings[0]) for c in cases for o in optimisers}
        if validation:
            trials = [
                Run(c, o, s, v, e, f, d, a, options, m)
                for c in cases
                for o in optimisers
                for v in sorted(variance[c])
                for e, f, d, a, m in settings
                for s in validation
            ]
            tuning = _choose(run_many(trials, "settings on the validation seeds"), choose_by)
            chosen = {
                (t["case"], t["optimiser"]): (
                    t["variance"],
                    t["epsilon"],
                    t["cov_floor"],
                    t["damping"],
                    t["about"],
                    t["smoothing"],
                )
                for t in tuning
                if t["chosen"]
            }
        runs = [
            Run(c, o, s, *chosen[(c, o)][:5], options, chosen[(c, o)][5])
            for c in cases
            for o in optimisers
            for s in seeds
        ]
        for cal in calibrations:  # the variance the report's runs start from
            cal["variance"] = next(v[0] for (c, _), v in chosen.items() if c == cal["case"])
        results = run_many(runs, "single-instance runs")
    return calibrations, results, tuning


ABOUT = {
    "new": "the new mean (the paper's formula)",
    "old": "the old mean (PI²-CMA)",
}

CRITERIA = {
    "mean": "the highest mean success over all iterations and those seeds",
    "held": (
        "the most seeds at 90% or more in every one of the last half of the iterations, "
        "then the highest mean success (a seed stuck at 0% is not averaged away)"
    ),
}


def _held(success: list[float]) -> bool:
    """Whether every iteration of the last half succeeds on at least 90%."""
    return bool(np.all(np.asarray(success[len(success) // 2 :]) >= 0.9 - 1e-9))


def _choose(trials: list[dict], choose_by: str = "mean") -> list[dict]:
    """One row per case, optimiser, KL bound, covariance floor, damping and centre: its mean
    success over the iterations and seeds, its seeds that held 90%, and whether it is the
    one chosen for its case and optimiser by CRITERIA[choose_by] (the smaller setting on
    a tie)."""
    if choose_by not in CRITERIA:
        raise ValueError(f"choose_by is one of {sorted(CRITERIA)}, got {choose_by!r}")
    by_key: dict[tuple, list[list[float]]] = {}
    seeds: dict[tuple, list[int]] = {}
    explored: dict[tuple, list[list[float]]] = {}
    for t in trials:
        run = t["run"]
        key = (
            run["case"],
            run["optimiser"],
            run["epsilon"],
            run.get("cov_floor", 1e-4),
            _damping(run),
            run.get("about", "new"),
            run.get("variance"),
            _smoothing(run),
        )
        by_key.setdefault(key, []).append(t["success"])
        seeds.setdefault(key, []).append(run["seed"])
        if t.get("exploration"):
            explored.setdefault(key, []).append(t["exploration"])
    rows = []
    for key, v in by_key.items():
        c, o, e, f, d, a, v0, m = key
        rows.append(
            {
                "case": c,
                "optimiser": o,
                "epsilon": e,
                "cov_floor": f,
                "damping": d,
                "about": a,
                "variance": v0,
                "smoothing": m,
                "seeds": sorted(seeds[key]),
                "mean_success": float(np.mean(v)),
                "held": sum(_held(x) for x in v),
                "per_iteration": np.mean(v, axis=0).tolist(),
                # tr C per iteration, mean over the seeds: how fast the setting shrinks noise
                "exploration": np.mean(explored[key], axis=0).tolist() if key in explored else None,
                "chosen": False,
                "criterion": CRITERIA[choose_by],
            }
        )

    def score(r: dict) -> tuple:
        tie = (
            -r["epsilon"],
            -r["cov_floor"],
            -r["damping"],
            r["about"] == "new",
            -(r["variance"] or 0.0),
            -r["smoothing"],
        )
        if choose_by == "held":
            return (r["held"], round(r["mean_success"], 9), *tie)
        return (round(r["mean_success"], 9), *tie)

    for c, o in {(r["case"], r["optimiser"]) for r in rows}:
        mine = [r for r in rows if (r["case"], r["optimiser"]) == (c, o)]
        max(mine, key=score)["chosen"] = True
    return rows


def _damping(run: dict) -> float:
    """The covariance damping a run (as `asdict(Run)`) used."""
    own = run.get("damping")
    return CASES[run["case"]].covariance_damping if own is None else float(own)


def _smoothing(run: dict) -> float:
    """The noise smoothing (steps) a run (as `asdict(Run)`) used."""
    own = run.get("smoothing")
    return CASES[run["case"]].noise_smoothing if own is None else float(own)


LABELS = {"pi2": "PI²", "lqr": "LQR"}


def first_at(success: np.ndarray, level: float) -> int | None:
    """The first iteration (from 1) whose success reaches `level`; None if none does."""
    return next((i + 1 for i, m in enumerate(success) if m >= level - 1e-9), None)


def held_from(success: np.ndarray, level: float) -> int | None:
    """The iteration (from 1) from which every later one reaches `level`; None if the
    last does not."""
    start = None
    for i, m in enumerate(success):
        if m < level - 1e-9:
            start = None
        elif start is None:
            start = i + 1
    return start


def report_data(
    calibrations: list[dict],
    results: list[dict],
    command: str,
    raw: Path,
    tuning: list[dict] | None = None,
) -> dict:
    """The numbers of the report: calibration, success and cost per case and optimiser,
    and what the LQR optimiser's model predicted."""
    success: dict[tuple[str, str], list] = {}
    costs: dict[tuple[str, str], list] = {}
    traces: dict[str, list] = {}
    for r in results:
        key = (r["run"]["case"], r["run"]["optimiser"])
        success.setdefault(key, []).append(r["success"])
        costs.setdefault(key, []).append(r["cost"])
        if r["trace"]:
            traces.setdefault(r["run"]["case"], []).append(r["trace"])
    cost_rows = []
    for (case_key, opt), values in costs.items():
        c = np.array(values)
        cost_rows.append(
            {
                "case": CASES[case_key].name,
                "optimiser": LABELS[opt],
                "first": float(c[:, 0].mean()),
                "last": float(c[:, -1].mean()),
                "last_std": float(c[:, -1].std()),
                "best": float(c.min(axis=1).mean()),
            }
        )
    exploration: dict[tuple[str, str], list] = {}
    for r in results:
        if r.get("exploration"):
            exploration.setdefault((r["run"]["case"], r["run"]["optimiser"]), []).append(
                r["exploration"]
            )
    exploration_rows = [
        {
            "case": CASES[case_key].name,
            "optimiser": LABELS[opt],
            "per_iteration": np.mean(values, axis=0).tolist(),
            "first_step_per_seed": [v[1] / v[0] for v in values if len(v) > 1 and v[0] > 0],
        }
        for (case_key, opt), values in exploration.items()
    ]
    lqr = []
    for case_key, runs in traces.items():
        steps = [s for run in runs for s in run if s["predicted_gain"] is not None]
        realised = [
            s["actual_gain"] / s["predicted_gain"] for s in steps if s["predicted_gain"] > 0
        ]
        lqr.append(
            {
                "case": CASES[case_key].name,
                "steps": len(steps),
                "realised": float(np.median(realised)) if realised else float("nan"),
                "worse": sum(1 for s in steps if s["actual_gain"] < 0),
                "multiplier": float(np.mean([run[-1]["multiplier"] for run in runs])),
            }
        )
    epsilon_of = {(r["run"]["case"], r["run"]["optimiser"]): r["run"]["epsilon"] for r in results}
    floor_of = {
        (r["run"]["case"], r["run"]["optimiser"]): r["run"].get("cov_floor", 1e-4) for r in results
    }
    damping_of = {(r["run"]["case"], r["run"]["optimiser"]): _damping(r["run"]) for r in results}
    smoothing_of = {
        (r["run"]["case"], r["run"]["optimiser"]): _smoothing(r["run"]) for r in results
    }
    about_of = {
        (r["run"]["case"], r["run"]["optimiser"]): r["run"].get("about", "new") for r in results
    }
    success_rows = []
    for (case_key, opt), values in success.items():
        per_seed = np.array(values)
        mean = per_seed.mean(axis=0)
        pi2 = opt == "pi2"  # the floor, damping and centre are PI²'s; LQR has none of them
        success_rows.append(
            {
                "case": CASES[case_key].name,
                "optimiser": LABELS[opt],
                "epsilon": epsilon_of[(case_key, opt)],
                "cov_floor": floor_of[(case_key, opt)] if pi2 else None,
                "damping": damping_of[(case_key, opt)] if pi2 else None,
                "about": ABOUT[about_of[(case_key, opt)]] if pi2 else None,
                "smoothing": smoothing_of[(case_key, opt)],
                "seeds": len(values),
                "per_iteration": mean.tolist(),
                "first_full": first_at(mean, 1.0),
                "first_full_per_seed": [first_at(s, 1.0) for s in per_seed],
                "held_90_per_seed": [held_from(s, 0.9) for s in per_seed],
            }
        )
    cases_by_task = {CASES[r["run"]["case"]].task: CASES[r["run"]["case"]] for r in results}
    exploration = [
        f"{task}: noise smoothed over {c.noise_smoothing:g} steps, covariance damping "
        f"{c.covariance_damping:g}"
        if c.noise_smoothing or c.covariance_damping
        else f"{task}: white noise, the weighted covariance itself"
        for task, c in cases_by_task.items()
    ]
    return {
        "command": command,
        "seeds": sorted({r["run"]["seed"] for r in results}),
        "epsilons": sorted(set(epsilon_of.values())),
        "tuning": [
            {
                **t,
                "case": CASES[t["case"]].name,
                "optimiser": LABELS[t["optimiser"]],
                "about": ABOUT[t.get("about", "new")],
            }
            for t in sorted(
                tuning or [],
                key=lambda t: (
                    t["case"],
                    t["optimiser"],
                    t["epsilon"],
                    t["cov_floor"],
                    t["damping"],
                    t.get("about", "new"),
                    t.get("variance") or 0.0,
                    t.get("smoothing") or 0.0,
                ),
            )
        ],
        "exploration": exploration,
        "task_options": sorted(
            {f"{k}={v}" for r in results for k, v in r["run"].get("task_options", ())}
        ),
        "calibration_samples": CALIBRATION_SAMPLES,
        "calibration_seed": CALIBRATION_SEED,
        "calibrations": [
            {
                "case": CASES[c["case"]].name,
                "variance": c["variance"],
                "rates": [
                    {"variance": float(v), "touched": t, "success": s}
                    for v, (t, s) in c["rates"].items()
                ],
            }
            for c in calibrations
        ],
        "success": success_rows,
        "costs": cost_rows,
        "exploration_rows": exploration_rows,
        "lqr": lqr,
        "raw": str(raw),
    }


def write_report(
    calibrations: list[dict],
    results: list[dict],
    out: Path,
    docs: Path,
    command: str,
    name: str = "single_instance",
    tuning: list[dict] | None = None,
) -> Path:
    """The raw results in OUT, a figure per case and docs/NAME.md (data in OUT too)."""
    from lab.plots import plot_curves

    out.mkdir(parents=True, exist_ok=True)
    raw = out / f"{name}.json"
    raw.write_text(json.dumps({"calibrations": calibrations, "runs": results, "tuning": tuning}))
    data = report_data(calibrations, results, command, raw, tuning)
    by_case: dict[str, dict[str, list]] = {}
    for r in results:
        run = r["run"]
        by_case.setdefault(run["case"], {}).setdefault(run["optimiser"], []).append(r["success"])
    data["figures"] = []
    for case_key, per_opt in by_case.items():
        case = CASES[case_key]
        fig = docs / "figures" / f"{name}_{case_key}.png"
        plot_curves(
            fig,
            {LABELS[o]: np.array(v) for o, v in per_opt.items()},
            title=f"Single instance: {case.name}",
            xlabel="iteration",
            ylabel="success rate of the iteration's samples",
            x=np.arange(1, case.iterations + 1),
            each_row=True,  # the mean, and each seed's curve
        )
        data["figures"].append({"case": case.name, "file": fig.name})
    return reports.write_report("single_instance.md.j2", data, docs, name, out)
