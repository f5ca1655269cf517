"""The wire contract between the learner and the rollout workers."""

from proto.version import PROTOCOL_VERSION

__all__ = ["PROTOCOL_VERSION"]
