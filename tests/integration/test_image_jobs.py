"""Pre-training images as a job kind: leased to two in-process workers over Zenoh,
acked once, the same images a worker anywhere would render."""

from __future__ import annotations

import threading

import numpy as np

from proto.arrays import WireArray
from proto.codec import decode, encode
from proto.messages import Ack, ImageBatch
from proto.settings import ZenohSettings
from services.collect import ImageCollector
from services.config import resolve_config
from services.pretrain import _render, dataset_key, render_jobs
from services.transport import LearnerServer
from workers.transport import ZenohLink
from workers.worker import Worker


def _config():
    small = ["vision.object_images=150", "vision.task_images=60", "service.linger_s=0"]
    return resolve_config(overrides=small, task="bottle")


def test_image_jobs_through_two_workers_over_zenoh_give_the_reference_images(endpoint):
    config = _config()
    jobs = render_jobs(dataset_key(config))
    assert [j[4] for j in jobs] == [100, 50, 60]  # counts per job
    collector = ImageCollector(config, jobs)
    server = LearnerServer(collector, ZenohSettings(listen=[endpoint]))
    stop = threading.Event()
    links = [ZenohLink(ZenohSettings(connect=[endpoint]), config.run_id, f"w{i}") for i in (0, 1)]
    workers = [Worker(link, config.run_id, f"w{i}") for i, link in enumerate(links)]
    stats = []
    threads = [threading.Thread(target=lambda w=w: stats.append(w.run(stop))) for w in workers]
    try:
        for t in threads:
            t.start()
        assert collector.done_event.wait(120), "the image jobs did not finish"
        for t in threads:
            t.join(timeout=60)
    finally:
        stop.set()
        for link in links:
            link.close()
        server.close()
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

    def submit(images: np.ndarray, labels: np.ndarray) -> Ack:
        batch = ImageBatch(
            run_id=config.run_id,
            job_id=job.job_id,
            worker_id="w0",
            images=WireArray.of(images),
            labels=WireArray.of(labels),
        )
        return decode(collector.handle("results", encode(batch)), (Ack,), config.run_id)

    assert submit(images[:-1], labels[:-1]).status == "rejected"  # one image short
    assert submit(images.astype(np.float32), labels).status == "rejected"  # not pixels
    assert submit(images, labels).status == "accepted"
    assert submit(images, labels).status == "duplicate"
    assert collector.rejected["bad_arrays"] == 2
