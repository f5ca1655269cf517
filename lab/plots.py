"""Training-curve figures (matplotlib, written as PNG)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def curves_figure(
    curves: Mapping[str, np.ndarray],
    *,
    title: str,
    xlabel: str,
    ylabel: str,
    x: np.ndarray | None = None,
    logy: bool = False,
    dashed: Mapping[str, float] | None = None,
    each_row: bool = False,
    dashed_curves: frozenset[str] = frozenset(),
) -> plt.Figure:
    """One line per label, mean over rows of [seeds, iterations] with a min-max band;
    `each_row` also draws every row (seed) as a thin line; the curves named in
    `dashed_curves` dashed (the paper draws local sampling so); `dashed`: levels drawn as
    grey dashed horizontal lines."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=120)
    for label, values in curves.items():
        values = np.atleast_2d(values)
        xs = np.arange(1, values.shape[1] + 1) if x is None else x
        style = "--" if label in dashed_curves else "-"
        (line,) = ax.plot(xs, values.mean(axis=0), style, label=label)
        if values.shape[0] > 1 and each_row:
            for row in values:
                ax.plot(xs, row, color=line.get_color(), alpha=0.35, linewidth=0.8)
        elif values.shape[0] > 1:
            ax.fill_between(
                xs, values.min(axis=0), values.max(axis=0), alpha=0.2, color=line.get_color()
            )
    for label, level in (dashed or {}).items():
        ax.axhline(level, linestyle="--", color="gray", label=label)
    if logy:
        ax.set_yscale("log")
    ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def plot_curves(path: Path, curves: Mapping[str, np.ndarray], **options: Any) -> None:
    """`curves_figure(curves, **options)` written to path (PNG)."""
    fig = curves_figure(curves, **options)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
