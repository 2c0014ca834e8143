"""The budget-sensitivity figure: β1, β2 and R² of the paper's regression against training steps.

Built without pyplot, like :mod:`morphcomp.plots.analysis`; save it with
:func:`morphcomp.plots.save_figure`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib import rc_context
from matplotlib.figure import Figure

from morphcomp.analysis.budget import QUANTITIES
from morphcomp.plots.analysis import STYLE

ROW_LABELS = {
    "beta1": "β1 (composite)",
    "beta2": "β2 (control complexity)",
    "r2": "R²",
}
LINE_COLOR = "#0072B2"


def budget_sensitivity_figure(frame: pd.DataFrame) -> Figure:
    """One column per task, rows β1, β2 and R²: each estimate against training steps, with its 95 %
    interval as a band, zero as a grey line (for β), and half of the final budget as a dotted line.

    Checkpoints whose fit was refused (NaN estimate) leave a gap.

    Args:
        frame: :func:`morphcomp.analysis.budget.budget_sensitivity`'s output.
    """
    tasks = list(dict.fromkeys(frame["task"]))
    with rc_context(STYLE):
        figure = Figure(figsize=(4.6 * len(tasks), 8.4), layout="constrained")
        axes = figure.subplots(len(QUANTITIES), len(tasks), squeeze=False, sharex="col")
        for column, task in enumerate(tasks):
            rows = frame[frame["task"] == task]
            final = float(rows["timestep"].max())
            for row, quantity in enumerate(QUANTITIES):
                ax = axes[row, column]
                data = rows[rows["quantity"] == quantity].sort_values("timestep")
                steps = data["timestep"].to_numpy(float)
                ax.fill_between(
                    steps,
                    data["ci_low"].to_numpy(float),
                    data["ci_high"].to_numpy(float),
                    color=LINE_COLOR,
                    alpha=0.2,
                    linewidth=0,
                    label="95 % CI",
                )
                ax.plot(steps, data["estimate"].to_numpy(float), "o-", color=LINE_COLOR, label="estimate")
                if quantity != "r2":
                    ax.axhline(0.0, color="0.5", linewidth=0.8)
                ax.axvline(final / 2, color="0.3", linestyle=":", linewidth=1.0, label="half the budget")
                if row == 0:
                    n = data["n"].to_numpy(int)
                    runs = f"{n.min()}" if n.min() == n.max() else f"{n.min()}–{n.max()}"
                    ax.set_title(f"{task} (N = {runs})")
                if column == 0:
                    ax.set_ylabel(ROW_LABELS[quantity])
                if row == len(QUANTITIES) - 1:
                    ax.set_xlabel("training steps")
                ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
                if np.isnan(data["estimate"].to_numpy(float)).all():
                    ax.text(0.5, 0.5, "not estimated", transform=ax.transAxes, ha="center", color="0.4")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        figure.legend(handles, labels, loc="outside lower center", ncols=3)
        figure.suptitle("Budget sensitivity: the paper's regression refitted at each checkpoint")
    return figure
