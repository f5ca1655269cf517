"""The paper's vision layers (Fig. 3): a CNN with skip connections ending in a spatial
soft-argmax, and the pose head it is pre-trained with. Pure torch, no simulator.

Images are float tensors [B, 3, H, W] in [0, 1] (`to_tensor` converts the renderer's
uint8 [B, H, W, 3]); feature points are the expected image coordinates of each of the
32 final feature maps, in [-1, 1] (x along the width, y along the height): [B, 64].
"""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

FEATURE_MAPS = 32  # the final 1x1 convolution's maps, one feature point each
POSE_DIM = 18  # the object's three points and the end effector's, world frame (9 + 9)


def spatial_soft_argmax(
    maps: torch.Tensor, temperature: torch.Tensor | float = 1.0
) -> torch.Tensor:
    """maps: [B, C, H, W] -> [B, 2C]: per map the expected (x, y) under its softmax over
    pixels, pixel centres at -1 + (2 i + 1) / W (x) and likewise in y: (x_0, y_0, x_1, ...)."""
    B, C, H, W = maps.shape
    # Channels-last maps (the frozen net's) would reshape to a strided view, over which
    # the softmax runs ~5x slower; the copy gives the same numbers.
    maps = maps.contiguous()
    weights = F.softmax(maps.reshape(B, C, H * W) / temperature, dim=-1).reshape(B, C, H, W)
    xs = (2 * torch.arange(W, dtype=maps.dtype, device=maps.device) + 1) / W - 1
    ys = (2 * torch.arange(H, dtype=maps.dtype, device=maps.device) + 1) / H - 1
    x = (weights.sum(dim=2) * xs).sum(dim=-1)  # [B, C]
    y = (weights.sum(dim=3) * ys).sum(dim=-1)
    return torch.stack([x, y], dim=-1).reshape(B, 2 * C)


class FeatureNet(nn.Module):
    """3x3 conv stride 2 -> 16 maps; five blocks of 3x3 conv + 2x2 max-pool, 32 maps each;
    each block's output through a 1x1 conv, nearest-neighbour upsampled to the first
    layer's resolution and summed; a final 1x1 conv -> 32 maps; spatial soft-argmax.

    images: [B, 3, H, W] -> feature points [B, 64]. H and W must allow five poolings
    after the stride-2 layer (at least 64 each: 64x80 gives maps of 32x40 ... 1x1).
    """

    def __init__(self, channels: int = 32, blocks: int = 5, seed: int = 0):
        super().__init__()
        generator_state = torch.random.get_rng_state()
        torch.manual_seed(seed)  # the network's initial weights are a function of seed
        try:
            self.first = nn.Conv2d(3, 16, 3, stride=2, padding=1)
            self.blocks = nn.ModuleList(
                nn.Conv2d(16 if i == 0 else channels, channels, 3, padding=1) for i in range(blocks)
            )
            self.skips = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(blocks))
            self.final = nn.Conv2d(channels, FEATURE_MAPS, 1)
            # A learned softmax temperature, as in Levine et al. 2016, starting sharp: at
            # 1 the random maps' softmax is near uniform, every point sits at the centre
            # and pre-training stalls for epochs (measured on tests/pigps/test_vision.py's
            # squares: 21 cm after 2 epochs at 1, 2.5 cm at 0.1).
            self.log_temperature = nn.Parameter(torch.tensor(np.log(0.1), dtype=torch.float32))
        finally:
            torch.random.set_rng_state(generator_state)
        self.blocks_n = blocks
        self.frozen = False  # `freeze` sets it: then `frozen_maps` computes the maps

    def maps(self, images: torch.Tensor) -> torch.Tensor:
        """images: [B, 3, H, W] -> the final feature maps [B, 32, H', W'] (H' = ceil(H/2))."""
        h = F.relu(self.first(images))
        size = h.shape[-2:]
        total: torch.Tensor | None = None
        for conv, skip in zip(self.blocks, self.skips, strict=True):
            h = F.max_pool2d(F.relu(conv(h)), 2, ceil_mode=True)
            up = F.interpolate(skip(h), size=size, mode="nearest")
            # In place: the full-resolution sums are memory-bound on a CPU.
            total = up if total is None else total.add_(up)
        assert total is not None, "at least one block"
        return self.final(F.relu(total))

    def frozen_maps(self, images: torch.Tensor) -> torch.Tensor:
        """`maps` bit for bit, in fewer passes over full-resolution memory, for inference
        only (in-place ReLUs, no gradients): the skip paths whose nearest-neighbour
        upsampling to full resolution passes through the first block's grid are summed
        on that grid (a quarter of the pixels) and upsampled once, the same additions in
        the same order at every pixel (`_summed_on_first_grid`); the final 1x1
        convolution is a matrix product that leaves its maps contiguous for the
        soft-argmax, where the convolution left channels-last maps to copy."""
        h = F.relu_(self.first(images))
        size = h.shape[-2:]
        paths = []
        for conv, skip in zip(self.blocks, self.skips, strict=True):
            h = F.max_pool2d(F.relu_(conv(h)), 2, ceil_mode=True)
            paths.append(skip(h))
        grid = paths[0].shape[-2:]
        k = _summed_on_first_grid(tuple(size), tuple(tuple(p.shape[-2:]) for p in paths))
        partial = paths[0]
        for path in paths[1:k]:
            partial.add_(F.interpolate(path, size=grid, mode="nearest"))
        total = F.interpolate(partial, size=size, mode="nearest")
        for path in paths[k:]:
            total.add_(F.interpolate(path, size=size, mode="nearest"))
        total = F.relu_(total)
        B, K, H, W = total.shape
        rows = total.permute(0, 2, 3, 1).reshape(B, H * W, K)  # a view of channels-last maps
        weight = self.final.weight.reshape(-1, K)
        out = torch.matmul(weight, rows.transpose(1, 2)).add_(self.final.bias[:, None])
        return out.reshape(B, -1, H, W)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        maps = self.frozen_maps(images) if self.frozen else self.maps(images)
        return spatial_soft_argmax(maps, self.log_temperature.exp())

    def freeze(self, precision: str = "float32") -> FeatureNet:
        """No more gradients into the vision layers (the paper's frozen conv layers); the
        weights channels-last, as `to_tensor`'s images are (the same numbers, ~20% faster
        a forward on one core), in `precision` (`inference_dtype`): nets frozen alike
        compute the same features."""
        for p in self.parameters():
            p.requires_grad_(False)
        self.frozen = True
        dtype = inference_dtype(precision)
        return self.to(dtype=dtype, memory_format=torch.channels_last).eval()

    def digest(self) -> str:
        """A content hash of the weights (sha256 of their bytes in a fixed order): the
        version a worker checks before it computes features with them."""
        h = hashlib.sha256()
        for name, p in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(p.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            k: v.detach().cpu().contiguous().numpy().copy() for k, v in self.state_dict().items()
        }

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Load `to_arrays` output; ValueError on a missing, extra, misshapen or non-finite
        array, before changing anything."""
        expected = self.state_dict()
        if set(arrays) != set(expected):
            raise ValueError(
                f"vision arrays mismatch: missing {sorted(set(expected) - set(arrays))}, "
                f"unexpected {sorted(set(arrays) - set(expected))}"
            )
        for name, ref in expected.items():
            a = np.asarray(arrays[name])
            if a.shape != tuple(ref.shape):
                raise ValueError(f"vision array {name}: shape {a.shape}, expected {ref.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"vision array {name} has non-finite values")
        self.load_state_dict(
            {k: torch.from_numpy(np.array(v, np.float32)) for k, v in arrays.items()}
        )


def _nearest_sources(size_in: int, size_out: int) -> np.ndarray:
    """The source index of each of size_out positions under torch's nearest-neighbour
    upsampling from size_in (what `F.interpolate` computes, taken from it)."""
    ramp = torch.arange(size_in, dtype=torch.float32).reshape(1, 1, size_in)
    return F.interpolate(ramp, size=size_out, mode="nearest").reshape(-1).long().numpy()


@lru_cache(maxsize=64)
def _summed_on_first_grid(full: tuple[int, int], grids: tuple[tuple[int, int], ...]) -> int:
    """How many of the skip paths (of sizes `grids`, in order) `frozen_maps` may sum on
    the first one's grid before upsampling to `full`: the longest prefix whose every
    pixel's source, upsampled directly, is that of the first grid's source of it (true
    of factors of two: 64x80 gives 16x20, 8x10, 4x5 -> 3; the ceil-mode pooling's 2x3
    is not)."""
    first = grids[0]
    for k, grid in enumerate(grids[1:], start=1):
        for axis in (0, 1):
            direct = _nearest_sources(grid[axis], full[axis])
            through = _nearest_sources(grid[axis], first[axis])[
                _nearest_sources(first[axis], full[axis])
            ]
            if not np.array_equal(direct, through):
                return k
    return len(grids)


def to_tensor(frames: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """frames: [B, H, W, 3] uint8 -> [B, 3, H, W] float32 in [0, 1]."""
    # A fresh copy: one memory layout whatever the input's strides (a single frame's
    # frame[None] has a batch stride of 0). The convolutions' kernels, and so the last
    # bits of their results, depend on the layout, and a worker's features must be the
    # learner's for the same image.
    t = torch.from_numpy(np.array(frames, dtype=np.uint8, order="C", copy=True)).to(device)
    t = t.permute(0, 3, 1, 2).float().div_(255.0)
    return t.contiguous(memory_format=torch.channels_last)


def inference_dtype(precision: str, device: torch.device | None = None) -> torch.dtype:
    """float32 or bfloat16 for `precision` (auto: bfloat16 where `device`, the default
    one if None, computes it natively: a CPU with AVX512-BF16/AMX, a recent GPU)."""
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    if precision != "auto":
        raise ValueError(f"precision is auto, float32 or bfloat16, not {precision!r}")
    device = device or default_device()
    if device.type == "cuda":
        native = torch.cuda.is_bf16_supported()
    else:
        native = (
            torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
        )
    return torch.bfloat16 if native else torch.float32


def resolved_precision(precision: str, device: torch.device | None = None) -> str:
    """What `precision` (auto, float32, bfloat16) computes in on `device`, by name:
    "bfloat16" or "float32" (never "auto": what keys layers and provenance)."""
    return "bfloat16" if inference_dtype(precision, device) == torch.bfloat16 else "float32"


def default_device() -> torch.device:
    """CUDA when present; everything works on the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@torch.inference_mode()
def features(net: FeatureNet, frames: np.ndarray, batch: int = 64) -> np.ndarray:
    """The frozen net's feature points of frames [B, H, W, 3] uint8 -> [B, 64] float32."""
    weights = next(net.parameters())
    out = [
        net(to_tensor(frames[i : i + batch], weights.device).to(weights.dtype)).float().cpu()
        for i in range(0, len(frames), batch)
    ]
    return torch.cat(out).numpy() if out else np.zeros((0, 2 * FEATURE_MAPS), np.float32)


@dataclass(frozen=True)
class PretrainReport:
    """Per epoch: the held-out mean point error (metres) of the object's three points and
    of the end effector's, and the training loss."""

    epochs: list[int]
    train_loss: list[float]
    object_error: list[float]
    hand_error: list[float]


def offsets(poses: np.ndarray) -> np.ndarray:
    """poses [N, 18] -> [N, 12]: each triple's second and third points relative to its
    first (the object's turn and tilt, the hand's orientation), metres."""
    P = poses.reshape(len(poses), 6, 3)
    return np.concatenate([P[:, 1:3] - P[:, :1], P[:, 4:6] - P[:, 3:4]], axis=1).reshape(-1, 12)


def point_errors(predicted: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """predicted, true: [B, 18] -> the mean Euclidean error of the object's three points
    (the first 9 numbers) and of the end effector's (the last 9), metres."""
    d = np.linalg.norm((predicted - true).reshape(len(true), 6, 3), axis=-1)
    return float(d[:, :3].mean()), float(d[:, 3:].mean())


class PretrainDiverged(FloatingPointError):
    """Pre-training's loss or held-out error became non-finite, or stopped falling at
    the start (STALL_EPOCH): nothing worth keeping."""


# A pre-training whose held-out errors, object and hand both, are no lower after this
# epoch than after the first has blown up without reaching NaN. Measured on the bottle
# (float32, learning rate 0.05, seeds 3 and 4 on a 2026-12-25 host): at this epoch 1.06x
# and 1.24x the first epoch's object error, where the 8 bottle runs of that host that
# trained were at 0.26-0.49x (object) and 0.43-0.76x (hand).
STALL_EPOCH = 4


def pretrain(
    net: FeatureNet,
    images: np.ndarray,
    poses: np.ndarray,
    held_out: tuple[np.ndarray, np.ndarray],
    epochs: int,
    batch_size: int = 32,
    lr: float = 0.05,
    momentum: float = 0.9,
    clip: float = 1.0,
    decay_from: float = 0.75,
    offset_weight: float = 0.0,
    dtype: str = "float32",
    seed: int = 0,
    on_epoch=None,
) -> tuple[nn.Linear, PretrainReport]:
    """Pre-train `net` and a linear pose head on images [N, H, W, 3] uint8 labelled with
    poses [N, 18] (world-frame points, metres): SGD with momentum, Euclidean loss, the
    gradient's norm clipped at `clip`, the learning rate a tenth of `lr` from the
    `decay_from` fraction of the epochs on; the poses are standardised for the fit and
    the head maps back to metres. With `offset_weight` > 0 the head also predicts
    `offsets(poses)`, their errors weighed by it in the loss, and those outputs are
    dropped once trained. With `dtype` "bfloat16" the minibatches' forward and backward
    passes run under torch's autocast; the weights, SGD, the loss and the held-out
    predictions stay float32.

    Raises PretrainDiverged when the loss or the held-out error is not finite, or when,
    in a run of at least 2 * STALL_EPOCH epochs, neither held-out error after epoch
    STALL_EPOCH is below the first epoch's.

    held_out: (images, poses) never trained on, evaluated after every epoch;
    on_epoch(epoch, train_loss, object_error, hand_error) for progress.
    -> (the pose head [64 -> 18], the per-epoch report). `net` is left in train mode;
    call `net.freeze()` to fix it for the policy.
    """
    if not (np.isfinite(poses).all() and np.isfinite(held_out[1]).all()):
        raise ValueError("pre-training poses must be finite")
    device = next(net.parameters()).device
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"pre-training: dtype must be float32 or bfloat16, got {dtype!r}")
    arithmetic = (
        contextlib.nullcontext
        if dtype == "float32"
        else lambda: torch.autocast(device.type, dtype=torch.bfloat16)
    )
    weights = None  # every output alike: the paper's loss, its arithmetic untouched
    if offset_weight > 0:
        poses = np.concatenate([poses, offsets(poses)], axis=1)
        weights = torch.ones(poses.shape[1], device=device)
        weights[POSE_DIM:] = offset_weight
    mean = torch.tensor(poses.mean(axis=0), dtype=torch.float32, device=device)
    scale = torch.tensor(poses.std(axis=0) + 1e-3, dtype=torch.float32, device=device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # the head's initial weights too are a function of seed
        head = nn.Linear(2 * FEATURE_MAPS, poses.shape[1]).to(device)
    params = [*net.parameters(), *head.parameters()]
    opt = torch.optim.SGD(params, lr=lr, momentum=momentum)
    gen = torch.Generator().manual_seed(seed)
    targets = (torch.tensor(poses, dtype=torch.float32, device=device) - mean) / scale
    report = PretrainReport([], [], [], [])

    def predict(frames: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = [
                head(net(to_tensor(frames[i : i + 128], device)))
                for i in range(0, len(frames), 128)
            ]
        return (torch.cat(out) * scale + mean).cpu().numpy()[:, :POSE_DIM]

    for epoch in range(1, epochs + 1):
        for group in opt.param_groups:
            group["lr"] = lr if epoch <= decay_from * epochs else lr / 10
        net.train()
        order = torch.randperm(len(images), generator=gen)
        losses = []
        for start in range(0, len(images), batch_size):
            idx = order[start : start + batch_size]
            x = to_tensor(images[idx.numpy()], device)
            with arithmetic():
                out = head(net(x))
            squared = (out.float() - targets[idx.to(device)]) ** 2
            loss = (squared if weights is None else weights * squared).sum(dim=-1).mean()
            losses.append(loss.item())
            if not np.isfinite(losses[-1]):
                raise PretrainDiverged(
                    f"pre-training diverged: the loss is {losses[-1]} at epoch {epoch}, "
                    f"minibatch {start // batch_size + 1} (learning rate {lr:g}); lower the "
                    "learning rate (vision.lr)"
                )
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, clip)
            opt.step()
        obj, hand = point_errors(predict(held_out[0]), held_out[1])
        if not (np.isfinite(obj) and np.isfinite(hand)):
            raise PretrainDiverged(
                f"pre-training diverged: the held-out error is not finite after epoch {epoch} "
                f"(learning rate {lr:g}); lower the learning rate (vision.lr)"
            )
        report.epochs.append(epoch)
        report.train_loss.append(float(np.mean(losses)))
        report.object_error.append(obj)
        report.hand_error.append(hand)
        if on_epoch is not None:
            on_epoch(epoch, report.train_loss[-1], obj, hand)
        if epoch == STALL_EPOCH and epochs >= 2 * STALL_EPOCH:
            first = (report.object_error[0], report.hand_error[0])
            if obj >= first[0] and hand >= first[1]:
                raise PretrainDiverged(
                    f"pre-training is not learning: after epoch {epoch} the held-out error "
                    f"is {100 * obj:.1f} cm (object) and {100 * hand:.1f} cm (hand), no "
                    f"lower than after epoch 1 ({100 * first[0]:.1f} and "
                    f"{100 * first[1]:.1f} cm; learning rate {lr:g}); lower the learning "
                    "rate (vision.lr)"
                )
    head.eval()
    # The head in metres: y = (W f + b) * scale + mean.
    with torch.no_grad():
        head.weight.mul_(scale[:, None])
        head.bias.mul_(scale).add_(mean)
        if weights is not None:  # the pose head is the first 18 outputs
            points = nn.Linear(2 * FEATURE_MAPS, POSE_DIM).to(device).eval()
            points.weight.copy_(head.weight[:POSE_DIM])
            points.bias.copy_(head.bias[:POSE_DIM])
            head = points
    return head, report
