"""Pre-training a run's vision layers from rendered images: the images are a function of
the config and are reused; the weights, metrics and figure land in the run."""

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open

from pigps.vision import FeatureNet
from services.config import resolve_config
from services.pretrain import _render, dataset_key, load_or_collect, pretrain_run, render_jobs


def _config(*overrides: str):
    small = ["vision.object_images=150", "vision.task_images=50", "vision.epochs=1"]
    return resolve_config(overrides=[*small, *overrides], task="door")


def test_a_batch_of_images_is_the_same_wherever_it_is_rendered():
    job = render_jobs(dataset_key(_config()))[0]
    (a, la), (b, lb) = _render(job), _render(job)
    assert a.shape == (100, 64, 80, 3) and la.shape == (100, 18)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(la, lb)


def test_the_vision_seed_is_the_run_s_unless_set():
    assert dataset_key(_config())["seed"] == 0
    assert dataset_key(_config("algorithm.seed=4"))["seed"] == 4
    assert dataset_key(_config("algorithm.seed=4", "vision.seed=0")) == dataset_key(_config())


def test_the_images_depend_on_the_camera_not_on_how_the_policy_uses_them():
    def key(*overrides: str) -> dict:
        small = ["vision.object_images=150", "vision.task_images=50"]
        return dataset_key(resolve_config(overrides=[*small, *overrides], task="bottle"))

    plain = key()
    assert key("task_options.first_image=true") == key("task_options.first_image=false")
    assert key("task_options.vision_precision=bfloat16") == plain
    assert key("task_options.final_l1_weight=10") == plain  # the cost is not in the images
    table = key("task_options.camera_view=table")
    assert table["camera"] != plain["camera"]
    assert key("task_options.camera_steps=50") == plain  # which images the policy sees
    # The label is in the images; off, the key is the one from before the option.
    assert "bottle_label" not in plain["task_options"]
    assert key("task_options.bottle_label=true")["task_options"]["bottle_label"] is True
    # So is the multisampling; off, the key is again the one from before the option.
    assert "camera_samples" not in plain["task_options"]
    assert key("task_options.camera_samples=4")["task_options"]["camera_samples"] == 4


def test_the_reference_and_the_workers_render_a_multisampled_batch_alike():
    from workers.camera import Camera
    from workers.pose_data import render_batch
    from workers.tasks import make_simulator

    config = _config("task_options.camera_samples=4")
    job = render_jobs(dataset_key(config))[0]
    images, labels = _render(job)
    plain_images, plain_labels = _render(render_jobs(dataset_key(_config()))[0])
    np.testing.assert_array_equal(labels, plain_labels)  # the same poses
    assert not np.array_equal(images, plain_images)
    sim = make_simulator("door", {"camera_samples": 4})  # as a worker's ImageJob renders
    with Camera(sim.model, 64, 80, samples=4) as camera:
        worker_images, _ = render_batch(sim, camera, job[2], job[3], job[4])
    np.testing.assert_array_equal(worker_images, images)


def test_pretraining_writes_weights_metrics_and_figure_and_reuses_the_images(tmp_path):
    config = _config()
    summary = pretrain_run(config, tmp_path / "run", tmp_path / "data", workers=2)
    out = tmp_path / "run" / "pretrain"
    assert summary["images"] == 200 and summary["held_out"] == 20 and not summary["reused"]
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0] == "epoch,train_loss,object_error_m,hand_error_m" and len(rows) == 2
    with safe_open(str(out / "vision.safetensors"), "np") as f:
        digest = f.metadata()["digest"]
        net = FeatureNet()
        net.load_arrays({k[4:]: f.get_tensor(k) for k in f.keys() if k.startswith("net/")})  # noqa: SIM118
    assert net.digest() == digest == summary["digest"]
    assert (out / "heldout.png").stat().st_size > 0
    # The held-out error split by kind of image adds up to the overall one.
    kinds = summary["by_kind"]
    assert sum(k["images"] for k in kinds.values()) == 20
    for error in ("object_error_m", "hand_error_m"):
        weighted = sum(k["images"] * k[error] for k in kinds.values()) / 20
        assert abs(weighted - summary[error]) < 1e-5
    data, where, reused = load_or_collect(config, tmp_path / "data", workers=1)
    assert data["images"].shape == (200, 64, 80, 3) and data["labels"].shape == (200, 18)
    assert reused and where == Path(summary["dataset"])
    assert json.loads((where / "counts.json").read_text()) == {"objects": 150, "task": 50}
    # Another run with the same images and settings copies the trained layers.
    again = pretrain_run(config, tmp_path / "again", tmp_path / "data", workers=1)
    assert again["reused_layers"] and not summary["reused_layers"]
    assert again["digest"] == summary["digest"]
    copied = tmp_path / "again" / "pretrain" / "vision.safetensors"
    assert copied.read_bytes() == (out / "vision.safetensors").read_bytes()
    # Trained afresh, the layers are the same: a function of the seed.
    afresh = pretrain_run(config, tmp_path / "afresh", tmp_path / "data2", workers=1)
    assert not afresh["reused_layers"] and afresh["digest"] == summary["digest"]
    other = pretrain_run(_config("vision.lr=0.02"), tmp_path / "lr", tmp_path / "data", 1)
    assert not other["reused_layers"] and other["reused"]  # the images are, the layers not
    # Another camera size is other images.
    taller = _config(
        "vision.object_images=100", "vision.task_images=0", "task_options.camera_height=72"
    )
    _, other, reused = load_or_collect(taller, tmp_path / "data", 1)
    assert not reused and other != where


def test_pretraining_on_rendered_images_locates_the_door_on_held_out_ones():
    import torch

    from pigps.vision import point_errors, pretrain
    from services.pretrain import split

    torch.manual_seed(0)
    config = _config("vision.object_images=400", "vision.task_images=0")
    rendered = [_render(job) for job in render_jobs(dataset_key(config))]
    images = np.concatenate([im for im, _ in rendered])
    labels = np.concatenate([lab for _, lab in rendered])
    train, held = split(len(images), 0.25, seed=0)
    guess = point_errors(np.tile(labels[train].mean(axis=0), (len(held), 1)), labels[held])[0]
    _, report = pretrain(
        FeatureNet(seed=0), images[train], labels[train], (images[held], labels[held]), epochs=8
    )
    assert guess > 0.06  # the door's pose varies by 16 x 8 cm and 60 degrees
    assert report.object_error[-1] < 0.045  # ~3 cm after 8 epochs on 300 images
    assert report.object_error[-1] < 0.7 * guess


def test_a_diverging_pretraining_exits_with_the_reason_and_writes_no_layers(tmp_path):
    from typer.testing import CliRunner

    from services.cli import app

    args = ["pretrain", "door", "--workers", "1", "--run-dir", str(tmp_path / "run")]
    args += ["--data-dir", str(tmp_path / "data")]
    for value in ("vision.object_images=100", "vision.task_images=0", "vision.epochs=6"):
        args += ["--set", value]
    result = CliRunner().invoke(app, [*args, "--set", "vision.lr=1e8"])
    assert result.exit_code == 1, result.output
    assert "diverged" in result.output and "vision.lr" in result.output
    assert not (tmp_path / "run" / "pretrain" / "vision.safetensors").exists()
    assert list((tmp_path / "data").iterdir()), "the rendered images are kept for a retry"


def test_a_diverged_pretraining_trains_again_at_half_the_learning_rate(tmp_path, monkeypatch):
    from pigps.vision import PretrainDiverged
    from services import pretrain as module

    real, tries = module._pretrain_logged, []

    def first_try_diverges(net, data, train_idx, held_idx, v, lr, *rest):
        tries.append(lr)
        if len(tries) == 1:
            raise PretrainDiverged(f"pre-training diverged: the loss is nan (learning rate {lr:g})")
        return real(net, data, train_idx, held_idx, v, lr, *rest)

    monkeypatch.setattr(module, "_pretrain_logged", first_try_diverges)
    config = _config("vision.object_images=60", "vision.task_images=0", "vision.lr=0.04")
    summary = pretrain_run(config, tmp_path / "run", tmp_path / "data", workers=1)
    assert tries == [0.04, 0.02] and summary["lr"] == 0.02
    assert [d["lr"] for d in summary["diverged"]] == [0.04]
    assert "nan" in summary["diverged"][0]["error"]
    rows = (tmp_path / "run" / "pretrain" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + config.vision.epochs  # the try that finished, not both
    # The layers are those of a run at that rate from the start (a fresh network).
    monkeypatch.setattr(module, "_pretrain_logged", real)
    halved = pretrain_run(
        _config("vision.object_images=60", "vision.task_images=0", "vision.lr=0.02"),
        tmp_path / "direct",
        tmp_path / "data",
        workers=1,
    )
    assert not halved["reused_layers"] and halved["digest"] == summary["digest"]
    assert halved["diverged"] == [] and halved["lr"] == 0.02

    tries.clear()
    monkeypatch.setattr(module, "_pretrain_logged", first_try_diverges)
    none = _config(
        "vision.object_images=60",
        "vision.task_images=0",
        "vision.lr=0.03",
        "vision.divergence_retries=0",
    )
    with pytest.raises(PretrainDiverged, match="every try, 1"):
        pretrain_run(none, tmp_path / "none", tmp_path / "data", workers=1)
    assert tries == [0.03]


def test_the_layers_do_not_follow_the_host_s_core_count(tmp_path, monkeypatch):
    import shutil

    import torch

    config = _config("vision.object_images=60", "vision.task_images=0")
    digests = []
    for cores in (1, 16):
        monkeypatch.setattr("os.cpu_count", lambda cores=cores: cores)
        summary = pretrain_run(config, tmp_path / f"run{cores}", tmp_path / "data", workers=1)
        assert not summary["reused_layers"] and torch.get_num_threads() == config.vision.threads
        digests.append(summary["digest"])
        for trained in Path(summary["dataset"]).glob("trained-*"):
            shutil.rmtree(trained)  # so that the next run trains afresh
    assert digests[0] == digests[1]


def test_settings_added_later_leave_the_layer_cache_key_at_their_defaults():
    import hashlib

    from services.config import VisionConfig
    from services.pretrain import layers_name

    v = VisionConfig(seed=3)
    before = v.model_dump_json(exclude={"offset_weight", "dtype", "divergence_retries"})
    assert layers_name(v) == "trained-" + hashlib.sha256(before.encode()).hexdigest()[:16]
    assert layers_name(v.model_copy(update={"divergence_retries": 0})) == layers_name(v)
    names = {layers_name(v)}
    for changed in ({"dtype": "bfloat16"}, {"offset_weight": 1.0}, {"epochs": 32}):
        # (pretrain_run keys layers by the arithmetic that trained them, never "auto")
        names.add(layers_name(v.model_copy(update=changed)))
    assert len(names) == 4  # each setting trains other layers


def test_auto_arithmetic_trains_the_layers_of_the_format_it_resolves_to(tmp_path):
    import torch

    from pigps.vision import resolved_precision

    here = resolved_precision("auto", torch.device("cpu"))
    images = ("vision.object_images=60", "vision.task_images=0")
    first = pretrain_run(_config(*images, "vision.dtype=auto"), tmp_path / "a", tmp_path / "d", 1)
    assert first["dtype"] == here and not first["reused_layers"]
    second = pretrain_run(
        _config(*images, f"vision.dtype={here}"), tmp_path / "b", tmp_path / "d", 1
    )
    assert second["reused_layers"] and second["digest"] == first["digest"]
