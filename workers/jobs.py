"""A job's rollouts on a worker's simulator, as workers and the learner's referee run them."""

from __future__ import annotations

from pigps.driver import execute
from pigps.interfaces import Simulator
from pigps.mdgps import RolloutRequest
from pigps.policy import GlobalPolicy
from pigps.samples import SampleBatch


def see_policy_vision(sim: Simulator, policy: GlobalPolicy) -> None:
    """Where the policy trains its own vision layers (end-to-end), the simulator's eyes
    see through them; ValueError if the simulator has no camera."""
    if policy.vision is None:
        return
    eyes = getattr(sim, "eyes", None)
    if eyes is None:
        raise ValueError("a policy with its own vision layers needs a camera simulator")
    eyes.see_through(policy.vision)


def execute_job(
    sim: Simulator, request: RolloutRequest, policy: GlobalPolicy, frames: bool = False
) -> SampleBatch:
    """`pigps.driver.execute` through the policy's own vision layers where it has them,
    the batch with every step's camera image where `frames` (end-to-end training)."""
    see_policy_vision(sim, policy)
    eyes = getattr(sim, "eyes", None)
    if frames and eyes is None:
        raise ValueError("only a camera simulator keeps images")
    if eyes is None:
        return execute(sim, request, policy)
    eyes.keep_frames = frames
    try:
        return execute(sim, request, policy)
    finally:
        eyes.keep_frames = False
