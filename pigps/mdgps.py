"""MDGPS with PI² and global policy sampling (paper Algorithm 1) as a state machine.

No transport and no simulator: `plan()` says what to roll out this iteration,
`submit()` takes one instance's samples whenever they arrive and runs its PI² step
at once, `finish_iteration()` trains the global policy when every instance is in.
With `pi2_rounds` > 1, `next_round()` re-plans the same instances around their last
step before the fit. The in-process driver and the learner service drive the same object.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from pigps.config import AlgorithmConfig
from pigps.cost_model import CostModel
from pigps.dynamics import GaussianMixture, tuples
from pigps.lingauss import LinearGaussianController
from pigps.lqr import (
    LQRStep,
    StepBound,
    linearise_policy,
    model_based_step,
    shared_prior,
    step_under_prior,
)
from pigps.pi2 import (
    PI2Result,
    floor_covariance,
    pi2_step,
    solve_temperatures,
    weighted_moments,
)
from pigps.policy import FitInterrupted, FitReport, GlobalPolicy
from pigps.samples import SampleBatch
from pigps.tasks.spec import TaskSpec

# Checkpoint array names needed only to resume training, not to act (services.checkpoint).
RESUME_ONLY = ("replay/", "lqr/")

Mode = Literal["local", "global"]
Phase = Literal["init", "global", "global_fixed", "local"]

_INSTANCE_STREAM = 1
_NOISE_STREAM = 2
_FIT_STREAM = 3
_VISION_STREAM = 4
_LQR_STREAM = 5


@dataclass(frozen=True)
class RolloutRequest:
    """One instance's rollouts for one round of one iteration.

    params: [dP] instance parameters; mode: which policy to sample: the local
    `controller`, or the global policy of `policy_version`, with its covariance scaled
    by `noise_scale`, or plus a residual `controller` (no gains: a later round's
    feedforward and covariance) in its stead; seed: the seed of the explicit noise and
    of the simulator; noise_smoothing: its temporal smoothing (`standard_noise`);
    first_sample, whole_samples: a piece of a request of `whole_samples` samples (a job
    of `service.samples_per_job`; 0: the request is whole) runs its samples first_sample
    .. first_sample + n_samples, exactly as the whole request runs them
    (`pigps.driver.execute`).
    """

    iteration: int
    instance: int
    params: np.ndarray
    mode: Mode
    n_samples: int
    seed: int
    noise_scale: float
    policy_version: int
    controller: LinearGaussianController | None = None
    noise_smoothing: float = 0.0
    round: int = 0
    first_sample: int = 0
    whole_samples: int = 0


@dataclass(frozen=True)
class InstanceUpdate:
    """The outcome of one instance's PI² step. kl, eta: [T]."""

    instance: int
    mean_cost: float
    success_rate: float
    kl: np.ndarray
    eta: np.ndarray
    clamped_steps: int


@dataclass(frozen=True)
class IterationReport:
    iteration: int
    phase: Phase
    samples: int
    mean_cost: float
    success_rate: float
    mean_kl: float
    mean_eta: float
    fit_initial_loss: float
    fit_final_loss: float
    # The last PI² round's samples (with pi2_rounds 1 the same as success_rate).
    refined_success_rate: float = float("nan")
    # The share of the fit's objective (distance to its targets) the fit removed.
    fit_closed: float = float("nan")
    # End-to-end: the steps that trained the vision layers too, and their last tenth's
    # mean loss (0 and 0 without).
    vision_fit_steps: int = 0
    vision_fit_loss: float = 0.0


@dataclass
class _Accepted:
    update: InstanceUpdate
    O: np.ndarray  # [M, dO]
    targets: np.ndarray  # [M, dU]
    precision: np.ndarray  # [T, dU, dU]: each row's, by its time step
    weights: np.ndarray  # [M]
    covariance: np.ndarray  # [T, dU, dU]
    feedforward: np.ndarray | None = None  # [T, dU]: a global-mode step's k
    residual: LinearGaussianController | None = None  # what a global-mode round samples next
    replaced: LinearGaussianController | None = None  # a local step's controller before it
    # An LQR step's instance history (`pigps.lqr.fit_models`) before it.
    replaced_history: list[np.ndarray] | None = None
    replaced_bound: StepBound | None = None  # and its adapted bound (`lqr.adapt_bound`)
    frames: np.ndarray | None = None  # [M, H, W, 3] uint8, each row's image (end-to-end)
    # local_step lqr: the batch's (x, u, x') tuples, for the prior of later global steps.
    lqr_tuples: np.ndarray | None = None


def _replayed(
    O: np.ndarray,
    targets: np.ndarray,
    weights: np.ndarray,
    covariance: np.ndarray,
    frames: np.ndarray | None = None,
) -> _Accepted:
    """Training data of an earlier iteration, rebuilt from its checkpointed arrays."""
    T = covariance.shape[0]
    empty = np.zeros(T)
    return _Accepted(
        update=InstanceUpdate(-1, 0.0, 0.0, empty, empty, 0),
        O=O,
        targets=targets,
        precision=np.linalg.inv(covariance),
        weights=weights,
        covariance=covariance,
        frames=frames,
    )


def derive_seed(*words: int) -> int:
    """A 63-bit seed from a tuple of integers, stable across runs and machines."""
    return int(np.random.SeedSequence(list(words)).generate_state(1, dtype=np.uint64)[0] >> 1)


class MDGPS:
    """The algorithm's whole state between iterations, and its transitions."""

    def __init__(
        self,
        config: AlgorithmConfig,
        spec: TaskSpec,
        fixed_instances: np.ndarray,
        initial_controllers: Sequence[LinearGaussianController],
    ):
        fixed_instances = np.atleast_2d(np.asarray(fixed_instances, dtype=np.float64))
        if len(initial_controllers) != len(fixed_instances):
            raise ValueError(
                f"{len(fixed_instances)} fixed instances but {len(initial_controllers)} controllers"
            )
        for c in initial_controllers:
            if (c.T, c.dU, c.dX) != (spec.T, spec.dU, spec.dX):
                raise ValueError(
                    f"controller shape (T, dU, dX)={(c.T, c.dU, c.dX)} does not fit task "
                    f"{(spec.T, spec.dU, spec.dX)}"
                )
        if config.continuation_end > 1 and not spec.instances.ordered:
            raise ValueError(
                f"algorithm.continuation_end={config.continuation_end}: the instances of "
                f"{spec.name} ({', '.join(spec.instances.names)}) only name instances, so "
                "there is no area beyond their range to train on"
            )
        if config.lqr.cost_model == "task" and spec.cost is None:
            raise ValueError(
                f"algorithm.lqr.cost_model=task: {spec.name} declares no cost model "
                "(TaskSpec.cost); use cost_model=fitted"
            )
        self.config = config
        self.spec = spec
        # Where the PI² steps run: `pi2_step` here, or a stand-in with its signature and
        # numbers (the service's child process, services/pi2_process.py).
        self.pi2_runner: Callable[..., PI2Result] = pi2_step
        self.fixed_instances = fixed_instances
        self.local = list(initial_controllers)
        self.policy = GlobalPolicy.for_task(
            spec,
            config.policy.hidden,
            config.policy.time_input,
            config.initial_variance,
            seed=derive_seed(config.seed, _FIT_STREAM),
        )
        self.iteration = 0
        self.round = 0
        self.policy_version = 0
        self.policy_trained = False
        self._plan: list[RolloutRequest] | None = None
        # stale_sampling: the next iteration's plan and the policy it samples, made before
        # this fit (`plan_ahead`); then, during that iteration, the policy it samples.
        self._ahead: tuple[list[RolloutRequest], GlobalPolicy] | None = None
        self._stale: GlobalPolicy | None = None
        self._accepted: dict[int, _Accepted] = {}
        self._params = self.fixed_instances  # this iteration's instances: [I, dP]
        self._rounds: list[dict[int, _Accepted]] = []  # this iteration's earlier rounds
        self._replay: list[list[_Accepted]] = []  # earlier iterations' training data
        # local_step lqr: each fixed instance's recent (x, u, x') tuples, its dynamics prior.
        self._lqr_history: list[list[np.ndarray]] = [[] for _ in self.local]
        self._lqr_bound: list[StepBound] = [StepBound() for _ in self.local]
        # local_step lqr with global sampling: the last iterations' tuples, each of all its
        # instances (the prior of instances with no history), and that prior, by iteration.
        self._lqr_shared: list[np.ndarray] = []
        self._shared_prior: tuple[int, GaussianMixture | None] | None = None
        # The last global-sampling iteration's PI² steps: poses [I, dP] and k [I, T, dU].
        self.last_steps: tuple[np.ndarray, np.ndarray] | None = None

    # -- schedule -------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.iteration >= self.config.iterations

    def phase(self, iteration: int | None = None) -> Phase:
        it = self.iteration if iteration is None else iteration
        if it < self.config.init_iterations:
            return "init"
        return self.config.after_init

    def _mode(self, phase: Phase) -> Mode:
        if self.config.method == "reps" or phase in ("global", "global_fixed"):
            return "global"
        return "local"

    def _instances(self, phase: Phase, iteration: int) -> np.ndarray:
        if phase != "global":
            return self.fixed_instances
        cfg = self.config
        g = iteration - cfg.init_iterations
        fraction = cfg.continuation_end
        if cfg.continuation_iterations > 0:
            ramp = min(1.0, g / cfg.continuation_iterations)
            start, end = cfg.continuation_start, cfg.continuation_end
            fraction = start + (end - start) * ramp
        rng = np.random.default_rng(derive_seed(cfg.seed, _INSTANCE_STREAM, iteration))
        space, n = self.spec.instances, cfg.instances_per_iteration
        if cfg.continuation_around == "demonstrated":
            return space.sample_around(rng, self.fixed_instances, n, fraction)
        return space.sample(rng, n, fraction)

    def plan(self) -> list[RolloutRequest]:
        """This round's rollout requests (the same list until the round ends)."""
        if self.done:
            raise RuntimeError("training is finished: no iteration left to plan")
        if self._plan is None:
            mode = self._mode(self.phase())
            if self.round == 0:
                self._params = self._instances(self.phase(), self.iteration)
            self._plan = [self._request(i, p, mode) for i, p in enumerate(self._params)]
        return self._plan

    def plan_ahead(self) -> list[RolloutRequest] | None:
        """With `stale_sampling`, once this iteration is complete and before its fit: the
        next iteration's requests, which sample the policy before the fit (their
        `policy_version`) at the next iteration's new instances, so that they can run
        while the fit does. None where the next iteration does not sample the global
        policy, or there is none."""
        nxt = self.iteration + 1
        if not self.config.stale_sampling or not self.complete or nxt >= self.config.iterations:
            return None
        if self._mode(self.phase(nxt)) != "global":
            return None
        if self._ahead is None:
            params = self._instances(self.phase(nxt), nxt)
            requests = [self._request(i, p, "global", nxt) for i, p in enumerate(params)]
            self._ahead = (requests, self.policy.copy())
        return self._ahead[0]

    def refresh(self, instance: int) -> RolloutRequest:
        """Re-plan a pending request of this round at the current policy version: a stale
        request that no worker took before the fit ended (the learner serves only the
        newest policy, so it samples that one instead)."""
        plan = self.plan()
        if instance in self._accepted or not 0 <= instance < len(plan):
            raise ValueError(f"instance {instance} of iteration {self.iteration} is not pending")
        plan[instance] = replace(plan[instance], policy_version=self.policy_version)
        return plan[instance]

    def _request(
        self, i: int, params: np.ndarray, mode: Mode, iteration: int | None = None
    ) -> RolloutRequest:
        """Instance i's request for this round (or round 0 of a later `iteration`)."""
        iteration = self.iteration if iteration is None else iteration
        words = (iteration, i) if self.round == 0 else (iteration, i, self.round)
        controller = self.local[i] if mode == "local" else None
        if self.round > 0:
            controller = self._rounds[-1][i].residual
        return RolloutRequest(
            iteration=iteration,
            instance=i,
            params=params,
            mode=mode,
            n_samples=self.config.n_samples,
            seed=derive_seed(self.config.seed, _NOISE_STREAM, *words),
            noise_scale=1.0,
            policy_version=self.policy_version,
            controller=controller,
            noise_smoothing=self.config.noise_smoothing,
            round=self.round,
        )

    @property
    def pending(self) -> list[int]:
        return [r.instance for r in self.plan() if r.instance not in self._accepted]

    @property
    def round_complete(self) -> bool:
        """Every instance of this round is in (`next_round`, or the fit if it is the last)."""
        # Counted, not listed: the learner asks after every batch, and `pending` is
        # linear in the round's instances (thousands in a many-worker run).
        return not self.done and len(self._accepted) == len(self.plan())

    @property
    def rounds(self) -> int:
        """PI² rounds of this iteration: `pi2_rounds` where it samples the global policy;
        one where local controllers carry their steps over to the next iteration."""
        return self.config.pi2_rounds if self._mode(self.phase()) == "global" else 1

    @property
    def complete(self) -> bool:
        """Every round of this iteration is in: `finish_iteration` may fit."""
        return self.round_complete and self.round == self.rounds - 1

    @property
    def updates(self) -> list[tuple[np.ndarray, InstanceUpdate]]:
        """This round's PI² steps so far, by instance: (params [dP], outcome)."""
        plan = self.plan()
        return [(plan[i].params, self._accepted[i].update) for i in sorted(self._accepted)]

    def next_round(self) -> None:
        """Plan another PI² step on this iteration's instances, around their last one."""
        if not self.round_complete or self.complete:
            why = f"instances {self.pending} are pending" if self.pending else "it is the last"
            raise RuntimeError(
                f"round {self.round} of iteration {self.iteration} has no next round: {why}"
            )
        self._rounds.append(self._accepted)
        self._accepted = {}
        self._plan = None
        self.round += 1

    # -- per-instance PI² step ------------------------------------------------------
    def submit(self, instance: int, batch: SampleBatch) -> InstanceUpdate:
        """Run one instance's PI² step on its samples. Raises ValueError on a bad batch."""
        plan = self.plan()
        if not 0 <= instance < len(plan):
            raise ValueError(f"iteration {self.iteration} has no instance {instance}")
        if instance in self._accepted:
            raise ValueError(f"instance {instance} of iteration {self.iteration} already submitted")
        request = plan[instance]
        batch.check(self.spec, request.n_samples)
        before = self.local[request.instance] if request.mode == "local" else None
        history = self._lqr_history[request.instance] if request.mode == "local" else None
        bound = self._lqr_bound[request.instance] if request.mode == "local" else None
        accepted = self._pi2(request, batch)
        accepted.replaced = before
        accepted.replaced_history = history
        accepted.replaced_bound = bound
        self._accepted[instance] = accepted
        return accepted.update

    def retract(self, instance: int) -> None:
        """Undo this round's `submit` of `instance` (its batch turned out to be a lie): it
        is pending again, a local step's controller is the one before it."""
        accepted = self._accepted.pop(instance, None)
        if accepted is None:
            raise ValueError(f"instance {instance} of round {self.round} was not submitted")
        if accepted.replaced is not None:
            self.local[accepted.update.instance] = accepted.replaced
        if accepted.replaced_history is not None:
            self._lqr_history[accepted.update.instance] = accepted.replaced_history
        if accepted.replaced_bound is not None:
            self._lqr_bound[accepted.update.instance] = accepted.replaced_bound

    def policy_of(self, version: int) -> GlobalPolicy:
        """The global policy of `version`: the current one, or during a stale-sampling
        iteration the one before (what its stale requests sample); ValueError otherwise."""
        if version == self.policy_version:
            return self.policy
        if self._stale is not None and version == self.policy_version - 1:
            return self._stale
        raise ValueError(f"no policy {version} here: this is policy {self.policy_version}")

    def _kl_penalty(self, batch: SampleBatch) -> np.ndarray:
        """nu * (-log pi(u|o)) up to a constant, per sample and step: [N, T]."""
        err = batch.U - self.policy.batch_mean_actions(batch.O)
        prec = np.linalg.inv(self.policy.cov)
        return self.config.kl_penalty * 0.5 * np.einsum("ntu,uv,ntv->nt", err, prec, err)

    def _sampling_cov(self, request: RolloutRequest, T: int) -> np.ndarray:
        """The covariance the global policy's samples were drawn with: [T, dU, dU]."""
        cov = self.policy_of(request.policy_version).cov
        return np.broadcast_to(request.noise_scale * cov, (T, *cov.shape))

    def _pi2(self, request: RolloutRequest, batch: SampleBatch) -> _Accepted:
        cfg = self.config
        N, T = batch.costs.shape
        costs = batch.costs
        if request.mode == "local":
            controller = self.local[request.instance]
            if cfg.kl_penalty > 0 and self.policy_trained:
                costs = costs + self._kl_penalty(batch)
            if cfg.local_step == "lqr":
                return self._lqr(request, batch, costs)
            kbar = controller.feedforward_samples(batch.X, batch.U)
        elif cfg.local_step == "lqr":
            return self._lqr_global(request, batch, costs)
        else:
            kbar = batch.U - self.policy_of(request.policy_version).batch_mean_actions(batch.O)

        if cfg.method == "reps":
            # Episodic weights: one temperature for the whole trajectory, no local policy.
            temps = solve_temperatures(costs.sum(axis=1, keepdims=True), cfg.epsilon)
            weights = np.repeat(temps.weights, T, axis=1)
            _, C = weighted_moments(kbar, weights, cfg.cov_floor)
            eta, kl, clamped = temps.eta.repeat(T), temps.kl.repeat(T), temps.clamped.repeat(T)
            targets = batch.U
        else:
            if request.controller is not None:  # a local controller, or a later round's residual
                C_old, k_old = request.controller.C, request.controller.k
                if request.mode == "local":  # kbar is about the controller that made it
                    k_old = controller.k
            else:
                C_old, k_old = self._sampling_cov(request, T), np.zeros(kbar.shape[1:])
            epsilon = cfg.epsilon
            if request.mode == "local" and cfg.local_epsilon is not None:
                epsilon = cfg.local_epsilon
            result = self.pi2_runner(
                kbar,
                costs,
                epsilon,
                cfg.cov_floor,
                C_old,
                cfg.covariance_damping,
                cfg.unbiased_covariance,
                k_old if cfg.covariance_about == "old_mean" else None,
            )
            weights, C = result.temperatures.weights, result.C
            eta, kl = result.temperatures.eta, result.temperatures.kl
            clamped = result.temperatures.clamped
            if request.mode == "local":
                self.local[request.instance] = controller.with_feedforward(result.k, result.C)
                optimised = self.local[request.instance].mean_actions(batch.X)  # K x + k_new
            else:
                optimised = batch.U - kbar + result.k[None]
            targets = optimised if cfg.method == "pigps" else batch.U

        # PI-GPS fits every optimised control equally; the baselines reuse P_it.
        sample_weights = np.ones((N, T)) if cfg.method == "pigps" else weights * N
        if cfg.method == "pigps" and cfg.policy.failed_weight != 1:
            sample_weights[~np.asarray(batch.success, dtype=bool)] = cfg.policy.failed_weight
        update = InstanceUpdate(
            instance=request.instance,
            mean_cost=float(batch.costs.sum(axis=1).mean()),
            success_rate=float(np.mean(batch.success)),
            kl=kl,
            eta=eta,
            clamped_steps=int(np.sum(clamped)),
        )
        return _Accepted(
            update=update,
            O=batch.O.reshape(N * T, -1),
            targets=targets.reshape(N * T, -1),
            precision=np.linalg.inv(C),
            weights=sample_weights.reshape(N * T),
            covariance=C,
            frames=_rows(batch.frames),
            feedforward=result.k if request.mode == "global" and cfg.method == "pigps" else None,
            # Only a later round needs it (and replay would keep its [T, dU, dX] zeros).
            residual=self._residual(result.k, C)
            if request.mode == "global" and cfg.method != "reps" and self.rounds > 1
            else None,
        )

    def _lqr(self, request: RolloutRequest, batch: SampleBatch, costs: np.ndarray) -> _Accepted:
        """`local_step` lqr: the fixed instance's controller takes a model-based step;
        the fit's targets are the new controller's mean actions at the samples' states."""
        cfg, i = self.config, request.instance
        step, self._lqr_history[i], bound = model_based_step(
            self.local[i],
            batch,
            costs,
            self._lqr_history[i],
            cfg.lqr.epsilon,
            cfg.lqr.cost_window,
            cfg.lqr.prior_batches,
            cfg.lqr.components,
            seed=derive_seed(cfg.seed, _LQR_STREAM, self.iteration, i),
            bound=self._lqr_bound[i] if cfg.lqr.adapt_bound else None,
            prior=self._iteration_prior() if cfg.lqr.prior == "shared" else None,
            cost_state=cfg.lqr.cost_state,
            known=self._known_cost,
        )
        if bound is not None:
            self._lqr_bound[i] = bound
        if cfg.lqr.noise_floor > 0:
            floored = floor_covariance(step.controller.C, cfg.lqr.noise_floor)
            step = replace(step, controller=replace(step.controller, C=floored))
        epsilon = cfg.lqr.epsilon * self._lqr_bound[i].multiplier
        self.local[i] = step.controller
        return _lqr_accepted(i, batch, step, epsilon, self._keeps_shared_history)

    def _lqr_global(
        self, request: RolloutRequest, batch: SampleBatch, costs: np.ndarray
    ) -> _Accepted:
        """`local_step` lqr on the global policy's samples (MDGPS's C-step, Montgomery &
        Levine 2016): the policy linearised about the samples is the controller they came
        from; an LQR step of at most `lqr.epsilon` from it under dynamics fitted with the
        prior of the earlier iterations' tuples (no instance has a history of its own);
        the fit's targets are the new controller's mean actions at the samples' states."""
        cfg, i = self.config, request.instance
        T = batch.costs.shape[1]
        policy = self.policy_of(request.policy_version)
        sampled = linearise_policy(
            batch.X, policy.batch_mean_actions(batch.O), np.array(self._sampling_cov(request, T))
        )
        step = step_under_prior(
            sampled,
            batch,
            costs,
            self._iteration_prior(),
            cfg.lqr.epsilon,
            cfg.lqr.cost_window,
            cfg.lqr.components,
            seed=derive_seed(cfg.seed, _LQR_STREAM, self.iteration, i),
            cost_state=cfg.lqr.cost_state,
            known=self._known_cost,
        )
        return _lqr_accepted(i, batch, step, cfg.lqr.epsilon, keep_tuples=True)

    @property
    def _known_cost(self) -> CostModel | None:
        """The task's declared cost for the LQR step's model (`lqr.cost_model` task)."""
        return self.spec.cost if self.config.lqr.cost_model == "task" else None

    def _iteration_prior(self) -> GaussianMixture | None:
        """The dynamics prior fitted to every instance's tuples of the last
        `lqr.prior_batches` iterations, once an iteration; None in the first."""
        if self._shared_prior is None or self._shared_prior[0] != self.iteration:
            cfg = self.config
            seed = derive_seed(cfg.seed, _LQR_STREAM, self.iteration)
            self._shared_prior = (
                self.iteration,
                shared_prior(self._lqr_shared, cfg.lqr.components, seed),
            )
        return self._shared_prior[1]

    @property
    def _keeps_shared_history(self) -> bool:
        """local_step lqr with a shared prior, or with some iteration sampling the global
        policy: the steps need the earlier iterations' tuples of every instance."""
        cfg = self.config
        return cfg.local_step == "lqr" and (
            cfg.lqr.prior == "shared"
            or any(self._mode(self.phase(it)) == "global" for it in range(cfg.iterations))
        )

    def _residual(self, k: np.ndarray, C: np.ndarray) -> LinearGaussianController:
        """What a later round adds to the global policy: k [T, dU] and C [T, dU, dU]."""
        return LinearGaussianController(K=np.zeros((*k.shape, self.spec.dX)), k=k, C=C)

    # -- global step ----------------------------------------------------------------
    def finish_iteration(self, should_stop: Callable[[], bool] | None = None) -> IterationReport:
        """Train the global policy on every instance's optimised controls; advance.

        `should_stop` goes to the fit: on FitInterrupted the policy is restored and the
        iteration stays complete, so finishing it again gives the same result.
        """
        if not self.complete:
            waits = f"instances {self.pending}" if self.pending else "its next PI² round"
            raise RuntimeError(f"iteration {self.iteration} still waits for {waits}")
        cfg = self.config
        accepted = [self._accepted[i] for i in sorted(self._accepted)]
        first = [r[i] for r in self._rounds[:1] for i in sorted(r)] or accepted
        lr = cfg.policy.lr_init if self.phase() == "init" else cfg.policy.lr_global
        data = [a for earlier in self._replay for a in earlier] + accepted
        T = self.spec.T  # every instance's rows are [N, T] flattened: step = row % T
        before = self.policy.to_arrays()
        try:
            fit, vision_fit = self._fit(data, T, lr, should_stop)
        except FitInterrupted:
            self.policy.load_arrays(before)
            raise
        # Paper IV-B: C_pi = sum_{i,t} C_{p_i,t} / (N T), averaged over instances and time.
        # From the first round's steps: later rounds refine the targets, not the noise.
        self.policy.cov = np.mean([a.covariance.mean(axis=0) for a in first], axis=0)
        if self.iteration + 1 == cfg.init_iterations and cfg.after_init != "local":
            # Paper V-C: more exploration once new random instances are sampled.
            self.policy.cov = self.policy.cov * cfg.global_noise_scale
        if cfg.policy_noise_floor > 0:
            self.policy.cov = floor_covariance(self.policy.cov, cfg.policy_noise_floor)
        updates = [a.update for a in first]  # what the sampled policy itself did
        report = IterationReport(
            iteration=self.iteration,
            phase=self.phase(),
            samples=sum(r.n_samples for r in self.plan()) * self.rounds,
            mean_cost=float(np.mean([u.mean_cost for u in updates])),
            success_rate=float(np.mean([u.success_rate for u in updates])),
            mean_kl=float(np.mean([u.kl.mean() for u in updates])),
            mean_eta=float(np.mean([u.eta.mean() for u in updates])),
            fit_initial_loss=fit.initial_loss,
            fit_final_loss=fit.final_loss,
            refined_success_rate=float(np.mean([a.update.success_rate for a in accepted])),
            fit_closed=fit.closed,
            vision_fit_steps=vision_fit.steps if vision_fit is not None else 0,
            vision_fit_loss=vision_fit.final_loss if vision_fit is not None else 0.0,
        )
        if cfg.replay_iterations > 0:
            self._replay = [*self._replay, accepted][-cfg.replay_iterations :]
        if self._keeps_shared_history:
            this = np.concatenate([a.lqr_tuples for a in accepted])
            self._lqr_shared = [*self._lqr_shared, this][-cfg.lqr.prior_batches :]
        self.last_steps = None
        if all(a.feedforward is not None for a in accepted):
            plan = self.plan()
            self.last_steps = (
                np.stack([plan[i].params for i in sorted(self._accepted)]),
                np.stack([a.feedforward for a in accepted]),
            )
        self.iteration += 1
        self.round = 0
        self.policy_version += 1
        self.policy_trained = True
        self._plan, self._stale = self._ahead or (None, None)
        if self._plan is not None:
            self._params = np.stack([r.params for r in self._plan])
        self._ahead = None
        self._accepted = {}
        self._rounds = []
        return report

    def _fit(
        self, data: list[_Accepted], T: int, lr: float, should_stop: Callable[[], bool] | None
    ) -> tuple[FitReport, FitReport | None]:
        """The supervised fit -> its report and, for a policy with its own vision layers
        (end-to-end), that of the steps that train them too; else None."""
        cfg = self.config
        policy = self.policy
        O = np.concatenate([a.O for a in data])
        targets = np.concatenate([a.targets for a in data])
        precision = _row_precisions(data, T)
        weights = np.concatenate([a.weights for a in data])
        frames = None
        if policy.vision is not None:
            if any(a.frames is None for a in data):
                raise ValueError("an end-to-end fit needs the image of every row it trains on")
            frames = np.concatenate([a.frames for a in data])
            # The layers changed since most of these rows were observed: what they see now.
            O = policy.with_vision_columns(O, frames, T)
        fit = policy.fit(
            O,
            targets,
            precision,
            weights,
            t=np.concatenate([np.tile(np.arange(T), len(a.O) // T) for a in data]),
            lr=lr,
            steps=cfg.policy.steps,
            batch_size=cfg.policy.batch_size,
            seed=derive_seed(cfg.seed, _FIT_STREAM, self.iteration),
            should_stop=should_stop,
            patience=cfg.policy.patience,
            min_obs_std=cfg.policy.min_obs_std,
            dropout_columns=self.spec.image_columns,
            dropout=cfg.policy.feature_dropout if self.spec.image_columns else 0.0,
            dtype=cfg.policy.fit_dtype,
        )
        if frames is None or cfg.policy.vision_steps == 0:
            return fit, None
        vision_fit = policy.fit_vision(
            frames,
            O,
            targets,
            precision,
            weights,
            T=T,
            lr=cfg.policy.vision_lr,
            steps=cfg.policy.vision_steps,
            batch_size=cfg.policy.vision_batch_size,
            seed=derive_seed(cfg.seed, _VISION_STREAM, self.iteration),
            should_stop=should_stop,
        )
        return fit, vision_fit

    # -- checkpoints: flat arrays only ---------------------------------------------
    def state_arrays(self) -> dict[str, np.ndarray]:
        """The state between iterations as named arrays (a checkpoint's content); names
        starting with RESUME_ONLY (the replay buffer) matter only to resume training;
        steps/ holds the iteration's PI² steps if it sampled the global policy
        (`lab.diagnose`)."""
        arrays = {f"policy/{k}": v for k, v in self.policy.to_arrays().items()}
        for i, c in enumerate(self.local):
            arrays.update({f"local/{i}/{k}": v for k, v in c.to_arrays().items()})
        for k, earlier in enumerate(self._replay):
            for i, a in enumerate(earlier):
                for name in ("O", "targets", "weights", "covariance"):
                    arrays[f"replay/{k}/{i}/{name}"] = getattr(a, name)
                if a.frames is not None:
                    arrays[f"replay/{k}/{i}/frames"] = a.frames
        for i, history in enumerate(self._lqr_history):
            arrays.update({f"lqr/{i}/{k}": z for k, z in enumerate(history)})
        arrays.update({f"lqr/shared/{k}": z for k, z in enumerate(self._lqr_shared)})
        if self.config.lqr.adapt_bound:  # [I, 3]: multiplier, previous, predicted (nan: none)
            arrays["lqr/bound"] = np.array(
                [[b.multiplier, _or_nan(b.previous), _or_nan(b.predicted)] for b in self._lqr_bound]
            )
        if self.last_steps is not None:
            arrays["steps/params"], arrays["steps/feedforward"] = self.last_steps
        arrays["iteration"] = np.array(self.iteration)
        arrays["policy_version"] = np.array(self.policy_version)
        arrays["policy_trained"] = np.array(self.policy_trained)
        arrays["fixed_instances"] = self.fixed_instances
        return arrays

    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        if not np.allclose(arrays["fixed_instances"], self.fixed_instances):
            raise ValueError("checkpoint was made with other fixed instances")
        self.policy.load_arrays(
            {k[len("policy/") :]: v for k, v in arrays.items() if k.startswith("policy/")}
        )
        self.local = [
            LinearGaussianController.from_arrays(
                {k: arrays[f"local/{i}/{k}"] for k in ("K", "k", "C")}
            )
            for i in range(len(self.local))
        ]
        self._replay = []
        k = 0
        while f"replay/{k}/0/O" in arrays:
            earlier, i = [], 0
            while f"replay/{k}/{i}/O" in arrays:
                get = lambda name, k=k, i=i: arrays[f"replay/{k}/{i}/{name}"]  # noqa: E731
                frames = arrays.get(f"replay/{k}/{i}/frames")
                earlier.append(
                    _replayed(get("O"), get("targets"), get("weights"), get("covariance"), frames)
                )
                i += 1
            self._replay.append(earlier)
            k += 1
        self._lqr_history = [_numbered(arrays, f"lqr/{i}/") for i in range(len(self.local))]
        self._lqr_shared = _numbered(arrays, "lqr/shared/")
        self._shared_prior = None
        self._lqr_bound = [
            StepBound(float(m), _nan_or(p), _nan_or(q))
            for m, p, q in arrays.get(
                "lqr/bound", np.tile([1.0, np.nan, np.nan], (len(self.local), 1))
            )
        ]
        self.last_steps = None
        if "steps/params" in arrays:
            self.last_steps = (arrays["steps/params"], arrays["steps/feedforward"])
        self.iteration = int(arrays["iteration"])
        self.policy_version = int(arrays["policy_version"])
        self.policy_trained = bool(arrays["policy_trained"])
        self.round = 0
        self._plan = None
        self._ahead = self._stale = None
        self._accepted = {}
        self._rounds = []


def _or_nan(x: float | None) -> float:
    return np.nan if x is None else x


def _nan_or(x: float) -> float | None:
    return None if np.isnan(x) else float(x)


def _numbered(arrays: dict[str, np.ndarray], prefix: str) -> list[np.ndarray]:
    """arrays[prefix + "0"], arrays[prefix + "1"], ... for as long as they go on."""
    found = []
    while f"{prefix}{len(found)}" in arrays:
        found.append(arrays[f"{prefix}{len(found)}"])
    return found


def _lqr_accepted(
    instance: int, batch: SampleBatch, step: LQRStep, epsilon: float, keep_tuples: bool
) -> _Accepted:
    """An LQR step's outcome and training rows: the targets are the new controller's mean
    actions at the samples' states; `keep_tuples` keeps the batch's (x, u, x') tuples
    for the prior of later global-sampling steps."""
    N, T = batch.costs.shape
    C = step.controller.C
    update = InstanceUpdate(
        instance=instance,
        mean_cost=float(batch.costs.sum(axis=1).mean()),
        success_rate=float(np.mean(batch.success)),
        kl=np.full(T, step.kl),
        eta=np.full(T, step.eta),
        clamped_steps=int(step.kl > epsilon) * T,  # even the smallest step broke it
    )
    return _Accepted(
        update=update,
        O=batch.O.reshape(N * T, -1),
        targets=step.controller.mean_actions(batch.X).reshape(N * T, -1),
        precision=np.linalg.inv(C),
        weights=np.ones(N * T),
        covariance=C,
        frames=_rows(batch.frames),
        lqr_tuples=tuples(batch.X, batch.U) if keep_tuples else None,
    )


def _row_precisions(data: list[_Accepted], T: int) -> np.ndarray:
    """Each accepted batch's [T, dU, dU] precisions, one per row of its [M = n T] rows
    (sample-major, as its O and targets) -> [sum M, dU, dU], copied once."""
    counts = [len(a.O) // T for a in data]
    out = np.empty((sum(counts), *data[0].precision.shape))
    start = 0
    for a, n in zip(data, counts, strict=True):
        out[start : start + n] = a.precision
        start += n
    return out.reshape(-1, *out.shape[2:])


def _rows(frames: np.ndarray | None) -> np.ndarray | None:
    """[N, T, H, W, 3] images -> [N T, H, W, 3], the rows' order of the fit's arrays."""
    return None if frames is None else frames.reshape(-1, *frames.shape[2:])
