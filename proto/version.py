"""Bumped on any incompatible change of a message; peers of another version are refused."""

PROTOCOL_VERSION = 4  # 2: RolloutJob.noise_smoothing; 3: RunInfo.time_input; 4: JobRelease
