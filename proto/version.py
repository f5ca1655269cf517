"""Bumped on any incompatible change of a message; peers of another version are refused."""

# 2: RolloutJob.noise_smoothing; 3: RunInfo.time_input; 4: JobRelease;
# 5: RolloutJob carries the PI² round and no longer the (unread) lease_s; Status.warning;
#    RunInfo.vision_digest and the vision endpoint (VisionRequest, VisionWeights); ImageJob
#    and ImageBatch (pre-training images rendered by the workers)
# 6: no body names its worker (the key does: pigps/<run>/<endpoint>/<worker_id>); the
#    learner's replies and publications are Signed envelopes
# 7: RunInfo.vision_training, RolloutJob.frames and TrajectoryBatch.frames (end-to-end)
# 8: RolloutJob.first_sample and whole_samples (an instance's samples split over jobs)
PROTOCOL_VERSION = 8
