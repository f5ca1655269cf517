"""The vision layers: soft-argmax finds a blob to a fraction of a pixel, the network's
shapes, pre-training learns a pose from pixels, frozen layers stay bit-unchanged."""

import numpy as np
import pytest
import torch

from pigps.vision import (
    STALL_EPOCH,
    FeatureNet,
    PretrainDiverged,
    features,
    offsets,
    point_errors,
    pretrain,
    spatial_soft_argmax,
)


@pytest.mark.parametrize(("cx", "cy"), [(17.3, 9.6), (8.75, 22.2), (31.5, 15.0)])
def test_soft_argmax_returns_a_blob_s_coordinates_to_a_fraction_of_a_pixel(cx, cy):
    H, W = 32, 40
    ys, xs = np.mgrid[0:H, 0:W] + 0.5  # pixel centres, in pixels
    logits = -((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 1.5**2)
    maps = torch.tensor(logits, dtype=torch.float64)[None, None]
    x, y = spatial_soft_argmax(maps)[0].numpy()
    # [-1, 1] back to pixels: the expectation of a Gaussian blob is its centre.
    assert (x + 1) / 2 * W == pytest.approx(cx, abs=0.02)
    assert (y + 1) / 2 * H == pytest.approx(cy, abs=0.02)


@pytest.mark.parametrize(("H", "W"), [(64, 80), (96, 128)])
def test_the_network_gives_32_feature_points_at_any_resolution(H, W):
    net = FeatureNet()
    images = torch.rand(3, 3, H, W)
    assert net.maps(images).shape == (3, 32, H // 2, W // 2)
    points = net(images)
    assert points.shape == (3, 64) and bool((points.abs() <= 1).all())


def test_the_same_seed_builds_the_same_network_and_arrays_round_trip():
    a, b, c = FeatureNet(seed=3), FeatureNet(seed=3), FeatureNet(seed=4)
    assert a.digest() == b.digest() != c.digest()
    c.load_arrays(a.to_arrays())
    assert c.digest() == a.digest()
    bad = a.to_arrays()
    bad["final.bias"] = np.full_like(bad["final.bias"], np.nan)
    with pytest.raises(ValueError, match="non-finite"):
        c.load_arrays(bad)
    assert c.digest() == a.digest()  # unchanged by the refused arrays


def _squares(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A bright square at a random place on a dark image; its 'pose' is the square's
    centre (metres, 1 px = 1 cm) repeated as six points."""
    H, W = 64, 80
    frames = np.full((n, H, W, 3), 20, np.uint8)
    centres = rng.uniform([8, 8], [W - 8, H - 8], size=(n, 2))
    for frame, (cx, cy) in zip(frames, centres, strict=True):
        frame[int(cy) - 4 : int(cy) + 4, int(cx) - 4 : int(cx) + 4] = (230, 60, 40)
    points = np.concatenate([centres / 100, np.zeros((n, 1))], axis=1)  # [n, 3]
    return frames, np.tile(points, (1, 6))


def test_pretraining_locates_an_object_in_held_out_images():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    train, held = _squares(512, rng), _squares(128, rng)
    net = FeatureNet(seed=0)
    before = point_errors(np.tile(train[1].mean(axis=0), (128, 1)), held[1])[0]
    head, report = pretrain(net, *train, held_out=held, epochs=6, batch_size=32)
    assert before > 0.15  # guessing the mean is ~20 px off
    assert report.object_error[-1] < 0.03 < before / 5  # under 3 px on images never seen
    predicted = head(torch.from_numpy(features(net, held[0]))).detach().numpy()
    assert point_errors(predicted, held[1])[0] == pytest.approx(report.object_error[-1], rel=1e-4)


def test_pretraining_in_bfloat16_locates_the_object_too_in_float32_layers():
    rng = np.random.default_rng(0)
    train, held = _squares(512, rng), _squares(128, rng)
    plain, half = FeatureNet(seed=0), FeatureNet(seed=0)
    _, a = pretrain(plain, *train, held_out=held, epochs=6, batch_size=32)
    _, b = pretrain(half, *train, held_out=held, epochs=6, batch_size=32, dtype="bfloat16")
    assert b.object_error[-1] < 0.03  # under 3 px on images never seen
    assert b.object_error[-1] != a.object_error[-1]  # the passes did run in bfloat16
    assert all(p.dtype == torch.float32 for p in half.parameters())
    with pytest.raises(ValueError, match="float16"):
        pretrain(FeatureNet(seed=0), *train, held_out=held, epochs=1, dtype="float16")


def test_an_auxiliary_offset_target_leaves_an_18_number_pose_head():
    # Each square's 'hand' points lie 4 cm to the side of its centre, to the left or the
    # right as the square is in the image's top or bottom half: offsets to predict.
    rng = np.random.default_rng(1)
    (frames, poses), held = _squares(512, rng), _squares(128, rng)
    for P in (poses, held[1]):
        side = np.where(P[:, 1] < 0.32, 0.04, -0.04)
        P[:, 12] += side
        P[:, 15] += side
    net = FeatureNet(seed=0)
    head, report = pretrain(net, frames, poses, held_out=held, epochs=6, offset_weight=1.0)
    assert (head.in_features, head.out_features) == (64, 18)
    assert report.object_error[-1] < 0.03  # the points are still learned
    predicted = head(torch.from_numpy(features(net, held[0]))).detach().numpy()
    assert point_errors(predicted, held[1])[1] == pytest.approx(report.hand_error[-1], rel=1e-4)
    assert np.abs(offsets(predicted)[:, 6] - offsets(held[1])[:, 6]).mean() < 0.02


def test_frozen_vision_layers_are_bit_unchanged_by_training_on_top_of_them():
    net = FeatureNet(seed=1).freeze()
    before = net.digest()
    top = torch.nn.Linear(64, 8)
    opt = torch.optim.Adam([*net.parameters(), *top.parameters()], lr=1e-2)
    for _ in range(5):
        loss = top(net(torch.rand(4, 3, 64, 80))).pow(2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert net.digest() == before


@pytest.mark.parametrize(("H", "W", "on_first_grid"), [(64, 80, 3), (96, 128, 5)])
def test_frozen_layers_compute_the_reference_maps_bit_for_bit(H, W, on_first_grid):
    """`frozen_maps` (skip paths summed on the first block's grid where the upsampling
    allows, the final 1x1 convolution as a matrix product) against `maps`, on layers
    moved away from their initial weights, at batches of 1, 10 and 64."""
    from pigps.vision import _summed_on_first_grid, spatial_soft_argmax

    net = FeatureNet(seed=5)
    with torch.no_grad():
        generator = torch.Generator().manual_seed(0)
        for p in net.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=generator))
    net.freeze()
    assert net.frozen
    rng = np.random.default_rng(1)
    with torch.inference_mode():
        for batch in (1, 10, 64):
            images = torch.from_numpy(rng.random((batch, 3, H, W), dtype=np.float32))
            images = images.contiguous(memory_format=torch.channels_last)
            reference = net.maps(images)
            fast = net.frozen_maps(images)
            assert fast.is_contiguous()  # the soft-argmax copies nothing
            assert torch.equal(fast, reference)
            expected = spatial_soft_argmax(reference, net.log_temperature.exp())
            assert torch.equal(net(images), expected)
    full = (H // 2, W // 2)
    grids = [((full[0] + 2**k - 1) // 2**k, (full[1] + 2**k - 1) // 2**k) for k in range(1, 6)]
    assert _summed_on_first_grid(full, tuple(grids)) == on_first_grid


def test_bfloat16_vision_layers_place_the_points_within_a_fifth_of_a_pixel_of_float32():
    import copy

    from pigps.vision import features, inference_dtype, resolved_precision

    net = FeatureNet()
    images = (np.random.default_rng(3).random((6, 64, 80, 3)) * 255).astype(np.uint8)
    exact = features(copy.deepcopy(net).freeze("float32"), images)
    fast = features(copy.deepcopy(net).freeze("bfloat16"), images)
    assert fast.dtype == np.float32 and fast.shape == exact.shape
    # Coordinates span [-1, 1] over 80 pixels: a fifth of a pixel is 0.005.
    assert 0 < np.abs(fast - exact).max() < 0.005
    np.testing.assert_array_equal(fast, features(copy.deepcopy(net).freeze("bfloat16"), images))
    assert inference_dtype("float32") == torch.float32
    assert inference_dtype("auto") in (torch.float32, torch.bfloat16)
    assert resolved_precision("bfloat16") == "bfloat16"
    assert resolved_precision("auto") == str(inference_dtype("auto")).removeprefix("torch.")
    with pytest.raises(ValueError, match="precision"):
        inference_dtype("float16")


def test_a_diverging_pretraining_stops_with_a_clear_error_instead_of_nan_layers():
    # A learning rate far too large drives the loss to inf/NaN (as 12,000 bottle object
    # images did at the preset's 0.05): the fit must say so, not return NaN layers.
    rng = np.random.default_rng(1)
    train, held = _squares(64, rng), _squares(16, rng)
    with pytest.raises(PretrainDiverged, match=r"epoch \d+.*vision.lr"):
        pretrain(FeatureNet(seed=0), *train, held_out=held, epochs=20, batch_size=16, lr=1e8)
    # Not learning at all (a zero learning rate): the errors after STALL_EPOCH are the
    # first epoch's, so a run long enough to tell stops there; a shorter one is left be.
    seen = []
    with pytest.raises(PretrainDiverged, match=r"not learning.*vision\.lr"):
        pretrain(
            FeatureNet(seed=0),
            *train,
            held_out=held,
            epochs=2 * STALL_EPOCH,
            batch_size=16,
            lr=0.0,
            on_epoch=lambda epoch, *_: seen.append(epoch),
        )
    assert seen == list(range(1, STALL_EPOCH + 1))
    pretrain(FeatureNet(seed=0), *train, held_out=held, epochs=2 * STALL_EPOCH - 1, lr=0.0)
    bad = train[1].copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        pretrain(FeatureNet(seed=0), train[0], bad, held_out=held, epochs=1, batch_size=16)
