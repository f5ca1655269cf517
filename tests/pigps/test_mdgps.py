"""The MDGPS state machine, driven in process on the point mass."""

from dataclasses import replace

import numpy as np
import pytest

from pigps.actors import policy_actor, residual_actor
from pigps.config import AlgorithmConfig, PolicyConfig
from pigps.driver import execute, train_in_process
from pigps.lingauss import LinearGaussianController
from pigps.mdgps import MDGPS
from pigps.pi2 import pi2_step
from pigps.samples import SampleBatch
from pigps.tasks.pointmass import PointMass, PointMassConfig
from tests.pigps.test_policy import squares

SIM = PointMass()
GOAL = SIM.spec.instances.center


def _algo(**overrides) -> MDGPS:
    base = dict(
        n_samples=10,
        init_iterations=1,
        iterations=3,
        instances_per_iteration=3,
        policy=PolicyConfig(steps=20),
    )
    cfg = AlgorithmConfig(**{**base, **overrides})
    fixed = np.stack([GOAL, GOAL + 0.1])
    return MDGPS(cfg, SIM.spec, fixed, [SIM.initial_controller(1.0)] * 2)


@pytest.mark.parametrize("seed", [0, 1])
def test_pointmass_pigps_reaches_the_goal(seed):
    cfg = AlgorithmConfig(
        method="pigps",
        n_samples=30,
        init_iterations=0,
        iterations=20,
        after_init="global_fixed",
        epsilon=2.0,  # the KL bound of the reference point-mass example
        seed=seed,
        policy=PolicyConfig(steps=200, lr_global=3e-3),
    )
    algo = MDGPS(cfg, SIM.spec, GOAL[None], [SIM.initial_controller(1.0)])
    reports = train_in_process(algo, SIM)
    assert reports[-1].mean_cost < 0.2 * reports[0].mean_cost
    batch = SIM.rollout(GOAL, policy_actor(algo.policy, 0.0), np.zeros((1, SIM.spec.T, 2)))
    assert SIM.final_distance(batch, GOAL)[0] < 0.1


def test_phases_modes_and_new_instances_each_global_iteration():
    algo = _algo()
    plan0 = algo.plan()
    assert algo.phase() == "init" and {r.mode for r in plan0} == {"local"}
    np.testing.assert_array_equal(np.stack([r.params for r in plan0]), algo.fixed_instances)
    assert algo.plan() is plan0  # stable until the iteration ends
    train_in_process_one(algo)
    plan1 = algo.plan()
    assert algo.phase() == "global" and {r.mode for r in plan1} == {"global"}
    assert len(plan1) == 3 and plan1[0].policy_version == 1
    train_in_process_one(algo)
    plan2 = algo.plan()
    p1 = np.stack([r.params for r in plan1])
    p2 = np.stack([r.params for r in plan2])
    assert not np.allclose(p1, p2)
    assert all(SIM.spec.instances.contains(p) for p in p2)


def train_in_process_one(algo: MDGPS) -> None:
    for r in algo.plan():
        algo.submit(r.instance, execute(SIM, r, algo.policy))
    algo.finish_iteration()


def test_submit_rejects_duplicates_unknown_instances_and_bad_batches():
    algo = _algo()
    r = algo.plan()[0]
    batch = execute(SIM, r, algo.policy)
    algo.submit(0, batch)
    with pytest.raises(ValueError, match="already submitted"):
        algo.submit(0, batch)
    with pytest.raises(ValueError, match="no instance"):
        algo.submit(7, batch)
    short = type(batch)(batch.X[:5], batch.U[:5], batch.O[:5], batch.costs[:5], batch.success[:5])
    with pytest.raises(ValueError, match="shape"):
        algo.submit(1, short)
    assert algo.pending == [1]
    with pytest.raises(RuntimeError, match="waits"):
        algo.finish_iteration()


def test_local_step_respects_the_kl_bound_against_the_previous_controller():
    algo = _algo(epsilon=0.5)
    r = algo.plan()[0]
    update = algo.submit(0, execute(SIM, r, algo.policy))
    assert (update.kl <= 0.5 + 1e-6).all()
    assert not np.allclose(algo.local[0].k, r.controller.k)


def test_local_epsilon_bounds_the_local_steps_and_epsilon_the_global_ones():
    algo = _algo(epsilon=1.5, local_epsilon=0.1)
    local = [algo.submit(r.instance, execute(SIM, r, algo.policy)) for r in algo.plan()]
    assert all((u.kl <= 0.1 + 1e-6).all() for u in local)
    algo.finish_iteration()
    requests = algo.plan()
    assert all(r.mode == "global" for r in requests)
    steps = [algo.submit(r.instance, execute(SIM, r, algo.policy)) for r in requests]
    kl = np.concatenate([u.kl for u in steps])
    assert (kl <= 1.5 + 1e-6).all() and kl.max() > 0.5


def test_checkpoint_arrays_resume_identically():
    a = _algo()
    train_in_process_one(a)
    b = _algo()
    b.load_state_arrays(a.state_arrays())
    ra = train_in_process(a, SIM)
    rb = train_in_process(b, SIM)
    assert [x.mean_cost for x in ra] == [x.mean_cost for x in rb]
    np.testing.assert_array_equal(
        a.policy.mean_actions(np.ones((1, 6))), b.policy.mean_actions(np.ones((1, 6)))
    )


def test_same_seed_same_run_and_different_seed_differs():
    costs = [[r.mean_cost for r in train_in_process(_algo(seed=s), SIM)] for s in (0, 0, 1)]
    assert costs[0] == costs[1]
    assert costs[0] != costs[2]


@pytest.mark.parametrize("method", ["pigps_w", "reps"])
def test_baselines_run_and_improve(method):
    cfg = AlgorithmConfig(
        method=method,
        n_samples=20,
        init_iterations=0,
        iterations=6,
        after_init="global_fixed",
        policy=PolicyConfig(steps=100),
    )
    algo = MDGPS(cfg, SIM.spec, GOAL[None], [SIM.initial_controller(1.0)])
    reports = train_in_process(algo, SIM)
    assert reports[-1].mean_cost < reports[0].mean_cost


def test_kl_penalty_changes_the_local_step_once_a_global_policy_exists():
    runs = []
    for nu in (0.0, 10.0):
        algo = _algo(kl_penalty=nu, init_iterations=2, iterations=2)
        train_in_process_one(algo)
        r = algo.plan()[0]
        algo.submit(0, execute(SIM, r, algo.policy))
        runs.append(algo.local[0].k)
    assert not np.allclose(runs[0], runs[1])


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ValueError):
        AlgorithmConfig(epsilonn=1.0)
    with pytest.raises(ValueError):
        AlgorithmConfig(epsilon=-1.0)
    with pytest.raises(ValueError, match="init_iterations"):
        AlgorithmConfig(init_iterations=5, iterations=3)


def test_replay_is_used_and_survives_a_checkpoint():
    plain = _algo(iterations=4)
    replayed = _algo(iterations=4, replay_iterations=2)
    train_in_process_one(replayed)
    train_in_process_one(replayed)
    resumed = _algo(iterations=4, replay_iterations=2)
    resumed.load_state_arrays(replayed.state_arrays())
    a = train_in_process(replayed, SIM)
    b = train_in_process(resumed, SIM)
    assert [r.fit_final_loss for r in a] == [r.fit_final_loss for r in b]
    c = train_in_process(plain, SIM)
    assert [r.fit_final_loss for r in c][2:] != [r.fit_final_loss for r in a]


def test_smoothing_reaches_the_requests_and_damping_keeps_the_sampling_shape():
    algo = _algo(noise_smoothing=1.5, covariance_damping=2.0, init_iterations=1)
    assert all(r.noise_smoothing == 1.5 for r in algo.plan())
    for request in algo.plan():  # local phase: shaped like the controller's covariance
        algo.submit(request.instance, execute(SIM, request, algo.policy))
    algo.finish_iteration()
    cov = algo.policy.cov
    for request in algo.plan():  # global phase: a scalar multiple of C_pi at every step
        assert request.mode == "global"
        algo.submit(request.instance, execute(SIM, request, algo.policy))
        C = algo._accepted[request.instance].covariance
        scale = C[:, 0, 0] / cov[0, 0]
        np.testing.assert_allclose(C, scale[:, None, None] * cov[None], rtol=1e-8, atol=1e-12)
        assert (scale > 0).all()


def test_time_input_trains_a_policy_of_the_horizon_and_resumes():
    a = _algo(policy=PolicyConfig(steps=20, time_input=True))
    assert a.policy.horizon == SIM.spec.T
    train_in_process_one(a)
    b = _algo(policy=PolicyConfig(steps=20, time_input=True))
    b.load_state_arrays(a.state_arrays())
    O = np.ones((2, 6))
    np.testing.assert_array_equal(
        a.policy.mean_actions(O, [0, 5]), b.policy.mean_actions(O, [0, 5])
    )
    assert not np.allclose(*a.policy.mean_actions(np.ones((2, 6)), [0, SIM.spec.T - 1]))
    train_in_process(a, SIM)  # local and global phases both act and fit with the step


def test_continuation_about_the_demonstrated_instances():
    algo = _algo(
        init_iterations=1,
        iterations=4,
        continuation_iterations=10,
        continuation_start=0.1,
        continuation_around="demonstrated",
        instances_per_iteration=20,
    )
    train_in_process_one(algo)
    space = SIM.spec.instances
    params = np.stack([r.params for r in algo.plan()])
    span = space.high - space.low
    dist = np.abs(params[:, None] - algo.fixed_instances[None]) / span
    assert (dist.max(axis=2).min(axis=1) <= 0.1 + 1e-12).all()
    centred = _algo(
        init_iterations=1,
        iterations=4,
        continuation_iterations=10,
        continuation_start=0.1,
        instances_per_iteration=20,
    )
    train_in_process_one(centred)
    around = np.stack([r.params for r in centred.plan()])
    assert (np.abs(around - space.center) <= 0.05 * span + 1e-12).all()


def test_continuation_can_end_beyond_the_range():
    space = SIM.spec.instances
    span = space.high - space.low

    def params_by_iteration(**overrides) -> list[np.ndarray]:
        algo = _algo(init_iterations=1, iterations=4, instances_per_iteration=40, **overrides)
        seen = []
        while algo.iteration < 3:
            seen.append(np.stack([r.params for r in algo.plan()]))
            train_in_process_one(algo)
        return seen

    grown = params_by_iteration(
        continuation_iterations=1, continuation_start=0.5, continuation_end=1.5
    )
    assert (np.abs(grown[1] - space.center) <= 0.25 * span + 1e-12).all()  # the start
    beyond = np.abs(grown[2] - space.center) / span  # the end: 1.5x the range
    assert (beyond <= 0.75 + 1e-12).all() and (beyond > 0.5).any()
    at_once = params_by_iteration(continuation_end=1.5)  # no continuation: the end at once
    assert (np.abs(at_once[1] - space.center) / span > 0.5).any()
    plain = params_by_iteration()
    assert all(space.contains(p) for p in plain[1:])
    with pytest.raises(ValueError, match=r"continuation_end=1\.2.*only name instances"):
        MDGPS(
            AlgorithmConfig(continuation_end=1.2),
            replace(SIM.spec, instances=replace(space, ordered=False)),
            GOAL[None],
            [SIM.initial_controller(1.0)],
        )


def test_an_interrupted_fit_restores_the_policy_and_the_iteration_finishes_identically():
    from pigps.policy import FitInterrupted

    a, b = _algo(policy=PolicyConfig(steps=120)), _algo(policy=PolicyConfig(steps=120))
    for algo in (a, b):
        for request in algo.plan():
            algo.submit(request.instance, execute(SIM, request, algo.policy))
    before = b.policy.to_arrays()
    asked = []

    def stop_on_the_third_check() -> bool:
        asked.append(1)
        return len(asked) == 3

    with pytest.raises(FitInterrupted, match="after 100 of 120 steps"):
        b.finish_iteration(should_stop=stop_on_the_third_check)
    for name, value in b.policy.to_arrays().items():
        np.testing.assert_array_equal(value, before[name])
    assert b.iteration == 0 and b.complete
    ra, rb = a.finish_iteration(), b.finish_iteration()
    assert ra == rb
    np.testing.assert_array_equal(
        a.policy.mean_actions(np.ones((1, 6))), b.policy.mean_actions(np.ones((1, 6)))
    )


def test_a_global_iterations_pi2_steps_are_checkpointed_with_their_poses():
    algo = _algo()
    train_in_process_one(algo)  # initialisation: local steps, nothing to keep
    assert algo.last_steps is None and "steps/params" not in algo.state_arrays()
    plan = algo.plan()
    train_in_process_one(algo)
    arrays = algo.state_arrays()
    np.testing.assert_array_equal(arrays["steps/params"], np.stack([r.params for r in plan]))
    assert arrays["steps/feedforward"].shape == (3, SIM.spec.T, SIM.spec.dU)
    again = _algo()
    again.load_state_arrays(arrays)
    np.testing.assert_array_equal(
        again.state_arrays()["steps/feedforward"], arrays["steps/feedforward"]
    )


def _submit_round(algo: MDGPS) -> list:
    plan = algo.plan()
    for r in plan:
        algo.submit(r.instance, execute(SIM, r, algo.policy))
    return plan


def test_covariance_about_the_old_mean_takes_each_steps_sampling_mean():
    # Local steps are about the controller's k, global ones about the policy's mean (0 in
    # kbar = u - mean), later rounds about the residual's k: as pi2_step computes it.
    algo = _algo(covariance_about="old_mean", covariance_damping=2.0, pi2_rounds=2)
    for request in algo.plan():
        batch = execute(SIM, request, algo.policy)
        kbar = request.controller.feedforward_samples(batch.X, batch.U)
        expected = pi2_step(
            kbar, batch.costs, 1.0, 1e-6, request.controller.C, 2.0, k_old=request.controller.k
        )
        algo.submit(request.instance, batch)
        np.testing.assert_allclose(algo.local[request.instance].C, expected.C, rtol=1e-10)
        plain = pi2_step(kbar, batch.costs, 1.0, 1e-6, request.controller.C, 2.0)
        assert not np.allclose(plain.C, expected.C)
    algo.finish_iteration()
    for rnd in range(2):
        for request in algo.plan():
            batch = execute(SIM, request, algo.policy)
            kbar = batch.U - algo.policy.batch_mean_actions(batch.O)
            C_old = request.controller.C if rnd else algo._sampling_cov(request, SIM.spec.T)
            k_old = request.controller.k if rnd else np.zeros(kbar.shape[1:])
            expected = pi2_step(kbar, batch.costs, 1.0, 1e-6, C_old, 2.0, k_old=k_old)
            algo.submit(request.instance, batch)
            np.testing.assert_allclose(
                algo._accepted[request.instance].covariance, expected.C, rtol=1e-10
            )
        if rnd == 0:
            algo.next_round()
    with pytest.raises(ValueError, match="unbiased"):
        AlgorithmConfig(covariance_about="old_mean", unbiased_covariance=True)


def test_pi2_rounds_sample_around_the_last_step_before_one_fit():
    algo = _algo(pi2_rounds=2, iterations=2)
    _submit_round(algo)  # initialisation: its local controllers keep their step anyway
    assert algo.rounds == 1 and algo.complete
    with pytest.raises(RuntimeError, match="the last"):
        algo.next_round()
    algo.finish_iteration()

    assert algo.rounds == 2
    g0 = _submit_round(algo)
    assert all(r.mode == "global" and r.controller is None for r in g0)
    first = {i: algo._accepted[i] for i in algo._accepted}
    assert algo.round_complete and not algo.complete
    with pytest.raises(RuntimeError, match="next PI² round"):
        algo.finish_iteration()
    algo.next_round()
    g1 = algo.plan()
    for r0, r1 in zip(g0, g1, strict=True):
        assert (r1.mode, r1.round, r1.policy_version) == ("global", 1, r0.policy_version)
        np.testing.assert_array_equal(r1.params, r0.params)
        assert r1.seed != r0.seed
        residual = r1.controller
        assert not residual.K.any()  # the global policy's own feedback, plus an offset
        np.testing.assert_array_equal(residual.k, first[r0.instance].feedforward)
        np.testing.assert_allclose(residual.C, first[r0.instance].covariance, rtol=1e-12)
    _submit_round(algo)
    report = algo.finish_iteration()
    assert report.samples == 2 * 3 * 10
    # The exploration noise follows the first round's steps, as with one round.
    expected = np.mean([a.covariance.mean(axis=0) for a in first.values()], axis=0)
    np.testing.assert_allclose(algo.policy.cov, expected)
    assert algo.done and algo.round == 0


def test_a_residual_round_acts_as_the_policy_plus_the_steps_feedforward():
    algo = _algo(pi2_rounds=2)
    T, dU, dX = SIM.spec.T, SIM.spec.dU, SIM.spec.dX
    residual = LinearGaussianController(
        K=np.zeros((T, dU, dX)), k=np.full((T, dU), 0.3), C=np.tile(0.01 * np.eye(dU), (T, 1, 1))
    )
    act = residual_actor(algo.policy, residual)
    o = np.ones((4, SIM.spec.dO))
    x = np.zeros((4, dX))
    np.testing.assert_allclose(
        act(5, x, o, np.zeros((4, dU))), algo.policy.mean_actions(o, 5) + 0.3
    )
    noise = np.ones((4, dU))
    np.testing.assert_allclose(
        act(5, x, o, noise), algo.policy.mean_actions(o, 5) + 0.3 + noise @ residual.chol[5].T
    )


def test_a_second_pi2_round_improves_on_the_first_step():
    """The round-1 samples are drawn around the first step's result, so on the point
    mass they cost less than the global policy's own samples, pose by pose."""
    algo = _algo(
        pi2_rounds=2,
        init_iterations=0,
        iterations=1,
        epsilon=2.0,
        n_samples=20,
        instances_per_iteration=6,
    )
    _submit_round(algo)
    before = [u.mean_cost for _, u in algo.updates]
    algo.next_round()
    _submit_round(algo)
    after = [u.mean_cost for _, u in algo.updates]
    assert np.mean(after) < np.mean(before)
    assert sum(a < b for a, b in zip(after, before, strict=True)) >= 5


def test_pi2_rounds_need_a_pi2_step():
    with pytest.raises(ValueError, match="reps"):
        AlgorithmConfig(method="reps", pi2_rounds=2)
    with pytest.raises(ValueError):
        AlgorithmConfig(pi2_rounds=0)


def test_stale_sampling_plans_the_next_iteration_with_the_policy_before_the_fit():
    algo = _algo(stale_sampling=True, iterations=4)
    assert algo.plan_ahead() is None  # the iteration is not complete yet
    _submit_round(algo)
    ahead = algo.plan_ahead()
    assert ahead is not None and algo.plan_ahead() is ahead
    assert {r.policy_version for r in ahead} == {0} and {r.mode for r in ahead} == {"global"}
    # ... run while the fit of iteration 0 runs, by the policy before it:
    batches = [execute(SIM, r, algo.policy) for r in ahead]
    before = algo.policy.copy()
    algo.finish_iteration()
    assert algo.plan() is ahead and algo.policy_version == 1
    stale = algo.policy_of(0)
    O = batches[0].O
    np.testing.assert_array_equal(stale.batch_mean_actions(O), before.batch_mean_actions(O))
    assert not np.allclose(algo.policy.batch_mean_actions(O), before.batch_mean_actions(O))
    for r, b in zip(ahead, batches, strict=True):
        algo.submit(r.instance, b)
    # The targets are the stale policy's actions plus each step's feedforward change.
    k = algo._accepted[0].feedforward
    targets = algo._accepted[0].targets.reshape(b.n, SIM.spec.T, -1)
    np.testing.assert_allclose(targets, before.batch_mean_actions(batches[0].O) + k, atol=1e-6)
    algo.finish_iteration()
    with pytest.raises(ValueError, match="no policy 0"):
        algo.policy_of(0)


def test_stale_sampling_matches_the_fresh_plan_but_for_its_policy_version():
    fresh, stale = _algo(iterations=4), _algo(iterations=4, stale_sampling=True)
    for algo in (fresh, stale):
        _submit_round(algo)
    ahead = stale.plan_ahead()
    stale.finish_iteration()
    fresh.finish_iteration()
    for a, b in zip(ahead, fresh.plan(), strict=True):
        np.testing.assert_array_equal(a.params, b.params)
        assert (a.seed, a.policy_version, b.policy_version) == (b.seed, 0, 1)
    refreshed = stale.refresh(1)
    assert refreshed.policy_version == 1 and stale.plan()[1] is refreshed
    stale.submit(1, execute(SIM, refreshed, stale.policy))
    with pytest.raises(ValueError, match="not pending"):
        stale.refresh(1)


def test_stale_sampling_waits_for_a_global_iteration_and_needs_one_round():
    algo = _algo(stale_sampling=True, init_iterations=2, iterations=4)
    _submit_round(algo)
    assert algo.plan_ahead() is None  # the next iteration samples local controllers
    with pytest.raises(ValueError, match="pi2_rounds 1"):
        AlgorithmConfig(stale_sampling=True, pi2_rounds=2)


class _SeenPointMass:
    """The point mass through a drawn camera: each step's image a white square as far
    along the width as the mass is along x, o = [the policy's own layers' feature points
    of that image, the point mass's o]; the batch keeps the images (end-to-end)."""

    def __init__(self, vision):
        self.inner = PointMass(PointMassConfig(T=6))
        self.spec = replace(self.inner.spec, dO=64 + self.inner.spec.dO)
        self.vision = vision  # () -> the policy's FeatureNet, as it is now

    def rollout(self, params, actor, noise):
        from pigps.vision import features

        seen, images = [], []

        def seeing(t, x, o, eps):
            frames = squares(x[:, 0])
            o = np.concatenate([features(self.vision(), frames), o], axis=1)
            seen.append(o)
            images.append(frames)
            return actor(t, x, o, eps)

        b = self.inner.rollout(params, seeing, noise)
        O, frames = np.stack(seen, axis=1), np.stack(images, axis=1)
        return SampleBatch(b.X, b.U, O, b.costs, b.success, frames=frames)


def _seeing_algo(**overrides) -> tuple[MDGPS, _SeenPointMass]:
    from pigps.vision import FeatureNet

    policy = PolicyConfig(steps=10, vision_training="end-to-end", vision_steps=3)
    base = dict(n_samples=3, init_iterations=1, iterations=2, instances_per_iteration=2)
    cfg = AlgorithmConfig(**{**base, "policy": policy, **overrides})
    holder: list[MDGPS] = []
    sim = _SeenPointMass(lambda: holder[0].policy.vision)
    goal = sim.spec.instances.center
    controller = sim.inner.initial_controller(1.0)
    algo = MDGPS(cfg, sim.spec, np.stack([goal, goal + 0.1]), [controller] * 2)
    algo.policy.attach_vision(FeatureNet(seed=1), first_image=False)
    holder.append(algo)
    return algo, sim


def test_end_to_end_fits_train_the_layers_on_the_images_and_resume_from_a_checkpoint():
    algo, sim = _seeing_algo(replay_iterations=1)
    start = algo.policy.vision.digest()
    reports = train_in_process(algo, sim)
    assert algo.done and algo.policy.vision.digest() != start
    assert len(reports) == 2 and all(r.vision_fit_steps == 3 for r in reports)

    algo, sim = _seeing_algo(replay_iterations=1)
    for r in algo.plan():
        algo.submit(r.instance, execute(sim, r, algo.policy))
    algo.finish_iteration()
    state = algo.state_arrays()
    assert state["replay/0/0/frames"].shape == (3 * 6, 64, 64, 3)
    resumed, resumed_sim = _seeing_algo(replay_iterations=1)
    resumed.load_state_arrays(state)
    assert resumed.policy.vision.digest() == algo.policy.vision.digest()
    a, b = train_in_process(algo, sim), train_in_process(resumed, resumed_sim)
    assert [r.vision_fit_loss for r in a] == [r.vision_fit_loss for r in b]
    assert resumed.policy.vision.digest() == algo.policy.vision.digest()


def test_an_end_to_end_fit_needs_every_rows_image():
    algo, sim = _seeing_algo()
    for r in algo.plan():
        b = execute(sim, r, algo.policy)
        algo.submit(r.instance, replace(b, frames=None))
    with pytest.raises(ValueError, match="image of every row"):
        algo.finish_iteration()


def _lqr_algo(**overrides) -> MDGPS:
    return _algo(local_step="lqr", after_init="local", **overrides)


def test_lqr_local_step_changes_the_gains_within_its_bound_and_learns():
    algo = _lqr_algo(iterations=4, lqr={"epsilon": 0.5})
    start = [c.K.copy() for c in algo.local]
    reports = train_in_process(algo, SIM)
    assert all(not np.allclose(c.K, K0) for c, K0 in zip(algo.local, start, strict=True))
    assert all(r.mean_kl <= 0.5 + 1e-6 for r in reports)
    assert reports[-1].mean_cost < 0.5 * reports[0].mean_cost


def test_an_adapted_lqr_bound_moves_per_instance_and_each_step_keeps_it():
    algo = _lqr_algo(iterations=4, lqr={"epsilon": 0.5, "adapt_bound": True})
    reports = train_in_process(algo, SIM)
    multipliers = [b.multiplier for b in algo._lqr_bound]
    assert all(m != 1.0 and 0.1 <= m <= 10.0 for m in multipliers)
    assert all(r.mean_kl <= 0.5 * 10.0 + 1e-6 for r in reports)
    assert reports[-1].mean_cost < 0.5 * reports[0].mean_cost
    fixed = train_in_process(_lqr_algo(iterations=4, lqr={"epsilon": 0.5}), SIM)
    assert [r.mean_kl for r in fixed[1:]] != [r.mean_kl for r in reports[1:]]


@pytest.mark.parametrize("adapt", [False, True])
def test_lqr_retract_restores_the_controller_and_the_dynamics_history(adapt):
    algo = _lqr_algo(lqr={"adapt_bound": adapt})
    train_in_process_one(algo)  # a second step: the adapted bound has something to compare
    r = algo.plan()[0]
    batch = execute(SIM, r, algo.policy)
    before, bound_before = algo.local[0], algo._lqr_bound[0]
    first = algo.submit(0, batch)
    after = algo.local[0]
    assert (algo._lqr_bound[0] is not bound_before) == adapt
    # The fit's targets: the new controller's actions at the samples' states.
    targets = after.mean_actions(batch.X).reshape(-1, SIM.spec.dU)
    np.testing.assert_array_equal(algo._accepted[0].targets, targets)
    algo.retract(0)
    assert algo.local[0] is before and len(algo._lqr_history[0]) == 1
    assert algo._lqr_bound[0] is bound_before
    again = algo.submit(0, batch)  # the same batch again makes the same step
    np.testing.assert_array_equal(algo.local[0].K, after.K)
    assert again.kl[0] == first.kl[0]


@pytest.mark.parametrize("adapt", [False, True])
def test_lqr_histories_survive_a_checkpoint(adapt):
    a = _lqr_algo(iterations=4, lqr={"adapt_bound": adapt})
    train_in_process_one(a)
    train_in_process_one(a)
    arrays = a.state_arrays()
    assert any(k.startswith("lqr/1/") for k in arrays)
    assert ("lqr/bound" in arrays) == adapt
    b = _lqr_algo(iterations=4, lqr={"adapt_bound": adapt})
    b.load_state_arrays(arrays)
    assert [len(h) for h in b._lqr_history] == [2, 2]
    assert b._lqr_bound == a._lqr_bound
    ra, rb = train_in_process(a, SIM), train_in_process(b, SIM)
    assert [x.mean_cost for x in ra] == [x.mean_cost for x in rb]
    np.testing.assert_array_equal(a.local[0].K, b.local[0].K)


def _iterate(algo: MDGPS):
    for r in algo.plan():
        algo.submit(r.instance, execute(SIM, r, algo.policy))
    return algo.finish_iteration()


def test_a_shared_lqr_prior_pools_every_instance_and_its_steps_learn():
    from pigps.dynamics import GaussianMixture

    shared = _lqr_algo(iterations=4, lqr={"epsilon": 0.5, "prior": "shared"})
    plain = _lqr_algo(iterations=4, lqr={"epsilon": 0.5})
    # The first iteration has no shared prior yet: each instance's own, as with instance.
    first, plain_first = _iterate(shared), _iterate(plain)
    assert first.mean_kl == plain_first.mean_kl and first.mean_cost == plain_first.mean_cost
    per_sample = SIM.spec.T - 1
    assert [len(z) for z in shared._lqr_shared] == [2 * 10 * per_sample]
    seen: list[GaussianMixture | None] = []
    prior = shared._iteration_prior

    def recorded() -> GaussianMixture | None:
        seen.append(prior())
        return seen[-1]

    shared._iteration_prior = recorded  # type: ignore[method-assign]
    reports = [first] + [_iterate(shared) for _ in range(3)]
    # One mixture an iteration, fitted to every instance's tuples, used by each step.
    assert len(seen) == 2 * 3 and all(isinstance(g, GaussianMixture) for g in seen)
    assert seen[0] is seen[1] and seen[1] is not seen[2]
    assert all(r.mean_kl <= 0.5 + 1e-6 for r in reports)
    assert reports[-1].mean_cost < 0.5 * reports[0].mean_cost
    plain_reports = [_iterate(plain) for _ in range(3)]
    assert [r.mean_kl for r in plain_reports] != [r.mean_kl for r in reports[1:]]


@pytest.mark.parametrize("after_init", ["local", "global_fixed"])
def test_lqr_steps_with_a_next_state_cost_model_learn_and_differ(after_init):
    def run(cost_state: str):
        algo = _algo(
            local_step="lqr",
            after_init=after_init,
            iterations=4,
            lqr={"epsilon": 0.5, "cost_state": cost_state},
        )
        return [_iterate(algo) for _ in range(4)]

    folded, plain = run("next"), run("current")
    assert all(r.mean_kl <= 0.5 + 1e-6 for r in folded)
    assert folded[-1].mean_cost < 0.5 * folded[0].mean_cost
    assert [r.mean_kl for r in folded] != [r.mean_kl for r in plain]


def test_an_lqr_noise_floor_keeps_the_local_controllers_exploring():
    plain = _lqr_algo(iterations=4, lqr={"epsilon": 0.5})
    floored = _lqr_algo(iterations=4, lqr={"epsilon": 0.5, "noise_floor": 0.4})
    reports = {id(a): [_iterate(a) for _ in range(3)] for a in (plain, floored)}
    assert min(np.linalg.eigvalsh(c.C).min() for c in plain.local) < 0.4
    assert min(np.linalg.eigvalsh(c.C).min() for c in floored.local) >= 0.4 - 1e-9
    # The fit's rows carry the floored noise; the floored controllers still learn.
    for r in floored.plan():
        floored.submit(r.instance, execute(SIM, r, floored.policy))
    for i, accepted in floored._accepted.items():
        np.testing.assert_array_equal(accepted.covariance, floored.local[i].C)
    costs = [r.mean_cost for r in reports[id(floored)]]
    assert costs[-1] < 0.5 * costs[0]


def _lqr_global_algo(**overrides) -> MDGPS:
    return _algo(local_step="lqr", after_init="global", iterations=4, **overrides)


def test_lqr_steps_on_global_samples_start_from_the_linearised_policy_and_learn():
    # The same two instances every iteration (global_fixed), so that costs compare.
    algo = _algo(
        local_step="lqr",
        after_init="global_fixed",
        iterations=5,
        lqr={"epsilon": 0.5},
        policy=PolicyConfig(steps=200),
    )
    reports = train_in_process(algo, SIM)
    assert [r.phase for r in reports] == ["init"] + ["global_fixed"] * 4
    assert all(r.mean_kl <= 0.5 + 1e-6 for r in reports)
    assert reports[-1].mean_cost < 0.1 * reports[0].mean_cost
    # The prior of instances without a history: the last prior_batches iterations'
    # tuples, each of every instance.
    per_sample = SIM.spec.T - 1
    assert [len(z) for z in algo._lqr_shared] == [2 * 10 * per_sample] * 3


def test_a_global_lqr_steps_targets_are_its_controllers_actions_within_the_bound():
    from pigps.lqr import linearise_policy

    algo = _lqr_global_algo()
    train_in_process_one(algo)
    r = algo.plan()[0]
    assert r.mode == "global"
    batch = execute(SIM, r, algo.policy)
    update = algo.submit(0, batch)
    accepted = algo._accepted[0]
    assert update.kl[0] <= algo.config.lqr.epsilon + 1e-6 and update.kl[0] > 1e-3
    # The step moved the controls away from the policy's own mean actions...
    own = algo.policy.batch_mean_actions(batch.O).reshape(accepted.targets.shape)
    assert not np.allclose(accepted.targets, own)
    # ... and its noise is tighter than the policy's (LQR only shrinks it).
    sampled = linearise_policy(
        batch.X, own.reshape(batch.U.shape), np.array(algo._sampling_cov(r, SIM.spec.T))
    )
    assert np.all(np.linalg.eigvalsh(sampled.C - accepted.covariance) > -1e-9)
    algo.retract(0)
    again = algo.submit(0, batch)  # no instance state: the same batch, the same step
    np.testing.assert_array_equal(algo._accepted[0].targets, accepted.targets)
    assert again.kl[0] == update.kl[0]


def test_the_shared_dynamics_history_survives_a_checkpoint_and_local_runs_keep_none():
    a = _lqr_global_algo()
    train_in_process_one(a)
    train_in_process_one(a)
    arrays = a.state_arrays()
    assert "lqr/shared/1" in arrays and "lqr/shared/2" not in arrays
    b = _lqr_global_algo()
    b.load_state_arrays(arrays)
    ra, rb = train_in_process(a, SIM), train_in_process(b, SIM)
    assert [x.mean_cost for x in ra] == [x.mean_cost for x in rb]
    for name, w in a.policy.to_arrays().items():
        np.testing.assert_array_equal(w, b.policy.to_arrays()[name])
    local = _lqr_algo(iterations=2)
    train_in_process(local, SIM)
    assert local._lqr_shared == []


@pytest.mark.parametrize(
    "overrides, why",
    [
        (dict(after_init="local", method="reps"), "method pigps"),
        (dict(after_init="global", pi2_rounds=2), "pi2_rounds 1"),
    ],
)
def test_lqr_needs_pigps_and_one_round(overrides, why):
    with pytest.raises(ValueError, match=why):
        AlgorithmConfig(local_step="lqr", **overrides)


def test_a_policy_noise_floor_keeps_the_global_policys_covariance_above_it():
    plain, floored = _lqr_global_algo(), _lqr_global_algo(policy_noise_floor=2.0)
    for algo in (plain, floored):
        train_in_process_one(algo)
        train_in_process_one(algo)
    assert np.linalg.eigvalsh(plain.policy.cov).min() < 2.0
    assert np.linalg.eigvalsh(floored.policy.cov).min() >= 2.0 - 1e-9


def test_failed_samples_weigh_less_in_the_fit_with_failed_weight():
    from dataclasses import replace as with_

    def accepted_weights(failed_weight: float) -> tuple[np.ndarray, np.ndarray, MDGPS]:
        algo = _algo(policy=PolicyConfig(steps=20, failed_weight=failed_weight))
        request = algo.plan()[0]
        batch = execute(SIM, request, algo.policy)
        success = np.arange(batch.n) % 3 == 0  # a third succeed, whatever the task says
        algo.submit(0, with_(batch, success=success))
        for r in algo.plan()[1:]:
            algo.submit(r.instance, execute(SIM, r, algo.policy))
        return algo._accepted[0].weights.reshape(batch.n, -1), success, algo

    weights, success, quarter = accepted_weights(0.25)
    assert (weights[success] == 1).all() and (weights[~success] == 0.25).all()
    plain, _, equal = accepted_weights(1.0)
    assert (plain == 1).all()
    quarter.finish_iteration()
    equal.finish_iteration()
    O = np.ones((2, SIM.spec.dO))
    assert not np.allclose(quarter.policy.mean_actions(O), equal.policy.mean_actions(O))


def test_feature_dropout_hides_nothing_where_the_observation_has_no_feature_points():
    from pigps.tasks.arm import FEATURE_POINTS_DIM, arm_spec

    plain, dropped = _algo(), _algo(policy=PolicyConfig(steps=20, feature_dropout=0.3))
    for algo in (plain, dropped):
        train_in_process_one(algo)
    O = np.random.default_rng(0).normal(size=(5, SIM.spec.dO))
    np.testing.assert_array_equal(plain.policy.mean_actions(O), dropped.policy.mean_actions(O))
    assert arm_spec("bottle", observation="vision", first_image=False).image_columns == (
        FEATURE_POINTS_DIM
    )
    assert arm_spec("bottle", observation="vision", camera_input="pose").image_columns == 0
    assert arm_spec("door").image_columns == 0


def test_each_fit_row_gets_the_precision_of_its_time_step():
    from pigps.mdgps import _replayed, _row_precisions

    rng = np.random.default_rng(0)
    T, dU = 4, 2
    data = []
    for n in (3, 1):
        A = rng.normal(size=(T, dU, dU))
        cov = A @ A.transpose(0, 2, 1) + np.eye(dU)
        data.append(
            _replayed(rng.normal(size=(n * T, 5)), np.zeros((n * T, dU)), np.ones(n * T), cov)
        )
    rows = _row_precisions(data, T)
    assert rows.shape == (4 * T, dU, dU)
    start = 0
    for a in data:  # sample-major rows: sample i's step t is row i T + t
        n = len(a.O) // T
        expected = np.tile(np.linalg.inv(a.covariance), (n, 1, 1))
        np.testing.assert_array_equal(rows[start : start + n * T], expected)
        start += n * T
