"""Bumped on any incompatible change of a message; peers of another version are refused."""

PROTOCOL_VERSION = 2  # 2: RolloutJob.noise_smoothing
