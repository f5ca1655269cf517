"""A camera run through the service: the vision layers are pre-trained from rendered
images, reach two in-process workers over Zenoh once, by digest, and the trajectories
carry feature points, never images nor the object's pose; the trained policy opens the
door where the untrained one does not."""

from __future__ import annotations

import copy
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from pigps.driver import evaluate_policy
from pigps.mdgps import RESUME_ONLY
from proto.arrays import WireArray
from proto.codec import DecodeError, Limits, decode, encode
from proto.messages import (
    Ack,
    ErrorReply,
    JobRequest,
    RolloutJob,
    TrajectoryBatch,
    VisionRequest,
)
from proto.settings import ZenohSettings
from services.checkpoint import DEMOS, VISION, load_vision_weights, save_checkpoint
from services.config import resolve_config
from services.evaluate import evaluate, load_policy, replay, run_simulator
from services.learner import Learner
from services.pretrain import pretrain_run
from tests.conftest import ask
from tests.integration.conftest import train_over_zenoh
from workers.demos import record_run_demos
from workers.jobs import execute_job
from workers.tasks import close_simulator
from workers.wire import request_from_job

CAMERA_RUN = [
    "task_options.observation=vision",
    "task_options.camera_input=features",  # the paper's observation, not the preset's
    "task_options.demos=2",
    "algorithm.n_samples=3",
    "algorithm.iterations=2",
    "algorithm.init_iterations=1",
    "algorithm.instances_per_iteration=2",
    "algorithm.replay_iterations=0",
    "vision.object_images=60",
    "vision.task_images=40",
    "vision.epochs=1",
]


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("camera")
    config = resolve_config(overrides=CAMERA_RUN, task="door")
    record_run_demos(config, run_dir)
    pretrain_run(config, run_dir, run_dir / "images", workers=1)
    return config, run_dir


def test_a_camera_run_trains_over_zenoh_on_feature_points(camera_run, endpoint):
    config, run_dir = camera_run
    learner = Learner(config, run_dir)
    _, digest = load_vision_weights(run_dir)
    assert learner.vision_digest == digest and learner.spec.dO == 162
    untrained = copy.deepcopy(learner.algo.policy)
    stats = train_over_zenoh(
        learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint])
    )
    assert learner.algo.done and all(s.jobs > 0 for s in stats)
    assert learner.rejected == {}
    # The fit saw [feature points now, at the first step, state]: 162 numbers a step.
    assert learner.algo.policy.dO == 162
    # From pre-training to a policy that works: noiseless, on the demonstrated poses
    # (two demonstrations cannot teach the whole range), it opens the door; the untrained
    # network, seeing the same feature points, does not.
    trained = evaluate(run_dir, 0, demonstrated=True)
    poses = np.array(trained["instances"])
    sim = run_simulator(run_dir, config)
    before, _ = evaluate_policy(sim, untrained, poses)
    close_simulator(sim)  # its GL context here, not in a finaliser on another thread
    assert trained["success_rate"] > before.mean()
    # The same policy on randomised scenes (the visual-randomisation ablation's test):
    # other colours, light and camera, so the pose head reads the door otherwise.
    assert trained["randomised_scenes"] is False
    other = evaluate(run_dir, 0, demonstrated=True, scenes="randomised")
    assert other["randomised_scenes"] is True and other["instances"] == trained["instances"]
    assert other["pose_errors"] != trained["pose_errors"]
    assert evaluate(run_dir, 0, demonstrated=True, scenes="plain") == trained
    with pytest.raises(ValueError, match="unknown scenes"):
        evaluate(run_dir, 0, demonstrated=True, scenes="sunny")
    # What the network sees: the camera view with its 32 feature points drawn in red.
    path, _ = replay(run_dir, None, run_dir / "replay.gif", camera="shoulder")
    with Image.open(path) as gif:
        frame = np.asarray(gif.convert("RGB"))
    red = (frame[..., 0] > 200) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
    assert frame.shape[:2] == (320, 400) and red.sum() > 50


def test_a_vision_request_for_other_layers_is_refused_and_counted(camera_run):
    config, run_dir = camera_run
    learner = Learner(config, run_dir)
    request = VisionRequest(run_id=config.run_id, digest="0" * 64)
    reply = ask(learner, "vision", request, (ErrorReply,))
    assert "unknown_vision" in reply.reason and learner.rejected["unknown_vision"] == 1


def test_a_trajectory_carrying_images_is_refused_by_the_size_limit(camera_run):
    config, _ = camera_run
    n, T = 2, 100
    images = np.zeros((n, T, 64 * 80 * 3), np.float32)  # raw frames instead of features
    batch = TrajectoryBatch(
        run_id=config.run_id,
        job_id="it0:inst0",
        iteration=0,
        instance=0,
        X=WireArray.of(np.zeros((n, T, 34))),
        U=WireArray.of(np.zeros((n, T, 8))),
        O=WireArray.of(images),
        costs=WireArray.of(np.zeros((n, T))),
        success=WireArray.of(np.zeros(n, bool)),
    )
    payload = encode(batch)
    assert len(payload) > 8 * 2**20  # a door job of 2 samples: 12 MB of pixels
    with pytest.raises(DecodeError, match="oversized"):
        decode(payload, (TrajectoryBatch,), config.run_id, Limits(max_message_bytes=8 * 2**20))


def end_to_end(config):
    """`config` with the vision layers trained in the fit (few, small steps)."""
    policy = config.algorithm.policy.model_copy(
        update={"vision_training": "end-to-end", "vision_steps": 6, "vision_batch_size": 4}
    )
    return config.model_copy(
        update={"algorithm": config.algorithm.model_copy(update={"policy": policy})}
    )


def test_end_to_end_vision_layers_train_with_the_policy_and_travel_with_it(
    camera_run, endpoint, tmp_path
):
    """algorithm.policy.vision_training=end-to-end: the jobs bring back every step's
    image, the fit trains the pre-trained layers with the network, the workers see
    through the policy's layers from the next iteration on, and evaluation does too."""
    config, camera_dir = camera_run
    run_dir = tmp_path / "e2e"
    (run_dir / "pretrain").mkdir(parents=True)
    shutil.copy(camera_dir / DEMOS, run_dir / DEMOS)
    shutil.copy(camera_dir / VISION, run_dir / VISION)
    e2e = end_to_end(config)
    learner = Learner(e2e, run_dir)
    pretrained = learner.algo.policy.vision.digest()
    assert pretrained == learner.vision_digest
    stats = train_over_zenoh(
        learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint])
    )
    assert learner.algo.done and learner.rejected == {} and all(s.jobs > 0 for s in stats)
    assert all(r.vision_fit_steps == 6 for r in learner.reports)
    trained = learner.algo.policy.vision.digest()
    assert trained != pretrained  # the fit moved the layers
    # The checkpoint's policy carries its own layers; evaluation sees through them.
    config_back, policy = load_policy(run_dir)
    assert config_back.end_to_end() and policy.vision.digest() == trained
    sim = run_simulator(run_dir, config_back, policy)
    assert sim.eyes.net_digest == trained
    close_simulator(sim)
    result = evaluate(run_dir, 0, demonstrated=True)
    assert result["poses"] == 2
    # A batch of an end-to-end job without its images is refused before it counts.
    fresh = tmp_path / "fresh"
    shutil.copytree(run_dir, fresh, ignore=shutil.ignore_patterns("checkpoints", "*.csv"))
    learner = Learner(e2e, fresh)
    job = ask(learner, "jobs", JobRequest(run_id=e2e.run_id), (RolloutJob,))
    assert job.frames
    n, T, s = job.n_samples, learner.spec.T, learner.spec
    arrays = {
        "X": np.zeros((n, T, s.dX)),
        "U": np.zeros((n, T, s.dU)),
        "O": np.zeros((n, T, s.dO)),
        "costs": np.zeros((n, T)),
        "success": np.zeros(n, bool),
    }
    fields = dict(run_id=e2e.run_id, job_id=job.job_id, iteration=0, instance=job.instance)
    batch = TrajectoryBatch(**fields, **{k: WireArray.of(v) for k, v in arrays.items()})
    ack = ask(learner, "results", batch, (Ack,))
    assert ack.status == "rejected" and "asked for the camera images" in ack.reason
    small = WireArray.of(np.zeros((n, T, 32, 40, 3), np.uint8))  # not the camera's size
    ack = ask(learner, "results", batch.model_copy(update={"frames": small}), (Ack,))
    assert ack.status == "rejected" and "shape" in ack.reason
    # The job's real rollouts, but other images than the policy saw (mirrored): the
    # layers would train on a lie. The feature points give it away; the real ones pass.
    sim = run_simulator(fresh, e2e, learner.algo.policy)
    policy = learner.algo.policy_of(job.policy_version)
    real = execute_job(sim, request_from_job(job, sim.spec), policy, frames=True)
    close_simulator(sim)
    wire = {k: WireArray.of(v) for k, v in real.to_arrays().items()}
    mirrored = WireArray.of(np.ascontiguousarray(real.frames[:, :, :, ::-1]))
    lie = TrajectoryBatch(**fields, **{**wire, "frames": mirrored})
    ack = ask(learner, "results", lie, (Ack,))
    assert ack.status == "rejected" and "what the policy's layers see" in ack.reason
    ack = ask(learner, "results", TrajectoryBatch(**fields, **wire), (Ack,))
    assert ack.status == "accepted", ack.reason


def test_a_redone_end_to_end_iteration_keeps_its_vision_layers(camera_run, tmp_path):
    """A failed fit starts the iteration over from a fresh algorithm and the last
    checkpoint: in an end-to-end run that algorithm's policy needs the layers too, and
    the checkpoint's (trained) layers, not the pre-trained ones, come back."""
    config, camera_dir = camera_run
    run_dir = tmp_path / "redo"
    (run_dir / "pretrain").mkdir(parents=True)
    shutil.copy(camera_dir / DEMOS, run_dir / DEMOS)
    shutil.copy(camera_dir / VISION, run_dir / VISION)
    learner = Learner(end_to_end(config), run_dir)
    with torch.no_grad():  # as a fit would have moved them
        next(learner.algo.policy.vision.parameters()).add_(0.01)
    trained = learner.algo.policy.vision.digest()
    assert trained != learner.vision_digest
    save_checkpoint(run_dir, learner.algo.state_arrays(), learner.algo.iteration, RESUME_ONLY)
    learner._redo_iteration()
    assert learner.failed_fits == 1 and not learner.diverged
    assert learner.algo.policy.vision.digest() == trained
