"""The neural-network global policy pi_theta(u | o) = N(f_theta(o), C_pi) and its supervised fit."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.optim.adam import adam as adam_step

from pigps.tasks.spec import TaskSpec
from pigps.vision import FEATURE_MAPS, FeatureNet, features, inference_dtype, to_tensor

_NET_PREFIX = "net."
_VISION_PREFIX = "vision."  # an end-to-end policy's own vision layers
MIN_OBS_STD = 1e-3  # the default floor of the normalisation's standard deviations
_STOP_CHECK_STEPS = 50  # how often a fit asks whether to stop
_MIN_IMPROVEMENT = 1e-3  # a held-out score this much below the best counts as progress
# The `closed` diagnostic's rows at most: evenly spaced rows of a larger fit. On all the
# rows its two forward passes were a tenth of a door fit (bench_fit --closed).
_CLOSED_ROWS = 8192


class FitInterrupted(Exception):
    """A fit stopped on request before its last step (the policy is then half-trained)."""


class Adam:
    """torch.optim.Adam (its defaults, no weight decay) bit for bit, through torch's own
    functional step (`torch.optim.adam.adam`): the Optimizer class imports torch's
    compiler stack (torch._dynamo) on first use, 1.2 s of a core that a learner's first
    fit paid beside its workers' rollouts, and the functional step does not."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float):
        self.params = list(params)
        self.lr = lr
        self.exp_avgs = [
            torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params
        ]
        self.exp_avg_sqs = [
            torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params
        ]
        self.steps = [torch.tensor(0.0, dtype=torch.float32) for _ in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        adam_step(
            [self.params[i] for i in live],
            [self.params[i].grad for i in live],
            [self.exp_avgs[i] for i in live],
            [self.exp_avg_sqs[i] for i in live],
            [],
            [self.steps[i] for i in live],
            amsgrad=False,
            beta1=0.9,
            beta2=0.999,
            lr=self.lr,
            weight_decay=0.0,
            eps=1e-8,
            maximize=False,
        )


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run torch on `n` intra-op threads inside, and as before after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def one_torch_thread() -> contextlib.AbstractContextManager[None]:
    """Run torch on one thread inside: workers do, and a rollout repeats bit for bit only
    at the same thread count (the door's do not at 2), so whoever checks a worker's
    rollout by running it again must run it so."""
    return torch_threads(1)


def build_mlp(d_in: int, d_out: int, hidden: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = d_in
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, d_out))
    return nn.Sequential(*layers)


@dataclass(frozen=True)
class FitReport:
    """Losses of the first and last 10% of gradient steps (mean), the step count, and
    the share of the objective on the fit's data that the fit removed (1: the targets are
    reached; 0: nothing gained; NaN without data that the old network missed), measured
    on every row of a fit of up to 8,192 rows and on evenly spaced rows of a larger one."""

    initial_loss: float
    final_loss: float
    steps: int
    closed: float = float("nan")


class _EarlyStop:
    """Tracks a fit's held-out score; remembers the network at the best one."""

    def __init__(self, patience: int, net: nn.Module):
        self.patience, self.net = patience, net
        self.best, self.best_state, self.misses = np.inf, None, 0

    def done(self, score: float) -> bool:
        """Record a score -> True once `patience` scores in a row missed the best by 0.1%."""
        if score < self.best * (1.0 - _MIN_IMPROVEMENT):
            self.misses = 0
        else:
            self.misses += 1
        if score < self.best:
            self.best = score
            self.best_state = {k: v.clone() for k, v in self.net.state_dict().items()}
        return self.misses >= self.patience

    def restore_best(self, score: float) -> None:
        """The last network's held-out `score`: keep it unless an earlier one was better."""
        if score > self.best and self.best_state is not None:
            self.net.load_state_dict(self.best_state)


def _fit_arithmetic(dtype: str) -> Callable[[], contextlib.AbstractContextManager]:
    """A fit's `dtype` (float32, bfloat16, or auto: bfloat16 where the CPU computes it
    natively) -> the context its forward passes run in."""
    if inference_dtype(dtype, torch.device("cpu")) == torch.float32:
        return contextlib.nullcontext
    return lambda: torch.autocast("cpu", dtype=torch.bfloat16)


def _weighted_loss(err: torch.Tensor, lam: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """err: [B, dU], lam: [B, dU, dU], w: [B] -> mean_b w_b err_b^T lam_b err_b."""
    return (w * torch.einsum("bu,buv,bv->b", err, lam, err)).mean()


class GlobalPolicy:
    """MLP mean, frozen observation normalisation, a shared noise covariance.

    With a `horizon` the network also sees the phase of the episode, 2 t / (horizon - 1)
    - 1 in [-1, 1]: a time-invariant policy cannot tell how long to hold a resting state,
    so where a demonstration rests while its target moves on (a grasp before the lift) it
    stalls there. The whole state is flat named float arrays (`to_arrays`), which is
    what checkpoints and the wire carry; `load_arrays` rebuilds an identical policy.
    """

    def __init__(
        self,
        dO: int,
        dU: int,
        hidden: Sequence[int],
        variance: float,
        seed: int,
        horizon: int | None = None,
    ):
        if horizon is not None and horizon < 2:
            raise ValueError(f"a policy's horizon must be at least 2 steps, got {horizon}")
        self.dO, self.dU, self.hidden = dO, dU, tuple(int(h) for h in hidden)
        self.horizon = horizon
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            d_in = dO + (horizon is not None)
            self.net = build_mlp(d_in, dU, self.hidden).to(torch.float32)
        self.obs_mean = np.zeros(dO)
        self.obs_scale = np.ones(dO)
        self.normaliser_fitted = False
        self.cov = variance * np.eye(dU)
        self.vision: FeatureNet | None = None  # `attach_vision`: trained with the network
        self.vision_first_image = False

    def attach_vision(self, net: FeatureNet, first_image: bool) -> None:
        """Train `net` with the policy (end-to-end): O's first 64 columns are its feature
        points of the current image and, with `first_image`, the next 64 those of the
        episode's first. Its weights then travel with the policy's arrays ("vision.*"),
        and `fit_vision` trains them; `fit` leaves them as they are."""
        width = 2 * FEATURE_MAPS * (2 if first_image else 1)
        if self.dO < width:
            raise ValueError(f"an observation of {self.dO} numbers has no {width} feature columns")
        self.vision = net.float().train()
        for p in self.vision.parameters():
            p.requires_grad_(True)
        self.vision_first_image = first_image

    @classmethod
    def for_task(
        cls,
        spec: TaskSpec,
        hidden: Sequence[int],
        time_input: bool,
        variance: float = 1.0,
        seed: int = 0,
    ) -> GlobalPolicy:
        """The policy of a task's dimensions; with `time_input` it sees the phase of spec.T."""
        return cls(spec.dO, spec.dU, hidden, variance, seed, spec.T if time_input else None)

    # -- acting ---------------------------------------------------------------------
    def _inputs(self, O: np.ndarray, t: np.ndarray | int | None) -> torch.Tensor:
        """Normalised O: [..., dO] and, with a horizon, the phase of t (broadcast to
        O.shape[:-1]) -> [..., dO (+1)] float32."""
        O = np.asarray(O, dtype=np.float64)
        z = (O - self.obs_mean) * self.obs_scale
        if self.horizon is not None:
            if t is None:
                raise ValueError("this policy sees the time step: pass t")
            phase = 2.0 * np.broadcast_to(np.asarray(t), O.shape[:-1]) / (self.horizon - 1) - 1.0
            z = np.concatenate([z, phase[..., None]], axis=-1)
        return torch.from_numpy(z.astype(np.float32))

    def mean_actions(self, O: np.ndarray, t: np.ndarray | int | None = None) -> np.ndarray:
        """O: [..., dO], t: the time step(s), broadcastable to O.shape[:-1] (needed only
        with a horizon) -> [..., dU] (float64)."""
        with torch.no_grad():
            return self.net(self._inputs(O, t)).numpy().astype(np.float64)

    def batch_mean_actions(self, O: np.ndarray) -> np.ndarray:
        """O: [N, T, dO] a batch's observations, step t at index t -> [N, T, dU]."""
        return self.mean_actions(O, np.arange(O.shape[1]))

    @property
    def chol(self) -> np.ndarray:
        return np.linalg.cholesky(self.cov)

    # -- supervised learning --------------------------------------------------------
    def fit(
        self,
        O: np.ndarray,
        targets: np.ndarray,
        precision: np.ndarray,
        weights: np.ndarray,
        *,
        t: np.ndarray | None = None,
        lr: float,
        steps: int,
        batch_size: int,
        seed: int,
        should_stop: Callable[[], bool] | None = None,
        patience: int = 0,
        min_obs_std: float = MIN_OBS_STD,
        dropout_columns: int = 0,
        dropout: float = 0.0,
        dtype: str = "float32",
    ) -> FitReport:
        """Minimise mean_m w_m (mu_m - f(o_m))^T Lambda_m (mu_m - f(o_m)) with Adam.

        O: [M, dO], targets: [M, dU], precision: [M, dU, dU], weights: [M] (>= 0);
        t: [M] the time step of each row (needed only with a horizon).
        The precisions are rescaled to unit mean trace per dimension so the learning
        rate means the same whatever the local covariances' magnitude. The observation
        normalisation is frozen at the first call, each column's standard deviation
        floored at `min_obs_std`. `should_stop` is asked every
        50 steps; when it says so the fit raises FitInterrupted.

        With `patience` > 0 a random tenth of the rows is held out and scored every 50
        steps: the fit stops once that many scores in a row fail to improve on the best
        by 0.1%, and keeps the network of the best score; `steps` is then a ceiling.

        With `dropout` > 0 that share of each minibatch's rows (drawn from a generator of
        their own, so the minibatches are those of the fit without it) has its first
        `dropout_columns` observation columns set to their mean (0 once normalised).

        With `dtype` "bfloat16" (or "auto" on a CPU with native bfloat16) the steps'
        forward and backward passes run under torch's autocast; the weights, Adam's
        state, the loss and the held-out and `closed` scores stay float32.
        """
        M = O.shape[0]
        arithmetic = _fit_arithmetic(dtype)
        if dropout > 0 and not 0 < dropout_columns <= self.dO:
            raise ValueError(f"fit: dropout needs 1 to {self.dO} columns, got {dropout_columns}")
        y, lam, w = self._objective_tensors(O, targets, precision, weights)
        if not self.normaliser_fitted:
            self.obs_mean = O.mean(axis=0)
            self.obs_scale = 1.0 / np.maximum(O.std(axis=0), min_obs_std)
            self.normaliser_fitted = True
        if t is not None and np.shape(t) != (M,):
            raise ValueError(f"fit: t must be [M] = [{M}], got {np.shape(t)}")
        z = self._inputs(O, t)

        def objective(rows: torch.Tensor | slice = slice(None)) -> float:
            with torch.no_grad():
                return float(_weighted_loss(y[rows] - self.net(z[rows]), lam[rows], w[rows]))

        sampled = slice(None, None, -(-M // _CLOSED_ROWS))  # every row up to _CLOSED_ROWS
        before = objective(sampled)
        gen = torch.Generator().manual_seed(seed)
        opt = Adam(self.net.parameters(), lr=lr)
        losses = []
        train = held = None
        if patience > 0 and M >= 10:
            order = torch.randperm(M, generator=gen)
            held, train = order[: M // 10], order[M // 10 :]
        stopper = _EarlyStop(patience, self.net) if held is not None else None
        batch = min(batch_size, M if train is None else len(train))
        hiding = torch.Generator().manual_seed(seed + 1) if dropout > 0 else None
        for step in range(steps):
            if step % _STOP_CHECK_STEPS == 0:
                if should_stop is not None and should_stop():
                    raise FitInterrupted(f"fit stopped after {step} of {steps} steps")
                if stopper is not None and stopper.done(objective(held)):
                    break
            idx = torch.randint(0, M if train is None else len(train), (batch,), generator=gen)
            if train is not None:
                idx = train[idx]
            zb = z[idx]  # a copy: indexing by a tensor gathers
            if hiding is not None:
                zb[torch.rand(batch, generator=hiding) < dropout, :dropout_columns] = 0.0
            with arithmetic():
                out = self.net(zb)
            loss = _weighted_loss(y[idx] - out.float(), lam[idx], w[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        if stopper is not None:
            stopper.restore_best(objective(held))
        tenth = max(1, len(losses) // 10)
        return FitReport(
            initial_loss=float(np.mean(losses[:tenth])) if losses else 0.0,
            final_loss=float(np.mean(losses[-tenth:])) if losses else 0.0,
            steps=len(losses),
            closed=1.0 - objective(sampled) / before if before > 0 else float("nan"),
        )

    def _objective_tensors(
        self, O: np.ndarray, targets: np.ndarray, precision: np.ndarray, weights: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Check a fit's arrays (ValueError) -> its targets, precisions and weights as
        float32 tensors. The precisions are rescaled to unit mean trace per dimension so
        the learning rate means the same whatever the local covariances' magnitude."""
        M = O.shape[0]
        if targets.shape != (M, self.dU) or precision.shape != (M, self.dU, self.dU):
            raise ValueError(
                f"fit: O {O.shape}, targets {targets.shape}, precision {precision.shape} "
                "do not agree"
            )
        if weights.shape != (M,) or (weights < 0).any():
            raise ValueError("fit: weights must be [M] and non-negative")
        for name, a in (("O", O), ("targets", targets), ("precision", precision)):
            if not np.isfinite(a).all():
                raise ValueError(f"fit: {name} has non-finite values")
        scale = np.trace(precision, axis1=1, axis2=2).mean() / self.dU
        weights = weights / max(weights.mean(), 1e-300)
        return (
            torch.from_numpy(targets.astype(np.float32)),
            torch.from_numpy((precision / scale).astype(np.float32)),
            torch.from_numpy(weights.astype(np.float32)),
        )

    # -- end-to-end: the vision layers trained with the network ----------------------
    def vision_columns(self, frames: np.ndarray, T: int) -> np.ndarray:
        """The attached vision layers' feature columns of rows whose images are frames
        [M, H, W, 3] uint8, episodes of T steps in order (row m's first image is
        frames[m - m % T]) -> [M, 64] or, with the first image, [M, 128] (float64)."""
        if self.vision is None:
            raise ValueError("this policy has no vision layers of its own (attach_vision)")
        f = features(self.vision, frames).astype(np.float64)
        if not self.vision_first_image:
            return f
        rows = np.arange(len(frames))
        return np.concatenate([f, f[rows - rows % T]], axis=1)

    def with_vision_columns(self, O: np.ndarray, frames: np.ndarray, T: int) -> np.ndarray:
        """O: [M, dO] with its feature columns recomputed by the vision layers as they are
        now (`vision_columns`): what the policy observes on those images today."""
        columns = self.vision_columns(frames, T)
        out = np.array(O, dtype=np.float64, copy=True)
        out[:, : columns.shape[1]] = columns
        return out

    def fit_vision(
        self,
        frames: np.ndarray,
        O: np.ndarray,
        targets: np.ndarray,
        precision: np.ndarray,
        weights: np.ndarray,
        *,
        T: int,
        lr: float,
        steps: int,
        batch_size: int,
        seed: int,
        should_stop: Callable[[], bool] | None = None,
    ) -> FitReport:
        """Minimise `fit`'s objective over the vision layers and the network together
        (end-to-end), each row's feature columns computed from its images.

        frames: [M, H, W, 3] uint8, row m's image, in episodes of T steps (row m is time
        step m % T, its first image frames[m - m % T]); O: [M, dO], whose other columns
        are used as they are; targets, precision, weights as in `fit`, which must have
        run first (it freezes the observation normalisation). The report's `closed` is
        NaN: scoring the whole data would run the vision layers on every image.
        """
        if self.vision is None:
            raise ValueError("fit_vision needs vision layers: attach_vision first")
        if not self.normaliser_fitted:
            raise ValueError("fit_vision after fit: the observation normalisation is unset")
        M = O.shape[0]
        if frames.shape[0] != M or frames.ndim != 4 or frames.dtype != np.uint8:
            raise ValueError(f"fit_vision: frames {frames.shape} {frames.dtype} for {M} rows")
        if T < 1 or M % T:
            raise ValueError(f"fit_vision: {M} rows are not episodes of {T} steps")
        y, lam, w = self._objective_tensors(O, targets, precision, weights)
        O32 = torch.from_numpy(O.astype(np.float32))
        mean = torch.from_numpy(self.obs_mean.astype(np.float32))
        scale = torch.from_numpy(self.obs_scale.astype(np.float32))
        gen = torch.Generator().manual_seed(seed)
        opt = Adam([*self.net.parameters(), *self.vision.parameters()], lr=lr)
        batch = min(batch_size, M)
        losses = []
        self.vision.train()
        for step in range(steps):
            if step % _STOP_CHECK_STEPS == 0 and should_stop is not None and should_stop():
                raise FitInterrupted(f"vision fit stopped after {step} of {steps} steps")
            idx = torch.randint(0, M, (batch,), generator=gen).numpy()
            images = frames[idx]
            if self.vision_first_image:
                images = np.concatenate([images, frames[idx - idx % T]])
            f = self.vision(to_tensor(images))
            columns = torch.cat([f[:batch], f[batch:]], dim=1) if self.vision_first_image else f
            o = torch.cat([columns, O32[idx, columns.shape[1] :]], dim=1)
            z = (o - mean) * scale
            if self.horizon is not None:
                phase = torch.from_numpy(2.0 * (idx % T) / (self.horizon - 1) - 1.0).float()
                z = torch.cat([z, phase[:, None]], dim=1)
            loss = _weighted_loss(y[idx] - self.net(z), lam[idx], w[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        tenth = max(1, len(losses) // 10)
        return FitReport(
            initial_loss=float(np.mean(losses[:tenth])) if losses else 0.0,
            final_loss=float(np.mean(losses[-tenth:])) if losses else 0.0,
            steps=len(losses),
        )

    # -- flat named arrays ----------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {
            _NET_PREFIX + name: p.detach().numpy().copy()
            for name, p in self.net.state_dict().items()
        }
        arrays["obs_mean"] = self.obs_mean.copy()
        arrays["obs_scale"] = self.obs_scale.copy()
        arrays["cov"] = self.cov.copy()
        arrays["normaliser_fitted"] = np.array(self.normaliser_fitted)
        if self.vision is not None:
            arrays.update({_VISION_PREFIX + k: v for k, v in self.vision.to_arrays().items()})
        return arrays

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Load `to_arrays` output; raises ValueError on a missing, extra or misshapen array,
        non-finite values or a covariance that is not positive definite, before changing
        anything (`pigps.interfaces.ArrayState`)."""
        expected = self.to_arrays()
        if set(arrays) != set(expected):
            missing = sorted(set(expected) - set(arrays))
            extra = sorted(set(arrays) - set(expected))
            raise ValueError(f"policy arrays mismatch: missing {missing}, unexpected {extra}")
        for name, ref in expected.items():
            a = np.asarray(arrays[name])
            if a.shape != ref.shape:
                raise ValueError(f"policy array {name}: shape {a.shape}, expected {ref.shape}")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ValueError(f"policy array {name} has non-finite values")
        cov = np.array(arrays["cov"], dtype=np.float64)
        np.linalg.cholesky(cov)  # LinAlgError (a ValueError) if not positive definite
        state = {
            name[len(_NET_PREFIX) :]: torch.from_numpy(np.array(arrays[name], dtype=np.float32))
            for name in expected
            if name.startswith(_NET_PREFIX)
        }
        self.net.load_state_dict(state)
        self.obs_mean = np.array(arrays["obs_mean"], dtype=np.float64)
        self.obs_scale = np.array(arrays["obs_scale"], dtype=np.float64)
        self.cov = cov
        self.normaliser_fitted = bool(arrays["normaliser_fitted"])
        if self.vision is not None:  # checked above: the same names, shapes, finite
            n = len(_VISION_PREFIX)
            own = {k[n:]: v for k, v in arrays.items() if k.startswith(_VISION_PREFIX)}
            self.vision.load_arrays(own)

    def copy(self) -> GlobalPolicy:
        other = GlobalPolicy(self.dO, self.dU, self.hidden, 1.0, seed=0, horizon=self.horizon)
        if self.vision is not None:
            other.attach_vision(FeatureNet(), self.vision_first_image)
        other.load_arrays(self.to_arrays())
        return other
