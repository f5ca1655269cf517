import subprocess
import sys

import numpy as np
import pytest
import torch

from pigps.policy import Adam, GlobalPolicy, build_mlp


def test_fit_reduces_the_precision_weighted_loss():
    rng = np.random.default_rng(0)
    O = rng.normal(size=(500, 3))
    targets = np.stack([np.sin(O[:, 0]), O[:, 1] * O[:, 2]], axis=1)
    precision = np.broadcast_to(np.eye(2), (500, 2, 2))
    policy = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0)
    report = policy.fit(
        O, targets, precision, np.ones(500), lr=5e-3, steps=500, batch_size=64, seed=0
    )
    assert report.final_loss < 0.2 * report.initial_loss
    err = np.mean((policy.mean_actions(O) - targets) ** 2)
    assert err < 0.1


def _closed_on_all_rows(policy: GlobalPolicy, before: GlobalPolicy, O, targets) -> float:
    """The share of the unit-precision objective on every row that a fit removed."""
    err = lambda p: np.mean(np.sum((targets - p.mean_actions(O)) ** 2, axis=1))  # noqa: E731
    return 1.0 - err(policy) / err(before)


@pytest.mark.parametrize("rows", [3000, 40_000])
def test_the_closed_diagnostic_is_the_fits_share_of_its_objective(rows: int):
    """On every row of a fit up to 8,192 rows; on evenly spaced ones of a larger fit,
    which estimate the share on all of them."""
    rng = np.random.default_rng(0)
    O = rng.normal(size=(rows, 3))
    targets = np.stack([np.sin(O[:, 0]), O[:, 1] * O[:, 2]], axis=1)
    policy = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0)
    policy.obs_mean, policy.obs_scale = O.mean(axis=0), 1.0 / O.std(axis=0)
    policy.normaliser_fitted = True
    start = policy.copy()
    report = policy.fit(
        O, targets, np.broadcast_to(np.eye(2), (rows, 2, 2)), np.ones(rows),
        lr=5e-3, steps=100, batch_size=64, seed=0,
    )  # fmt: skip
    exact = _closed_on_all_rows(policy, start, O, targets)
    assert 0.3 < exact < 1.0
    if rows <= 8192:
        assert report.closed == pytest.approx(exact, abs=1e-5)
    else:
        assert report.closed != pytest.approx(exact, abs=1e-7)  # a subset's estimate...
        assert report.closed == pytest.approx(exact, abs=0.02)  # ... of the same share


def test_zero_weight_samples_are_ignored():
    O = np.linspace(-1, 1, 200)[:, None]
    targets = np.where(O > 0, 1.0, -5.0)
    weights = (O[:, 0] > 0).astype(float)
    policy = GlobalPolicy(1, 1, (16,), 1.0, seed=1)
    policy.fit(O, targets, np.ones((200, 1, 1)), weights, lr=1e-2, steps=300, batch_size=50, seed=0)
    assert abs(policy.mean_actions(np.array([[0.5]]))[0, 0] - 1.0) < 0.2


def test_arrays_round_trip_gives_identical_actions():
    rng = np.random.default_rng(3)
    policy = GlobalPolicy(4, 2, (8, 8), 0.3, seed=5)
    O = rng.normal(size=(50, 4))
    policy.fit(
        O,
        rng.normal(size=(50, 2)),
        np.broadcast_to(np.eye(2), (50, 2, 2)),
        np.ones(50),
        lr=1e-2,
        steps=20,
        batch_size=10,
        seed=1,
    )
    other = GlobalPolicy(4, 2, (8, 8), 1.0, seed=99)
    other.load_arrays(policy.to_arrays())
    np.testing.assert_array_equal(other.mean_actions(O), policy.mean_actions(O))
    np.testing.assert_array_equal(other.cov, policy.cov)


def test_load_arrays_refuses_mismatches():
    policy = GlobalPolicy(4, 2, (8,), 1.0, seed=0)
    arrays = policy.to_arrays()
    with pytest.raises(ValueError, match="missing"):
        policy.load_arrays({k: v for k, v in arrays.items() if k != "cov"})
    bad = dict(arrays, obs_mean=np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        policy.load_arrays(bad)
    bad = dict(arrays, obs_mean=np.full(4, np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        policy.load_arrays(bad)


def test_same_seed_same_network():
    a = GlobalPolicy(3, 2, (10,), 1.0, seed=7)
    b = GlobalPolicy(3, 2, (10,), 1.0, seed=7)
    O = np.ones((2, 3))
    np.testing.assert_array_equal(a.mean_actions(O), b.mean_actions(O))


def test_a_policy_with_a_horizon_tells_steps_of_the_same_observation_apart():
    """A resting state whose target moves on with time: only the phase input fits it."""
    T = 20
    t = np.tile(np.arange(T), 10)
    O = np.zeros((len(t), 2))  # the same observation at every step
    targets = np.where(t < T // 2, 1.0, -1.0)[:, None]
    fit = dict(lr=1e-2, steps=400, batch_size=64, seed=0)
    timed = GlobalPolicy(2, 1, (16,), 1.0, seed=0, horizon=T)
    timed.fit(O, targets, np.ones((len(t), 1, 1)), np.ones(len(t)), t=t, **fit)
    blind = GlobalPolicy(2, 1, (16,), 1.0, seed=0)
    blind.fit(O, targets, np.ones((len(t), 1, 1)), np.ones(len(t)), **fit)
    early, late = timed.mean_actions(np.zeros((2, 2)), np.array([2, T - 3]))[:, 0]
    assert early > 0.8 and late < -0.8
    assert abs(blind.mean_actions(np.zeros((1, 2)))[0, 0]) < 0.2  # the average of both
    batch = timed.batch_mean_actions(np.zeros((3, T, 2)))
    np.testing.assert_allclose(batch[1], timed.mean_actions(np.zeros((T, 2)), np.arange(T)))


def test_a_policy_with_a_horizon_needs_the_step_and_keeps_it_through_arrays():
    policy = GlobalPolicy(3, 2, (8,), 1.0, seed=0, horizon=50)
    with pytest.raises(ValueError, match="pass t"):
        policy.mean_actions(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="t must be"):
        policy.fit(
            np.zeros((4, 3)),
            np.zeros((4, 2)),
            np.ones((4, 2, 2)),
            np.ones(4),
            t=np.arange(3),
            lr=1e-3,
            steps=1,
            batch_size=4,
            seed=0,
        )
    copy = policy.copy()
    O = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(copy.mean_actions(O, 7), policy.mean_actions(O, 7))
    with pytest.raises(ValueError, match="shape"):  # a checkpoint of the other kind
        GlobalPolicy(3, 2, (8,), 1.0, seed=0).load_arrays(policy.to_arrays())
    with pytest.raises(ValueError, match="at least 2"):
        GlobalPolicy(3, 2, (8,), 1.0, seed=0, horizon=1)


def _smooth_problem(rows: int = 2000) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(4)
    O = rng.normal(size=(rows, 3))
    targets = np.stack([np.sin(O[:, 0]), O[:, 1] * O[:, 2]], axis=1)
    return O, targets, np.broadcast_to(np.eye(2), (rows, 2, 2)), np.ones(rows)


def test_patience_stops_a_fit_whose_held_out_loss_stopped_falling():
    O, targets, precision, weights = _smooth_problem()
    args = dict(lr=5e-3, batch_size=64, seed=0)
    full = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0).fit(
        O, targets, precision, weights, steps=6000, **args
    )
    policy = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0)
    early = policy.fit(O, targets, precision, weights, steps=6000, patience=3, **args)
    assert full.steps == 6000
    assert 200 <= early.steps < 6000 and early.steps % 50 == 0
    assert early.closed > 0.9  # it stopped because it was done, not because it was stuck
    assert np.mean((policy.mean_actions(O) - targets) ** 2) < 0.1


def test_patience_keeps_the_network_of_the_best_held_out_loss():
    O, targets, precision, weights = _smooth_problem(400)
    # An absurd step size makes every step far worse than the untrained network.
    args = dict(lr=5.0, batch_size=64, seed=0)
    plain = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0).fit(
        O, targets, precision, weights, steps=100, **args
    )
    early = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0).fit(
        O, targets, precision, weights, steps=2000, patience=2, **args
    )
    assert plain.closed < -10  # 100 such steps: the network is ruined
    assert early.steps == 100  # two checks without progress after the one at step 0
    assert early.closed == 0.0  # ... and it is the network it started from


def test_patience_zero_is_the_plain_fit():
    O, targets, precision, weights = _smooth_problem(400)
    a, b = (GlobalPolicy(3, 2, (16,), 1.0, seed=2) for _ in range(2))
    args = dict(lr=5e-3, steps=120, batch_size=32, seed=1)
    a.fit(O, targets, precision, weights, **args)
    b.fit(O, targets, precision, weights, patience=0, **args)
    np.testing.assert_array_equal(a.mean_actions(O), b.mean_actions(O))


def squares(xs: np.ndarray, size: int = 64) -> np.ndarray:
    """One image per x in [-1, 1] (clipped): a white 12-pixel square that far along the
    width."""
    frames = np.zeros((len(xs), size, size, 3), np.uint8)
    for frame, x in zip(frames, np.clip(xs, -1, 1), strict=True):
        col = int((x + 1) / 2 * (size - 12))
        frame[26:38, col : col + 12] = 255
    return frames


def _seeing_policy(first_image: bool = True) -> GlobalPolicy:
    from pigps.vision import FeatureNet

    policy = GlobalPolicy(64 * (2 if first_image else 1) + 2, 1, (32,), 1.0, seed=0, horizon=4)
    policy.attach_vision(FeatureNet(seed=3), first_image)
    return policy


def test_attached_vision_layers_travel_in_the_arrays_and_copies():
    policy = _seeing_policy()
    arrays = policy.to_arrays()
    assert "vision.first.weight" in arrays and "vision.log_temperature" in arrays
    twin = policy.copy()
    assert twin.vision is not policy.vision and twin.vision.digest() == policy.vision.digest()
    plain = GlobalPolicy(policy.dO, 1, (32,), 1.0, seed=0, horizon=4)
    with pytest.raises(ValueError, match="unexpected"):
        plain.load_arrays(arrays)  # a frozen-vision worker refuses an end-to-end policy
    with pytest.raises(ValueError, match="missing"):
        twin.load_arrays(plain.to_arrays())
    with pytest.raises(ValueError, match="no 128 feature columns"):
        GlobalPolicy(100, 1, (8,), 1.0, seed=0).attach_vision(policy.vision, True)


def test_fit_vision_trains_the_layers_and_the_network_toward_the_targets():
    """Two episodes of four steps; the target is where the square is. After a short fit
    of the network alone, the end-to-end steps move the layers and bring the objective
    (the features recomputed by the layers as they are then) lower."""
    T = 4
    xs = np.array([-0.8, -0.3, 0.2, 0.7, 0.9, 0.4, -0.1, -0.6])
    frames = squares(xs)
    policy = _seeing_policy()
    O = policy.with_vision_columns(np.zeros((8, policy.dO)), frames, T)
    # The first image's columns are those of each episode's first row.
    np.testing.assert_array_equal(O[:4, 64:128], np.repeat(O[:1, :64], 4, axis=0))
    np.testing.assert_array_equal(O[4:, 64:128], np.repeat(O[4:5, :64], 4, axis=0))
    targets, precision, weights = xs[:, None], np.ones((8, 1, 1)), np.ones(8)
    t = np.arange(8) % T
    policy.fit(O, targets, precision, weights, t=t, lr=1e-3, steps=5, batch_size=8, seed=0)

    def objective() -> float:
        now = policy.with_vision_columns(O, frames, T)
        return float(np.mean((policy.mean_actions(now, t) - targets) ** 2))

    before, digest = objective(), policy.vision.digest()
    report = policy.fit_vision(
        frames, O, targets, precision, weights, T=T, lr=1e-3, steps=20, batch_size=4, seed=0
    )
    assert report.steps == 20 and policy.vision.digest() != digest
    assert objective() < 0.8 * before


def test_fit_vision_refuses_what_it_cannot_train_on():
    policy = _seeing_policy(first_image=False)
    frames, O = squares(np.zeros(4)), np.zeros((4, policy.dO))
    args = (np.zeros((4, 1)), np.ones((4, 1, 1)), np.ones(4))
    kw = dict(T=4, lr=1e-3, steps=1, batch_size=2, seed=0)
    with pytest.raises(ValueError, match="after fit"):
        policy.fit_vision(frames, O, *args, **kw)
    policy.fit(O, *args, t=np.arange(4), lr=1e-3, steps=1, batch_size=2, seed=0)
    with pytest.raises(ValueError, match="frames"):
        policy.fit_vision(frames[:3], O, *args, **kw)
    with pytest.raises(ValueError, match="episodes of 3"):
        policy.fit_vision(frames, O, *args, **{**kw, "T": 3})
    with pytest.raises(ValueError, match="attach_vision"):
        GlobalPolicy(66, 1, (8,), 1.0, seed=0).fit_vision(frames, O, *args, **kw)


def test_the_normalisation_floors_each_columns_deviation_at_min_obs_std():
    rng = np.random.default_rng(0)
    O = np.stack([rng.normal(size=40), 1e-4 * rng.normal(size=40)], axis=1)
    args = (np.zeros((40, 1)), np.ones((40, 1, 1)), np.ones(40))
    for floor in (1e-3, 0.05):
        policy = GlobalPolicy(2, 1, (4,), 1.0, seed=0)
        policy.fit(O, *args, lr=1e-3, steps=1, batch_size=8, seed=0, min_obs_std=floor)
        assert policy.obs_scale[1] == pytest.approx(1 / floor)
        assert policy.obs_scale[0] == pytest.approx(1 / O[:, 0].std())


def test_our_adam_is_torchs_bit_for_bit():
    torch.manual_seed(0)
    ours, theirs = build_mlp(5, 3, (16, 16)), build_mlp(5, 3, (16, 16))
    theirs.load_state_dict(ours.state_dict())
    opts = Adam(ours.parameters(), lr=3e-3), torch.optim.Adam(theirs.parameters(), lr=3e-3)
    for _ in range(200):
        x = torch.randn(32, 5)
        for net, opt in zip((ours, theirs), opts, strict=True):
            opt.zero_grad()
            (net(x) ** 2).sum().backward()
            opt.step()
    for a, b in zip(ours.parameters(), theirs.parameters(), strict=True):
        assert torch.equal(a, b)
    assert not torch.equal(ours[0].weight, build_mlp(5, 3, (16, 16))[0].weight)  # it moved


def test_a_fit_in_a_fresh_process_does_not_import_torchs_compiler_stack():
    # torch.optim's Optimizer imports torch._dynamo on first use: ~1.2 s of a core.
    code = (
        "import sys, numpy as np; from pigps.policy import GlobalPolicy; "
        "p = GlobalPolicy(3, 2, (8,), 1.0, seed=0); r = np.random.default_rng(0); "
        "p.fit(r.normal(size=(50, 3)), r.normal(size=(50, 2)), np.ones((50, 2, 2)) * np.eye(2), "
        "np.ones(50), lr=1e-3, steps=5, batch_size=10, seed=0); "
        "print('torch._dynamo' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _shortcut_fit(dropout: float) -> float:
    """Targets that column 1 causes and column 0 copies (a shortcut, as the image of a
    lifted bottle is of the lift): the error with column 0 at its mean after the fit."""
    rng = np.random.default_rng(0)
    cause = rng.uniform(-1, 1, size=2000)
    O = np.stack([cause, cause, rng.normal(size=2000)], axis=1)
    targets = np.sin(3 * cause)[:, None]
    policy = GlobalPolicy(3, 1, (32, 32), 1.0, seed=0)
    policy.fit(
        O, targets, np.ones((2000, 1, 1)), np.ones(2000),
        lr=5e-3, steps=600, batch_size=64, seed=0, dropout_columns=1, dropout=dropout,
    )  # fmt: skip
    hidden = O.copy()
    hidden[:, 0] = policy.obs_mean[0]
    return float(np.mean((policy.mean_actions(hidden) - targets) ** 2))


def test_feature_dropout_teaches_the_fit_to_act_without_the_hidden_columns():
    plain, dropped = _shortcut_fit(0.0), _shortcut_fit(0.5)
    assert dropped < 0.05 < plain  # without the shortcut column only the dropout fit acts


def test_feature_dropout_leaves_the_minibatches_and_needs_columns():
    rng = np.random.default_rng(1)
    O, Y = rng.normal(size=(300, 4)), rng.normal(size=(300, 2))
    args = (O, Y, np.broadcast_to(np.eye(2), (300, 2, 2)), np.ones(300))
    kwargs = dict(lr=1e-2, steps=30, batch_size=32, seed=3)
    plain, covered = GlobalPolicy(4, 2, (8,), 1.0, seed=0), GlobalPolicy(4, 2, (8,), 1.0, seed=0)
    plain.fit(*args, **kwargs)
    # Hiding columns that are constant at their mean changes no input: the same fit.
    O_const = O.copy()
    O_const[:, :2] = 0.0
    a, b = GlobalPolicy(4, 2, (8,), 1.0, seed=0), GlobalPolicy(4, 2, (8,), 1.0, seed=0)
    a.fit(O_const, *args[1:], **kwargs)
    b.fit(O_const, *args[1:], **kwargs, dropout_columns=2, dropout=0.5)
    np.testing.assert_array_equal(a.mean_actions(O_const), b.mean_actions(O_const))
    covered.fit(*args, **kwargs, dropout_columns=2, dropout=0.5)
    assert not np.array_equal(plain.mean_actions(O), covered.mean_actions(O))
    with pytest.raises(ValueError, match="dropout needs 1 to 4 columns"):
        GlobalPolicy(4, 2, (8,), 1.0, seed=0).fit(*args, **kwargs, dropout=0.5)


def test_a_bfloat16_fit_reaches_the_float32_fits_loss_in_float32_weights():
    rng = np.random.default_rng(0)
    O = rng.normal(size=(500, 3))
    targets = np.stack([np.sin(O[:, 0]), O[:, 1] * O[:, 2]], axis=1)
    args = (O, targets, np.broadcast_to(np.eye(2), (500, 2, 2)), np.ones(500))
    kwargs = dict(lr=5e-3, steps=500, batch_size=64, seed=0)
    single, half = (GlobalPolicy(3, 2, (40, 40), 1.0, seed=0) for _ in range(2))
    plain = single.fit(*args, **kwargs)
    bf16 = half.fit(*args, **kwargs, dtype="bfloat16")
    assert bf16.final_loss < 0.2 * bf16.initial_loss
    assert bf16.final_loss == pytest.approx(plain.final_loss, rel=0.25)
    assert bf16.final_loss != plain.final_loss  # the passes did run in bfloat16
    assert all(p.dtype == torch.float32 for p in half.net.parameters())
    assert half.mean_actions(O).dtype == np.float64
    # float32 is the plain fit, bit for bit; an unknown format is refused
    again = GlobalPolicy(3, 2, (40, 40), 1.0, seed=0)
    again.fit(*args, **kwargs, dtype="float32")
    np.testing.assert_array_equal(again.mean_actions(O), single.mean_actions(O))
    with pytest.raises(ValueError, match="float16"):
        GlobalPolicy(3, 2, (8,), 1.0, seed=0).fit(*args, **kwargs, dtype="float16")
