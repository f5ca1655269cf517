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
from pathlib import Path

import numpy as np
from rich.progress import Progress

from services.presets import PRESETS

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
        """The task preset's (services/presets.py says why); 0 (white noise) without one."""
        return float(PRESETS[self.task]["algorithm"].get("noise_smoothing", 0.0))

    @property
    def covariance_damping(self) -> float:
        """The task preset's damping of PI² covariance updates; 0 without one."""
        return float(PRESETS[self.task]["algorithm"].get("covariance_damping", 0.0))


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


def _setup(case: Case):
    from workers.tasks import make_simulator

    task = make_simulator(case.task, {})
    if case.task == "pointmass":
        return task, task.spec.instances.center, task.initial_controller(case.variance)
    dx, dy, dyaw = case.displacement
    target = task.nominal + np.array([dx, dy, np.deg2rad(dyaw)])
    demo = task.demonstration(task.nominal, 1.0)
    return task, target, demo


def _with_variance(controller, variance: float):
    T, dU = controller.k.shape
    return controller.with_feedforward(controller.k, np.tile(variance * np.eye(dU), (T, 1, 1)))


def calibrate(case_key: str) -> dict:
    """Touch and success rates of every candidate variance on the calibration samples."""
    import torch

    from pigps.actors import controller_actor
    from pigps.samples import standard_noise

    torch.set_num_threads(1)
    case = CASES[case_key]
    task, target, demo = _setup(case)
    rates = {}
    if case.task == "pointmass":  # only the arm tasks report touches
        return {"case": case_key, "variance": case.variance, "rates": rates}
    for variance in VARIANCES:
        noise = standard_noise(CALIBRATION_SEED, CALIBRATION_SAMPLES, task.spec.T, task.spec.dU,
                               smoothing=case.noise_smoothing)  # fmt: skip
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
    task, target, demo = _setup(case)
    trace: list[dict] = []
    if run.optimiser == "pi2":
        optimiser = pi2_optimiser(run.epsilon, 1e-4, case.covariance_damping)
    elif run.optimiser == "lqr":
        from pigps.lqr import lqr_optimiser

        optimiser = lqr_optimiser(run.epsilon, task.spec, trace=trace)
    else:
        raise ValueError(f"unknown optimiser {run.optimiser!r}")

    def sample(controller, iteration: int):
        noise = standard_noise(derive_seed(run.seed, iteration), case.samples, task.spec.T,
                               task.spec.dU, smoothing=case.noise_smoothing)  # fmt: skip
        return task.rollout(target, controller_actor(controller), noise)

    _, history = optimise_local(_with_variance(demo, run.variance), sample, optimiser,
                                case.iterations)  # fmt: skip
    return {
        "run": asdict(run),
        "success": [h.success_rate for h in history],
        "cost": [h.mean_cost for h in history],
        "trace": trace,
    }


def run_all(
    cases: list[str], optimisers: list[str], seeds: list[int], epsilon: float, workers: int
) -> tuple[list[dict], list[dict]]:
    ctx = multiprocessing.get_context("spawn")
    with Progress() as progress, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        cal_task = progress.add_task("calibrating the initial noise", total=len(cases))
        calibrations = []
        for c in pool.map(calibrate, cases):
            calibrations.append(c)
            progress.advance(cal_task)
        variance = {c["case"]: c["variance"] for c in calibrations}
        runs = [
            Run(c, o, s, variance[c], epsilon) for c in cases for o in optimisers for s in seeds
        ]
        run_task = progress.add_task("single-instance runs", total=len(runs))
        results = []
        for r in pool.map(run_one, runs):
            results.append(r)
            progress.advance(run_task)
    return calibrations, results


def _lqr_section(rows: list[str]) -> str:
    if not rows:
        return ""
    return f"""
## What the LQR optimiser's model predicted

After each LQR step the next samples show whether the step's predicted improvement
(under the fitted dynamics and quadratic cost) materialised. Median realised/predicted
ratio over all steps and seeds, the number of steps that made things worse, and the KL
bound multiplier at the end (the adaptation shrinks it towards 0.1 when predictions fail):

| case | steps | realised / predicted (median) | steps that got worse | final multiplier |
|---|---|---|---|---|
{chr(10).join(rows)}
"""


def write_report(
    calibrations: list[dict], results: list[dict], out: Path, docs: Path, command: str,
    name: str = "single_instance",
) -> Path:  # fmt: skip
    from lab.plots import plot_curves

    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps({"calibrations": calibrations, "runs": results}))
    labels = {"pi2": "PI²", "lqr": "LQR"}
    by_case: dict[str, dict[str, np.ndarray]] = {}
    for r in results:
        run = r["run"]
        by_case.setdefault(run["case"], {}).setdefault(run["optimiser"], []).append(r["success"])
    rows, figures, cost_rows = [], [], []
    costs_by: dict[tuple[str, str], list] = {}
    traces: dict[str, list] = {}
    for r in results:
        key = (r["run"]["case"], r["run"]["optimiser"])
        costs_by.setdefault(key, []).append(r["cost"])
        if r["trace"]:
            traces.setdefault(r["run"]["case"], []).append(r["trace"])
    for (case_key, opt), values in costs_by.items():
        c = np.array(values)
        cost_rows.append(
            f"| {CASES[case_key].name} | {labels[opt]} | {c[:, 0].mean():.2f} | "
            f"{c[:, -1].mean():.2f} ± {c[:, -1].std():.2f} | {c.min(axis=1).mean():.2f} |"
        )
    trace_rows = []
    for case_key, runs in traces.items():
        steps = [s for run in runs for s in run if s["predicted_gain"] is not None]
        realised = [
            s["actual_gain"] / s["predicted_gain"] for s in steps if s["predicted_gain"] > 0
        ]
        final_mult = [run[-1]["multiplier"] for run in runs]
        trace_rows.append(
            f"| {CASES[case_key].name} | {len(steps)} | "
            f"{np.median(realised) if realised else float('nan'):.2f} | "
            f"{sum(1 for s in steps if s['actual_gain'] < 0)} | {np.mean(final_mult):.2f} |"
        )
    for case_key, per_opt in by_case.items():
        case = CASES[case_key]
        curves = {labels[o]: np.array(v) for o, v in per_opt.items()}
        fig = docs / "figures" / f"{name}_{case_key}.png"
        plot_curves(fig, curves, title=f"Single instance: {case.name}", xlabel="iteration",
                    ylabel="success rate of the iteration's samples",
                    x=np.arange(1, case.iterations + 1))  # fmt: skip
        figures.append(f"![{case.name}](figures/{fig.name})")
        for label, values in curves.items():
            mean = values.mean(axis=0)
            first_full = next((i + 1 for i, m in enumerate(mean) if m >= 0.999), None)
            per_iter = " ".join(f"{m:.2f}" for m in mean)
            rows.append(
                f"| {case.name} | {label} | {len(values)} | {per_iter} | "
                f"{first_full if first_full else 'never'} |"
            )
    seeds = sorted({r["run"]["seed"] for r in results})
    cal_rows = [
        f"| {CASES[c['case']].name} | {c['variance']:g} | "
        + ", ".join(
            f"{v:g}: {t:.0%} touched / {s:.0%} success"
            for v, (t, s) in ((float(k), tuple(x)) for k, x in c["rates"].items())
        )
        + " |"
        for c in calibrations
    ]
    epsilon = results[0]["run"]["epsilon"]
    exploration = "; ".join(
        f"{task}: noise smoothed over {c.noise_smoothing:g} steps, covariance damping "
        f"{c.covariance_damping:g}" if c.noise_smoothing or c.covariance_damping
        else f"{task}: white noise, the weighted covariance itself"
        for task, c in {CASES[r["run"]["case"]].task: CASES[r["run"]["case"]]
                        for r in results}.items()
    )  # fmt: skip
    text = f"""# Single-instance adaptation (paper V-B)

Produced by `{command}`:

```
{command}
```

Seeds {seeds}; 10 samples per iteration; KL bound epsilon = {epsilon:g}; the feedback
gains K of the demonstration stay fixed and the optimiser learns the feedforward
torques and covariances. The demonstration is the scripted one of the nominal pose; the
object is displaced before the first iteration. The exploration is each task's preset
(`services/presets.py`): {exploration}.

## Initial noise

Torque-noise variance (Nm², every joint), set by hand per case as in the paper, which
asks that at least 10% of samples touch the object. The calibration column is measured
by the command: for each candidate variance, the share of {CALIBRATION_SAMPLES} samples
(seed {CALIBRATION_SEED}) that touch the object (door: handle turned or door moved;
bottle: lifted 1 cm) and that succeed.

| case | variance | calibration (variance: touched / success) |
|---|---|---|
{chr(10).join(cal_rows)}

## Success rate per iteration

Mean over seeds of the fraction of each iteration's 10 samples that succeed.

| case | optimiser | seeds | success per iteration | first iteration at 100% |
|---|---|---|---|---|
{chr(10).join(rows)}

Mean trajectory cost of each iteration's samples:

| case | optimiser | first iteration | last iteration | best iteration (mean over seeds) |
|---|---|---|---|---|
{chr(10).join(cost_rows)}

{chr(10).join(figures)}
{_lqr_section(trace_rows)}
Raw results: `{out / (name + ".json")}` (not committed; rerun the command).
"""
    report = docs / f"{name}.md"
    report.write_text(text)
    return report
