"""`pigps.driver.execute`: a piece of a request runs exactly the whole request's samples."""

import re
from dataclasses import replace
from itertools import pairwise

import numpy as np
import pytest

from pigps.driver import execute
from pigps.mdgps import RolloutRequest
from pigps.policy import GlobalPolicy
from pigps.samples import SampleBatch
from pigps.tasks.pointmass import PointMass

SIM = PointMass()


def _request(mode: str, controller=None, n: int = 7) -> RolloutRequest:
    return RolloutRequest(
        iteration=1,
        instance=0,
        params=SIM.spec.instances.center + 0.05,
        mode=mode,
        n_samples=n,
        seed=11,
        noise_scale=1.0,
        policy_version=1,
        controller=controller,
        noise_smoothing=1.5,
    )


def _pieces(request: RolloutRequest, cuts: list[int]) -> list[RolloutRequest]:
    bounds = [0, *cuts, request.n_samples]
    return [
        replace(request, first_sample=a, n_samples=b - a, whole_samples=request.n_samples)
        for a, b in pairwise(bounds)
    ]


def _assert_same(a: SampleBatch, b: SampleBatch) -> None:
    for name, value in a.to_arrays().items():
        np.testing.assert_array_equal(value, b.to_arrays()[name], err_msg=name)


@pytest.mark.parametrize("mode", ["local", "global", "residual"])
def test_pieces_of_a_request_joined_are_the_whole_request_bit_for_bit(mode):
    policy = GlobalPolicy.for_task(SIM.spec, [16, 16], time_input=False)
    controller = SIM.initial_controller(0.5)
    if mode == "residual":  # a later round: the global policy plus a feedforward
        controller = replace(controller, K=np.zeros_like(controller.K), k=controller.k + 0.1)
    request = _request(
        "local" if mode == "local" else "global", None if mode == "global" else controller
    )
    whole = execute(SIM, request, policy)
    for cuts in ([3], [1, 2, 6], list(range(1, 7))):
        joined = SampleBatch.join([execute(SIM, r, policy) for r in _pieces(request, cuts)])
        _assert_same(joined, whole)


def test_a_piece_beyond_its_whole_request_is_refused():
    policy = GlobalPolicy.for_task(SIM.spec, [16], time_input=False)
    piece = replace(_request("global"), first_sample=5, n_samples=4, whole_samples=7)
    with pytest.raises(ValueError, match=re.escape("samples 5..9 of a request of 7")):
        execute(SIM, piece, policy)


def test_joining_pieces_with_and_without_images_is_refused():
    policy = GlobalPolicy.for_task(SIM.spec, [16], time_input=False)
    a = execute(SIM, _request("global", n=2), policy)
    framed = replace(a, frames=np.zeros((2, SIM.spec.T, 4, 4, 3), np.uint8))
    assert SampleBatch.join([framed, framed]).frames.shape == (4, SIM.spec.T, 4, 4, 3)
    with pytest.raises(ValueError, match="images"):
        SampleBatch.join([a, framed])
