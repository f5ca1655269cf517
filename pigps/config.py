"""Algorithm configuration: pydantic models with documented defaults that reject unknown keys."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PolicyConfig(_Strict):
    """The neural-network global policy and its supervised fit."""

    hidden: tuple[int, ...] = Field((40, 40), description="Hidden layer widths (ReLU).")
    lr_init: float = Field(5e-3, gt=0, description="Adam learning rate while initialising.")
    lr_global: float = Field(
        1e-3, gt=0, description="Adam learning rate after initialisation (paper: 5x-50x lower)."
    )
    steps: int = Field(400, ge=0, description="Gradient steps per supervised fit.")
    batch_size: int = Field(64, ge=1, description="Minibatch size of the supervised fit.")
    patience: int = Field(
        0,
        ge=0,
        description=(
            "Stop a fit once its held-out loss (a tenth of the rows, scored every 50 steps) "
            "has not improved this many times in a row; `steps` is then a ceiling. 0: off."
        ),
    )
    time_input: bool = Field(
        False,
        description="The network also sees the phase of the episode (pigps.policy.GlobalPolicy).",
    )
    min_obs_std: float = Field(
        1e-3,
        gt=0,
        description=(
            "Floor of each observation column's standard deviation in the normalisation "
            "(frozen at the first fit): a column that barely varied then is scaled by at "
            "most 1/min_obs_std."
        ),
    )
    failed_weight: float = Field(
        1.0,
        ge=0,
        le=1,
        description=(
            "Weight in the fit of the rows of samples that failed the task's success test, "
            "against 1 for those that succeeded, for PI-GPS's PI² steps (the LQR step's rows "
            "and the baselines' weights are untouched). 1: every optimised control equally, "
            "the paper. Below 1, the policy imitates less of what it did on rollouts that "
            "failed, such as holding a grasped bottle still."
        ),
    )
    feature_dropout: float = Field(
        0.0,
        ge=0,
        lt=1,
        description=(
            "Camera runs with feature points: the share of each minibatch's rows whose "
            "current-image feature points the fit replaces by their mean, so that the "
            "policy learns its actions from the state and the time as well as from the "
            "image (a policy that keys on the image alone may wait for the picture of a "
            "lifted bottle before it lifts). No effect where the observation holds none "
            "(state-based runs, camera_input = pose). 0: off, the paper."
        ),
    )
    fit_dtype: Literal["float32", "bfloat16", "auto"] = Field(
        "float32",
        description=(
            "The arithmetic of the fit's forward and backward passes: bfloat16 runs them "
            "under torch's autocast (the weights, Adam and the loss stay float32), about "
            "2.5x faster a step on a CPU with bfloat16 instructions (AVX512_BF16, AMX) and "
            "slower on one without (benchmarks.bench_fit --dtype); auto: bfloat16 where the "
            "CPU has it natively. The policy acts in float32 either way."
        ),
    )
    vision_training: Literal["frozen", "end-to-end"] = Field(
        "frozen",
        description=(
            "A camera run's vision layers: frozen after pre-training (the paper), or "
            "end-to-end: each fit then also trains them with the network for "
            "`vision_steps` steps on the rollouts' images (the paper's future work)."
        ),
    )
    vision_steps: int = Field(100, ge=0, description="End-to-end steps per fit.")
    vision_lr: float = Field(1e-4, gt=0, description="Adam learning rate of the end-to-end steps.")
    vision_batch_size: int = Field(
        32, ge=1, description="Rows per end-to-end step (each needs its images through the CNN)."
    )


class LQRConfig(_Strict):
    """The model-based local step (`local_step = "lqr"`, pigps.lqr.model_based_step)."""

    epsilon: float = Field(
        0.5,
        gt=0,
        description=(
            "Bound on the mean per-step KL between a local controller and the one that "
            "sampled it, under the fitted dynamics."
        ),
    )
    cost_window: int = Field(
        0,
        ge=0,
        description=(
            "Each step's quadratic cost model is fitted to the samples of this many steps "
            "either side too (10 samples alone barely constrain it). Only for a cost that "
            "does not change over that many steps: the point mass's does, and diverges."
        ),
    )
    prior_batches: int = Field(
        3,
        ge=1,
        description="The instance's batches (this and earlier ones) its dynamics prior is fit to.",
    )
    components: int = Field(4, ge=1, description="Gaussians of the dynamics prior's mixture.")
    cost_state: Literal["current", "next"] = Field(
        "current",
        description=(
            "Which state the task's cost of step t is of. current: x_t (the cost model is "
            "fitted in [x_t, u_t]). next: x_{t+1}, the state the step leads to, as "
            "Gymnasium's MuJoCo rewards are: fitted in [x_{t+1}, u_t] and carried back "
            "through the fitted dynamics, which couples state and action in its curvature."
        ),
    )
    noise_floor: float = Field(
        0.0,
        ge=0,
        description=(
            "Minimum eigenvalue of a fixed instance's controller covariance after each LQR "
            "step (0: none). The step only shrinks the noise, and its bound is measured in "
            "units of it, so without a floor exploration and the steps' reach both fade."
        ),
    )
    prior: Literal["instance", "shared"] = Field(
        "instance",
        description=(
            "What a fixed instance's dynamics prior is fitted to. instance: its own last "
            "prior_batches batches. shared: every instance's tuples of the last "
            "prior_batches iterations, one mixture an iteration (the prior the GPS work "
            "fits over all its conditions); an instance's own history until the first "
            "iteration ends. Global-sampling steps always use the shared one."
        ),
    )
    cost_model: Literal["fitted", "task"] = Field(
        "fitted",
        description=(
            "The quadratic cost model of each step. fitted: regressed on the samples' "
            "costs (the task's cost is a black box; `cost_window`, `cost_state`). task: the "
            "task's declared cost (`TaskSpec.cost`: distances between points of the state "
            "and the action's square, as `gym:Reacher-v5` and `gym:Pusher-v5` declare "
            "theirs), expanded about the samples as the GPS work does with its known cost."
        ),
    )
    adapt_bound: bool = Field(
        False,
        description=(
            "Adapt each instance's bound between its steps (Levine & Abbeel 2014): epsilon "
            "times a multiplier in [0.1, 10] that grows when the fitted models predicted "
            "the last step's improvement and shrinks when they did not."
        ),
    )


class AlgorithmConfig(_Strict):
    """MDGPS with PI² (paper Algorithm 1) and the simulated-comparison baselines."""

    method: Literal["pigps", "pigps_w", "reps"] = Field(
        "pigps",
        description=(
            "pigps: fit the global policy to the PI²-optimised local controls; "
            "pigps_w: PI² local step, global fit on samples weighted by P_it; "
            "reps: no local policy, global policy sampled and fit on reweighted samples."
        ),
    )
    epsilon: float = Field(1.0, gt=0, description="KL bound of each PI² step, per time step.")
    local_epsilon: float | None = Field(
        None,
        gt=0,
        description=(
            "KL bound of the PI² steps on local-controller samples (initialisation, local "
            "policy sampling); None: epsilon."
        ),
    )
    n_samples: int = Field(10, ge=2, description="Rollouts per instance per iteration.")
    init_iterations: int = Field(
        2, ge=0, description="Iterations of local policy sampling on the fixed instances."
    )
    iterations: int = Field(7, ge=1, description="Total iterations, initialisation included.")
    after_init: Literal["global", "global_fixed", "local"] = Field(
        "global",
        description=(
            "global: new random instances each iteration, noisy global policy sampled; "
            "global_fixed: the noisy global policy sampled on the fixed instances; "
            "local: keep sampling the local controllers on the fixed instances."
        ),
    )
    instances_per_iteration: int = Field(
        5, ge=1, description="Random instances drawn per global-sampling iteration."
    )
    cov_floor: float = Field(
        1e-6, gt=0, description="Minimum eigenvalue of every optimised covariance."
    )
    noise_smoothing: float = Field(
        0.0,
        ge=0,
        le=50,
        description=(
            "Standard deviation, in time steps, of the Gaussian filter applied to the "
            "exploration noise over time (0: white noise)."
        ),
    )
    covariance_damping: float = Field(
        0.0,
        ge=0,
        description=(
            "PI² covariance update: the old covariance scaled by the damped "
            "maximum-likelihood factor, its power 1/damping (reference implementation: 2); "
            "0 takes the weighted sample covariance itself, floored at cov_floor."
        ),
    )
    kl_penalty: float = Field(
        0.0,
        ge=0,
        description=(
            "Weight of the KL-to-global penalty added to the cost during local sampling "
            "(Levine et al. 2016 app. A); 0 disables it."
        ),
    )
    global_noise_scale: float = Field(
        1.0,
        gt=0,
        description=(
            "Multiplies C_pi once, when initialisation hands over to global sampling "
            "(the paper raises the noise so random poses still get touched)."
        ),
    )
    initial_variance: float = Field(1.0, gt=0, description="Initial global-policy variance.")
    policy_noise_floor: float = Field(
        0.0,
        ge=0,
        description=(
            "Minimum eigenvalue of the global policy's covariance after each fit (0: none). "
            "The policy's noise is the local steps' mean covariance, which an LQR step only "
            "shrinks; a floor keeps global sampling exploring."
        ),
    )
    replay_iterations: int = Field(
        0,
        ge=0,
        description=(
            "Also fit the global policy on the optimised controls of this many previous "
            "iterations (experience replay, against forgetting earlier instances)."
        ),
    )
    continuation_iterations: int = Field(
        0,
        ge=0,
        description=(
            "Global-sampling iterations over which the instance area grows from "
            "`continuation_start` to the full range (0: full range at once)."
        ),
    )
    continuation_start: float = Field(
        1.0, gt=0, le=1, description="Fraction of the instance range at the first global iteration."
    )
    continuation_end: float = Field(
        1.0,
        ge=1,
        le=2,
        description=(
            "Fraction of the instance range the area reaches once the continuation is over "
            "(from then on every global iteration draws from it). Above 1, training poses "
            "also come from beyond the range that evaluation draws from, so that its edges "
            "lie inside the area the policy trained on."
        ),
    )
    continuation_around: Literal["centre", "demonstrated"] = Field(
        "centre",
        description=(
            "Where the continuation's area grows from: a box about the range's centre, or "
            "boxes about the fixed (demonstrated) instances (paper V-C)."
        ),
    )
    unbiased_covariance: bool = Field(
        False,
        description=(
            "Divide PI²'s weighted covariance by 1 - sum_i w_it^2 (the reliability-weights "
            "correction): uninformative weights then leave the noise as it was, instead of "
            "shrinking it by the few samples' own spread every iteration."
        ),
    )
    covariance_about: Literal["new_mean", "old_mean"] = Field(
        "new_mean",
        description=(
            "The mean PI²'s weighted covariance is taken about: the new one (the paper's "
            "formula) or the one the samples were drawn about (PI²-CMA, Stulp and Sigaud "
            "2012): then a greedy step keeps the spread of the step it took instead of "
            "collapsing the noise to cov_floor, and uninformative weights keep it as it "
            "was; the noise then hardly shrinks (it lost on every single-instance case, "
            "docs/single_instance.md)."
        ),
    )
    pi2_rounds: int = Field(
        1,
        ge=1,
        description=(
            "PI² steps per instance between two global fits where the global policy is "
            "sampled: each round after the first samples the global policy plus the last "
            "step's feedforward and covariance, so the fit's targets carry several steps "
            "of improvement; the global noise follows the first round. Local-sampling "
            "iterations take one step: their controllers keep it for the next."
        ),
    )
    stale_sampling: bool = Field(
        False,
        description=(
            "Not the paper's algorithm, a measured variant (docs/benchmarks.md): while an "
            "iteration's fit runs, the workers already sample the next global-sampling "
            "iteration's new instances with the policy before that fit, and its PI² "
            "steps are taken about that policy. A resumed run plans its next iteration "
            "afresh."
        ),
    )
    local_step: Literal["pi2", "lqr"] = Field(
        "pi2",
        description=(
            "The step of each local controller sampled on a fixed instance: pi2 (the paper) "
            "or lqr, the earlier GPS step: dynamics and a quadratic cost fitted to the "
            "samples, then a KL-constrained LQR step that also changes the feedback gains "
            "(`lqr` below). On the global policy's samples the step starts from the "
            "policy linearised about them (MDGPS's C-step) under a dynamics prior fitted "
            "to the earlier iterations' tuples. lqr needs method pigps and pi2_rounds 1."
        ),
    )
    lqr: LQRConfig = Field(default_factory=LQRConfig)
    seed: int = Field(0, ge=0, description="Seed of instances, noise and network initialisation.")
    policy: PolicyConfig = Field(default_factory=PolicyConfig)

    @model_validator(mode="after")
    def _check(self) -> AlgorithmConfig:
        if self.init_iterations > self.iterations:
            raise ValueError("init_iterations cannot exceed iterations")
        if self.stale_sampling and self.pi2_rounds > 1:
            raise ValueError("stale_sampling needs pi2_rounds 1: a later round needs the fit")
        if self.pi2_rounds > 1 and self.method == "reps":
            raise ValueError("pi2_rounds > 1 needs a PI² local step: method reps has none")
        if self.local_step == "lqr":
            if self.method != "pigps":
                raise ValueError(f"local_step lqr needs method pigps, not {self.method}")
            if self.pi2_rounds > 1:
                raise ValueError("local_step lqr takes one step an iteration: pi2_rounds 1")
        if self.unbiased_covariance and self.covariance_about == "old_mean":
            raise ValueError(
                "unbiased_covariance corrects the covariance about the new mean; about the "
                "old mean it is unbiased already: choose one"
            )
        return self
