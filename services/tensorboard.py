"""The learner's per-iteration scalars as TensorBoard events too (`service.tensorboard`).

Events go to RUN_DIR/tensorboard, tagged `pigps/<metrics.csv column>` plus
`pigps/return` (minus the mean cost), at the step of the environment steps sampled so
far: a pigps run and a Stable-Baselines3 run (its `tensorboard_log`) then share an axis
in one dashboard (`tensorboard --logdir runs`). The optional extra `.[tensorboard]`.
"""

from __future__ import annotations

import math
from pathlib import Path

EVENTS = "tensorboard"


class TensorBoardScalars:
    def __init__(self, run_dir: Path):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # torch's writer needs the tensorboard package
            raise RuntimeError(
                "service.tensorboard needs TensorBoard: pip install -e .[tensorboard]"
            ) from None
        self._writer = SummaryWriter(str(run_dir / EVENTS))

    def write(self, row: dict, env_steps: int) -> None:
        """One iteration's metrics row at `env_steps` (numbers only; NaN left out)."""
        values = {k: float(v) for k, v in row.items() if isinstance(v, int | float)}
        if "mean_cost" in values:
            values["return"] = -values["mean_cost"]
        for name, value in values.items():
            if math.isfinite(value):
                self._writer.add_scalar(f"pigps/{name}", value, env_steps)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
