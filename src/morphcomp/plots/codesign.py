"""A co-design's figures: the archive as a heatmap of best fitness over body bin × controller size,
the iso-fitness frontier, and QD-score, coverage and best fitness against env steps. Built from
plain arrays and frames without pyplot, like :mod:`morphcomp.plots.analysis`; save them with
:func:`morphcomp.plots.save_figure`."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib import rc_context
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter, MaxNLocator

from morphcomp.plots.analysis import STYLE

CURVE_QUANTITIES = (
    ("coverage", "coverage (share of cells)"),
    ("qd_score", "QD-score"),
    ("best", "best fitness"),
)


def archive_heatmap(
    fitness: np.ndarray, *, body_labels: list[str], size_labels: list[str], body_axis: str, title: str
) -> Figure:
    """Best fitness per cell: ``fitness`` is ``(body bins, sizes)`` with NaN where a cell is empty."""
    with rc_context(STYLE):
        height = max(4.0, 0.32 * len(body_labels) + 1.8)
        figure = Figure(figsize=(1.1 * len(size_labels) + 3.0, height))
        ax = figure.add_subplot()
        masked = np.ma.masked_invalid(fitness)
        image = ax.imshow(masked, aspect="auto", origin="lower", cmap="viridis")
        ax.set_xticks(range(len(size_labels)), size_labels, rotation=30, ha="right")
        ax.set_yticks(range(len(body_labels)), body_labels)
        ax.set_xlabel("controller (hidden sizes; mean log2 FLOPs of its elites)")
        ax.set_ylabel(body_axis)
        for (row, column), value in np.ndenumerate(fitness):
            if np.isfinite(value):
                ax.text(column, row, f"{value:.2f}", ha="center", va="center", fontsize=7, color="white")
        figure.colorbar(image, ax=ax, label="best fitness")
        ax.set_title(title)
        figure.tight_layout()
    return figure


def frontier_figure(frontier: pd.DataFrame, *, title: str) -> Figure:
    """For each fitness threshold, the least log2 FLOPs an elite of each composite bin needs to
    reach it (columns threshold, composite_bin, log2_flops; a bin that never reaches it is left out)."""
    with rc_context(STYLE):
        figure = Figure(figsize=(6.5, 4.0))
        ax = figure.add_subplot()
        for threshold, rows in frontier.groupby("threshold", sort=True):
            ax.plot(rows["composite_bin"], rows["log2_flops"], marker="o", label=f"fitness ≥ {threshold:.3g}")
        ax.set_xlabel("composite morphological complexity (quantile bin)")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("least log2 FLOPs reaching it")
        ax.legend(fontsize=8)
        ax.set_title(title)
        figure.tight_layout()
    return figure


def search_curves(curves: pd.DataFrame) -> Figure:
    """Coverage, QD-score and best fitness against env steps, a line per search (columns label,
    env_steps and :data:`CURVE_QUANTITIES`)."""
    with rc_context(STYLE):
        figure = Figure(figsize=(12.0, 3.6))
        axes = figure.subplots(1, len(CURVE_QUANTITIES))
        for ax, (column, label) in zip(axes, CURVE_QUANTITIES, strict=True):
            for name, rows in curves.groupby("label", sort=False):
                ax.plot(rows["env_steps"], rows[column], marker=".", drawstyle="steps-post", label=str(name))
            # Engineering notation (250k, 10M): a co-design's step counts overlap as plain integers.
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
            ax.set_xlabel("env steps")
            ax.set_ylabel(label)
        axes[0].legend(fontsize=8)
        figure.tight_layout()
    return figure
