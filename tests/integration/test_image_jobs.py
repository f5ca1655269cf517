"""Pre-training images as a job kind: leased to two in-process workers over Zenoh,
acked once, the same images a worker anywhere would render."""

from __future__ import annotations

import numpy as np

from proto.arrays import WireArray
from proto.messages import Ack, ImageBatch, ImageJob, JobRequest
from proto.settings import ZenohSettings
from services.collect import ImageCollector
from services.config import resolve_config
from services.pretrain import _render, dataset_key, render_jobs
from tests.conftest import ask
from tests.integration.conftest import served_over_zenoh


def _config():
    small = ["vision.object_images=150", "vision.task_images=60", "service.linger_s=0"]
    return resolve_config(overrides=small, task="bottle")


def test_image_jobs_through_two_workers_over_zenoh_give_the_reference_images(endpoint):
    config = _config()
    jobs = render_jobs(dataset_key(config))
    assert [j[4] for j in jobs] == [100, 50, 60]  # counts per job
    collector = ImageCollector(config, jobs)
    settings = ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint])
    with served_over_zenoh(collector, *settings) as stats:
        assert collector.done_event.wait(120), "the image jobs did not finish"
    assert sum(s.images for s in stats) == 210 and sum(s.jobs for s in stats) == 3
    images, labels = collector.dataset()
    for job, im, lab in zip(jobs, images, labels, strict=True):
        reference = _render(job)
        np.testing.assert_array_equal(im, reference[0])
        np.testing.assert_array_equal(lab, reference[1])
    assert collector.rejected == {}


def test_a_batch_that_is_not_its_job_s_is_refused_and_a_repeat_is_a_duplicate():
    config = _config()
    jobs = render_jobs(dataset_key(config))
    collector = ImageCollector(config, jobs)
    job = collector.jobs["it0:inst2"]
    images, labels = _render(jobs[2])
    for _ in range(3):  # lease every job to w0, the third one last
        ask(collector, "jobs", JobRequest(run_id=config.run_id), (ImageJob,), "w0")

    def submit(images: np.ndarray, labels: np.ndarray) -> Ack:
        batch = ImageBatch(
            run_id=config.run_id,
            job_id=job.job_id,
            images=WireArray.of(images),
            labels=WireArray.of(labels),
        )
        return ask(collector, "results", batch, (Ack,), "w0")

    assert submit(images[:-1], labels[:-1]).status == "rejected"  # one image short
    assert submit(images.astype(np.float32), labels).status == "rejected"  # not pixels
    assert submit(images, labels).status == "accepted"
    assert submit(images, labels).status == "duplicate"
    assert collector.rejected["bad_arrays"] == 2
