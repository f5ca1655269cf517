"""Gymnasium MuJoCo environments as pigps tasks: `gym:<id>` (`pigps train gym:Reacher-v5`).

Any registered environment with a 1-D Box observation, a Box action space, a fixed
horizon (its `max_episode_steps` or the option `horizon`) and a MuJoCo state
(`env.unwrapped.data`) becomes a task:

- an instance is what `reset(seed=...)` randomises (Reacher's target, Pusher's object
  and goal): the instance parameter is that seed, so every sample of a job starts from
  the same state and any worker recreates it;
- the state x and the observation o are the environment's observation; cost = -reward;
  actions are clipped to the action space, and the batch records the clipped ones;
- the local controllers start from zero with the algorithm's initial variance; the
  preset samples them on fixed instances and steps them by LQR (`PRESET`);
- the environments of `COSTS` declare their cost, so the LQR step may use it
  (`algorithm.lqr.cost_model = "task"`) instead of a model fitted to the samples;
- success is the environment's own test where it defines one (Reacher: the fingertip
  within 2 cm of the target at the end; `SUCCESS`), else none is counted.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydantic import Field

from pigps.actors import replay_actor
from pigps.cost_model import CostModel, Distance
from pigps.interfaces import Actor
from pigps.lingauss import LinearGaussianController
from pigps.samples import SampleBatch
from pigps.tasks.plugin import TaskDefinition, TaskFamily, TaskOptionsModel, TaskPlugin
from pigps.tasks.spec import InstanceSpace, TaskSpec

SEED_SPACE = InstanceSpace(("reset_seed",), low=[0.0], high=[2.0**31 - 1], ordered=False)


def reset_seed(params: np.ndarray) -> int:
    """The `reset(seed=...)` an instance parameter [1] stands for."""
    params = np.asarray(params, dtype=np.float64).reshape(-1)
    if params.shape != (1,) or not SEED_SPACE.contains(params):
        raise ValueError(f"a gym instance is one reset seed in [0, 2^31), got {params}")
    return int(params[0])


def _reacher_success(env) -> bool:
    gap = env.get_body_com("fingertip") - env.get_body_com("target")
    return bool(np.linalg.norm(gap[:2]) < 0.02)


# Environment family (the id before "-v") -> (its success test on the unwrapped env after
# the last step, what it says).
SUCCESS: dict[str, tuple[Callable, str]] = {
    "Reacher": (_reacher_success, "the fingertip within 2 cm of the target at the end"),
}


def _success_of(env_id: str) -> tuple[Callable | None, str]:
    return SUCCESS.get(env_id.split("-v")[0], (None, ""))


def _reacher_cost(env) -> CostModel:
    # obs[8:10]: fingertip - target (their heights are equal).
    dist = Distance(float(env._reward_dist_weight), (8, 9))
    return CostModel((dist,), float(env._reward_control_weight))


def _pusher_cost(env) -> CostModel:
    # obs[14:17]: the arm's tip, obs[17:20]: the object, obs[20:23]: the goal.
    tip, obj, goal = (14, 15, 16), (17, 18, 19), (20, 21, 22)
    near = Distance(float(env._reward_near_weight), obj, tip)
    dist = Distance(float(env._reward_dist_weight), obj, goal)
    return CostModel((near, dist), float(env._reward_control_weight))


# Environment id -> minus its reward as a `CostModel` of the state a step leads to, with
# the unwrapped env's own weights (`algorithm.lqr.cost_model = "task"`). Exact ids: another
# version may observe other things.
COSTS: dict[str, Callable[..., CostModel]] = {
    "Reacher-v5": _reacher_cost,
    "Pusher-v5": _pusher_cost,
}


def declared_cost(env_id: str, env) -> CostModel | None:
    """The cost `COSTS` declares for `env_id`, of the unwrapped `env`; None if none is."""
    make = COSTS.get(env_id)
    return None if make is None else make(env)


class GymOptions(TaskOptionsModel):
    fixed_instances: int = Field(
        4, ge=1, description="Instances (reset seeds 0..n-1) of local sampling, if used."
    )
    horizon: int | None = Field(
        None, ge=1, description="Steps per rollout (default: the env's max_episode_steps)."
    )


class GymSimulator:
    """N rollouts of one instance in lockstep, one environment per sample."""

    def __init__(self, env_id: str, horizon: int | None = None):
        import gymnasium as gym
        from gymnasium import spaces

        self.env_id = env_id
        self._make = lambda: gym.make(env_id).unwrapped
        first = self._make()
        obs, act = first.observation_space, first.action_space
        if not isinstance(obs, spaces.Box) or len(obs.shape) != 1:
            raise ValueError(f"{env_id}: pigps needs a 1-D Box observation, got {obs}")
        if not isinstance(act, spaces.Box) or len(act.shape) != 1:
            raise ValueError(f"{env_id}: pigps needs a 1-D Box action space, got {act}")
        if not hasattr(first, "data"):
            raise ValueError(f"{env_id} has no MuJoCo state (env.unwrapped.data)")
        T = horizon or gym.spec(env_id).max_episode_steps
        if not T:
            raise ValueError(f"{env_id} has no max_episode_steps: set task_options.horizon")
        self.low = act.low.astype(np.float64)
        self.high = act.high.astype(np.float64)
        self._success = _success_of(env_id)[0]
        self._envs = [first]
        self.spec = TaskSpec(
            name=f"gym:{env_id}",
            T=T,
            dX=obs.shape[0],
            dU=act.shape[0],
            dO=obs.shape[0],
            instances=SEED_SPACE,
            cost=declared_cost(env_id, first),
        )

    def _envs_for(self, n: int) -> list:
        while len(self._envs) < n:
            self._envs.append(self._make())
        return self._envs[:n]

    def rollout(self, params: np.ndarray, actor: Actor, noise: np.ndarray) -> SampleBatch:
        """params: [1] the reset seed; noise: [N, T, dU] -> N samples of T steps."""
        seed, spec = reset_seed(params), self.spec
        n = noise.shape[0]
        envs = self._envs_for(n)
        x = np.stack([env.reset(seed=seed)[0] for env in envs]).astype(np.float64)
        X = np.empty((n, spec.T, spec.dX))
        U = np.empty((n, spec.T, spec.dU))
        costs = np.zeros((n, spec.T))
        ended = np.zeros(n, dtype=bool)  # terminated: the sample stays where it ended
        for t in range(spec.T):
            u = np.clip(actor(t, x, x, noise[:, t]), self.low, self.high)
            X[:, t], U[:, t] = x, u
            x = x.copy()
            for i, env in enumerate(envs):
                if ended[i]:
                    continue
                obs, reward, terminated, _, _ = env.step(u[i])
                x[i], costs[i, t], ended[i] = obs, -float(reward), terminated
        if self._success is None:
            success = np.zeros(n, dtype=bool)
        else:
            success = np.array([self._success(env) for env in envs]) & ~ended
        return SampleBatch(X=X, U=U, O=X.copy(), costs=costs, success=success)

    def implausible(
        self,
        params: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        costs: np.ndarray,
        success,
        O: np.ndarray | None = None,
    ) -> list[str]:
        """What of a batch claimed for seed `params` the environment does not give: the
        actions are replayed and the states, costs and successes compared."""
        try:
            reset_seed(params)
        except ValueError as exc:
            return [str(exc)]
        if not np.isfinite(U).all() or (self.low > U).any() or (self.high < U).any():
            return ["actions outside the action space"]
        replayed = self.rollout(params, replay_actor(U), np.zeros_like(U))
        why = []
        for name, claimed, true in (
            ("states", X, replayed.X),
            ("observations", X if O is None else O, replayed.O),
            ("costs", costs, replayed.costs),
        ):
            if not np.allclose(claimed, true, rtol=1e-6, atol=1e-9):
                why.append(f"{name} are not what the actions give")
        if not np.array_equal(np.asarray(success, dtype=bool), replayed.success):
            why.append("successes are not what the actions give")
        return why


# The earlier GPS setting: local controllers on fixed instances (reset seeds 0..19), each
# taking a model-based LQR step an iteration (`algorithm.local_step`); 10 iterations of 20
# instances x 10 samples: Reacher's 100k steps. Chosen on the validation instances of
# Reacher and Pusher (docs/gymnasium.md): it beat global sampling from zero-started
# controllers (one PI² step an instance) by 2.8 and 4.1 points of return, and PI² local
# steps by 0.6 and 6.5. epsilon and covariance_damping act only on PI² steps
# (`--set algorithm.local_step=pi2`); the LQR step's bound is `lqr.epsilon`, 0.25 since
# it beat 0.5 on both environments' validation instances (docs/variants_reacher_lqr.md,
# docs/variants_pusher_lqr.md). The initial variance, 0.3 since it beat 0.03 on both
# (docs/variants_reacher_variance.md, docs/variants_pusher_variance.md): an LQR step only
# shrinks the noise, and its KL bound is measured in units of it.
PRESET = {
    "task_options": {"fixed_instances": 20},
    "algorithm": {
        "n_samples": 10,
        "init_iterations": 0,
        "iterations": 10,
        "after_init": "local",
        "local_step": "lqr",
        "lqr": {"cost_window": 3, "epsilon": 0.25},
        "instances_per_iteration": 10,
        "epsilon": 1.0,
        "initial_variance": 0.3,
        "noise_smoothing": 0.0,
        "covariance_damping": 2.0,
        "replay_iterations": 4,
        "policy": {"hidden": [64, 64], "steps": 500, "lr_init": 3e-3, "lr_global": 3e-3},
    },
}


def gym_task(env_id: str) -> TaskPlugin:
    """Gymnasium environment `env_id` as a pigps task; ValueError if it is not registered
    or not of the kind this adapter takes."""
    import gymnasium as gym

    try:
        gym.spec(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"gym:{env_id}: {exc}") from None
    probe = GymSimulator(env_id)  # checks the spaces and the MuJoCo state

    def define(options: GymOptions, initial_variance: float) -> TaskDefinition:
        spec = GymSimulator(env_id, options.horizon).spec
        fixed = np.arange(options.fixed_instances, dtype=np.float64)[:, None]
        controllers = [
            LinearGaussianController.constant(spec.T, spec.dX, spec.dU, initial_variance)
            for _ in fixed
        ]
        return TaskDefinition(spec, fixed, controllers)

    success = _success_of(env_id)[1]
    return TaskPlugin(
        name=f"gym:{env_id}",
        summary=f"Gymnasium's {env_id}, instances by reset seed (T {probe.spec.T}).",
        options=GymOptions,
        define=define,
        simulator=lambda options: GymSimulator(env_id, options.horizon),
        preset={"task": f"gym:{env_id}", **PRESET},
        success=success,
    )


GYM = TaskFamily(
    prefix="gym",
    summary="Any Gymnasium MuJoCo environment with a fixed horizon: gym:<env id>.",
    make=gym_task,
)
