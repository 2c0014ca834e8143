"""The control sweep's figure: fitness against log2 FLOPs for each body, and their mean.

In a control sweep every body is trained with every controller, so each body gives a curve of
fitness against control complexity with the body fixed. Built without pyplot, like
:mod:`morphcomp.plots.analysis`; save it with :func:`morphcomp.plots.save_figure`.
"""

from __future__ import annotations

import pandas as pd
from matplotlib import rc_context
from matplotlib.figure import Figure

from morphcomp.analysis.comparisons import controller_means
from morphcomp.errors import MorphcompError
from morphcomp.plots.analysis import STYLE

MEAN_COLOR = "#0072B2"
BODY_COLOR = "0.65"


def control_sweep_figure(frame: pd.DataFrame, outcome: str = "fitness") -> Figure:
    """One panel per task: ``outcome`` against log2 FLOPs, a thin line per body (its controllers in
    order of FLOPs) and the mean over bodies at each controller with its 95 % CI (thick, with a band).

    Args:
        frame: a dataset's runs (``Dataset.frame``), with task, body_key, controller, log2_flops and
            ``outcome``.
        outcome: the column to draw.

    Raises:
        MorphcompError: the dataset has no task with a body trained with two controllers or more.
    """
    if outcome not in frame.columns:
        raise MorphcompError(f"the dataset has no column {outcome!r} to draw; pick one with --outcome")
    data = frame.dropna(subset=[outcome])
    swept = [
        task
        for task, group in data.groupby("task", sort=False)
        if (group.groupby("body_key")["controller"].nunique() > 1).any()
    ]
    if not swept:
        raise MorphcompError(
            "no task of this dataset trains a body with more than one controller, so there is no "
            "control sweep to draw: use a study such as studies/control-sweep.toml"
        )
    means = controller_means(data[data["task"].isin(swept)], outcome)
    with rc_context(STYLE):
        figure = Figure(figsize=(4.8 * len(swept), 4.2), layout="constrained")
        axes = figure.subplots(1, len(swept), squeeze=False)[0]
        for ax, task in zip(axes, swept, strict=True):
            runs = data[data["task"] == task]
            for _, body in runs.groupby("body_key", sort=False):
                body = body.sort_values("log2_flops")
                ax.plot(body["log2_flops"], body[outcome], "-", color=BODY_COLOR, linewidth=0.7, alpha=0.8)
            task_means = means[means["task"] == task]
            ax.fill_between(
                task_means["log2_flops"],
                task_means["ci_low"],
                task_means["ci_high"],
                color=MEAN_COLOR,
                alpha=0.2,
                linewidth=0,
                label="95 % CI of the mean",
            )
            ax.plot(
                task_means["log2_flops"],
                task_means["mean"],
                "o-",
                color=MEAN_COLOR,
                linewidth=2.5,
                label="mean over bodies",
            )
            for _, point in task_means.iterrows():
                ax.annotate(point["controller"], (point["log2_flops"], point["mean"]), textcoords="offset points",
                            xytext=(0, 8), ha="center", fontsize=7, color=MEAN_COLOR)  # fmt: skip
            ax.set_title(f"{task} ({runs['body_key'].nunique()} bodies, {len(runs)} runs)")
            ax.set_xlabel("log2 FLOPs of one forward pass")
            ax.set_ylabel(outcome)
        axes[0].plot([], [], "-", color=BODY_COLOR, linewidth=0.7, label="one body")
        handles, labels = axes[0].get_legend_handles_labels()
        figure.legend(handles, labels, loc="outside lower center", ncols=3)
        figure.suptitle(f"Control sweep: {outcome} against controller size, each body fixed")
    return figure
