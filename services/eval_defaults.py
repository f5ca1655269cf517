"""The evaluations' pose sets, importable without torch or mujoco (the CLI's options).

Settings are chosen on the validation poses and reported on the test poses, never the
other way round: a setting adopted because it beat another on the poses a report then
quotes has been fitted to them. Each set is random poses of the full range drawn from
the evaluation stream with its own seed (services.evaluate.evaluation_poses); training
never draws from that stream.
"""

from __future__ import annotations

from typing import NamedTuple

EVAL_POSES = 30  # the paper's number of test poses
EVAL_SEED = 2017  # seed of the test poses
FINAL_POSES = 100  # the final policies' second, larger test set: 30 poses resolve +-9 points
FINAL_SEED = 4242  # its seed; not EVAL_SEED
VALIDATION_POSES = 100
VALIDATION_SEED = 1000  # the poses that choose settings; never quoted as a result


class Split(NamedTuple):
    poses: int
    seed: int
    reports: bool  # whether a report may quote it (test poses) or only choose by it


SPLITS = {
    "validation": Split(VALIDATION_POSES, VALIDATION_SEED, reports=False),
    "test": Split(EVAL_POSES, EVAL_SEED, reports=True),
    "others": Split(FINAL_POSES, FINAL_SEED, reports=True),
}


def split_of(seed: int) -> str | None:
    """The name of the split whose seed this is (None for any other seed)."""
    return next((name for name, s in SPLITS.items() if s.seed == seed), None)


def check_report_seed(seed: int, what: str = "the test poses") -> None:
    """A report quotes test poses only: ValueError if `seed` draws a split that only chooses."""
    split = split_of(seed)
    if split is not None and not SPLITS[split].reports:
        raise ValueError(
            f"seed {seed} draws the {split} poses, which choose settings and are never "
            f"reported; give {what} another seed"
        )
