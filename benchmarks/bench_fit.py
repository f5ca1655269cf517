"""The learner's supervised fit at 1 and 2 torch threads, and where a fit's time goes.

Run: python -m benchmarks.bench_fit [--breakdown | --closed | --dtype]

`GlobalPolicy.fit` with the door and bottle presets' networks and batch sizes on
random data of a run's shapes (the fit's speed depends on the shapes, not the values),
alternating thread counts in one process so that host noise hits both alike. The
learner's thread count is `service.fit_threads` (default 1).

`--breakdown` prints instead, at the door preset's shapes on one thread: the first Adam
of a fresh process (torch imports its compiler stack then), and per step the minibatch
forward and backward against Adam's update, at batch sizes 64 and 512, with torch's
default Adam and its fused one.

`--closed` times whole fits of the door and bottle presets (their steps, batch, network
and a full replay's rows, on `service.fit_threads`' 2 threads) with the fit's `closed`
diagnostic on every row against on the evenly spaced rows it uses, alternating.

`--dtype` times the same whole preset fits in float32 against bfloat16 autocast
(`algorithm.policy.fit_dtype`), at 1 and 2 threads, alternating, with each pair's final
training loss: the speed-up depends on whether the CPU has bfloat16 instructions
(printed), the loss says what the shorter arithmetic costs the fit.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
import torch

from pigps import policy as policy_module
from pigps.policy import GlobalPolicy
from pigps.tasks.registry import task_definition
from pigps.vision import inference_dtype
from services.presets import preset

CASES = {  # name: (preset, hidden, batch size, time input, rows)
    "door preset (2 x 128, batch 512)": ("door", (128, 128), 512, False, 50_000),
    "door, old preset (2 x 128, batch 64)": ("door", (128, 128), 64, False, 50_000),
    "bottle preset (2 x 256, batch 512)": ("bottle", (256, 256), 512, True, 100_000),
    "bottle, old preset (2 x 256, batch 64)": ("bottle", (256, 256), 64, True, 100_000),
    "bottle, batch 256 (2 x 256)": ("bottle", (256, 256), 256, True, 100_000),
    "bottle, 2 x 128 (batch 512)": ("bottle", (128, 128), 512, True, 100_000),
}
DU, T, STEPS, ROUNDS = 8, 200, 400, 3


def observation_size(task: str) -> int:
    """dO of the task under its preset's options (the bottle's relative points: 46)."""
    options = dict(preset(task)["task_options"])
    return task_definition(task, options, 1.0).spec.dO


def timed_fit(
    task: str,
    hidden: tuple[int, ...],
    batch: int,
    time_input: bool,
    rows: int,
    steps: int,
    dtype: str = "float32",
    smooth: bool = False,
) -> tuple[float, GlobalPolicy, float, float]:
    """One fit of random data of a run's shapes -> its seconds, the policy, its `closed`,
    its final loss. `smooth` targets are a function of the observations plus noise, so
    that the loss says how close a fit gets; otherwise they are noise."""
    rng = np.random.default_rng(0)
    dO = observation_size(task)
    policy = GlobalPolicy(dO, DU, hidden, 1.0, 0, T if time_input else None)
    O, Y = rng.normal(size=(rows, dO)), rng.normal(size=(rows, DU))
    if smooth:
        Y = np.tanh(O @ rng.normal(size=(dO, DU)) / np.sqrt(dO)) + 0.1 * Y
    precision = np.broadcast_to(np.eye(DU), (rows, DU, DU))
    t = np.tile(np.arange(T), rows // T)
    start = time.perf_counter()
    report = policy.fit(
        O, Y, precision, np.ones(rows), t=t, lr=1e-3, steps=steps, batch_size=batch, seed=0,
        dtype=dtype,
    )  # fmt: skip
    return time.perf_counter() - start, policy, report.closed, report.final_loss


def steps_per_s(
    task: str, hidden: tuple[int, ...], batch: int, time_input: bool, rows: int
) -> tuple[float, list[np.ndarray]]:
    """Adam steps per second of one fit, and the fitted weights."""
    seconds, policy, _, _ = timed_fit(task, hidden, batch, time_input, rows, STEPS)
    return STEPS / seconds, [p.detach().numpy().copy() for p in policy.net.parameters()]


def first_adam_s() -> float:
    """Seconds the first torch.optim.Adam of a fresh process takes to construct."""
    code = (
        "import time, torch; p = [torch.zeros(1, requires_grad=True)]; "
        "t = time.perf_counter(); torch.optim.Adam(p); print(time.perf_counter() - t)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout)


def step_split(batch: int, fused: bool, steps: int = 400) -> tuple[float, float]:
    """ms per step of (forward + loss + backward, Adam's update), door preset shapes."""
    rng = np.random.default_rng(0)
    dO, rows = observation_size("door"), 20_000
    policy = GlobalPolicy(dO, DU, (128, 128), 1.0, 0)
    z = torch.from_numpy(rng.normal(size=(rows, dO)).astype(np.float32))
    y = torch.from_numpy(rng.normal(size=(rows, DU)).astype(np.float32))
    lam = torch.eye(DU).expand(rows, DU, DU)
    opt = torch.optim.Adam(policy.net.parameters(), lr=1e-3, fused=fused)
    gen = torch.Generator().manual_seed(0)
    grad_s = update_s = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        idx = torch.randint(0, rows, (batch,), generator=gen)
        err = y[idx] - policy.net(z[idx])
        loss = torch.einsum("bu,buv,bv->b", err, lam[idx], err).mean()
        opt.zero_grad()
        loss.backward()
        t1 = time.perf_counter()
        opt.step()
        grad_s, update_s = grad_s + t1 - t0, update_s + time.perf_counter() - t1
    return 1e3 * grad_s / steps, 1e3 * update_s / steps


def breakdown() -> None:
    torch.set_num_threads(1)
    print(f"first Adam of a fresh process: {first_adam_s():.2f} s (torch._dynamo's import)")
    for batch in (64, 512):
        for fused in (False, True):
            step_split(batch, fused, 50)  # warm-up
            grad, update = min((step_split(batch, fused) for _ in range(ROUNDS)), key=sum)
            print(
                f"batch {batch:3d}, {'fused' if fused else 'default'} Adam: "
                f"{grad + update:.2f} ms a step = forward and backward {grad:.2f} "
                f"+ Adam's update {update:.2f}"
            )


PRESET_FITS = {  # name: (preset, hidden, batch, time input, a full replay's rows, steps)
    "door preset": ("door", (128, 128), 512, False, 25_000, 125),
    "bottle preset": ("bottle", (256, 256), 512, True, 50_000, 750),
}


def closed_cost() -> None:
    torch.set_num_threads(2)
    sampled_rows = policy_module._CLOSED_ROWS
    for name, case in PRESET_FITS.items():
        best = {"every row": np.inf, "sampled rows": np.inf}
        closed = {}
        for _ in range(ROUNDS + 2):
            for how, cap in (("every row", 10**9), ("sampled rows", sampled_rows)):
                policy_module._CLOSED_ROWS = cap
                seconds, _, closed[how], _ = timed_fit(*case)
                best[how] = min(best[how], seconds)
        policy_module._CLOSED_ROWS = sampled_rows
        print(
            f"{name} ({case[4]:,} rows, {case[5]} steps of {case[2]}), 2 threads: "
            f"closed on every row {best['every row']:.3f} s a fit (closed "
            f"{closed['every row']:.4f}), on {sampled_rows:,} at most "
            f"{best['sampled rows']:.3f} s (closed {closed['sampled rows']:.4f}): "
            f"{best['sampled rows'] / best['every row']:.2f}x"
        )


def dtype_cost() -> None:
    native = inference_dtype("auto", torch.device("cpu")) == torch.bfloat16
    print(f"this CPU computes bfloat16 natively: {'yes' if native else 'no'}")
    for name, case in PRESET_FITS.items():
        for threads in (1, 2):
            torch.set_num_threads(threads)
            best = {"float32": np.inf, "bfloat16": np.inf}
            loss = {}
            for _ in range(ROUNDS):
                for dtype in best:
                    seconds, _, _, loss[dtype] = timed_fit(*case, dtype=dtype, smooth=True)
                    best[dtype] = min(best[dtype], seconds)
            print(
                f"{name} ({case[5]} steps of {case[2]}), {threads} thread(s): float32 "
                f"{best['float32']:.3f} s a fit (final loss {loss['float32']:.4f}), bfloat16 "
                f"{best['bfloat16']:.3f} s (final loss {loss['bfloat16']:.4f}): "
                f"{best['float32'] / best['bfloat16']:.2f}x"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--breakdown", action="store_true", help="where a fit's time goes")
    parser.add_argument("--closed", action="store_true", help="the closed diagnostic's cost")
    parser.add_argument("--dtype", action="store_true", help="float32 against bfloat16 fits")
    args = parser.parse_args()
    if args.dtype:
        return dtype_cost()
    if args.breakdown:
        return breakdown()
    if args.closed:
        return closed_cost()
    for name, case in CASES.items():
        best = {1: 0.0, 2: 0.0}
        weights: dict[int, list[np.ndarray]] = {}
        for _ in range(ROUNDS):
            for threads in (1, 2):
                torch.set_num_threads(threads)
                rate, weights[threads] = steps_per_s(*case)
                best[threads] = max(best[threads], rate)
        same = all(np.array_equal(a, b) for a, b in zip(weights[1], weights[2], strict=True))
        print(
            f"{name:38s}: 1 thread {best[1]:6.0f} steps/s, 2 threads {best[2]:6.0f} "
            f"steps/s, ratio 1/2 {best[1] / best[2]:.2f}, "
            f"weights {'bit-identical' if same else 'differ'}"
        )


if __name__ == "__main__":
    main()
