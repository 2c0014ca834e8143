"""Figures of the analysis: the trade-off scatter over its fitted plane, the sensitivity box plots,
learning curves, the fitness-cost Pareto fronts and robustness against complexity (outcomes beyond
fitness, docs/outcomes.md), and a body drawn in EvoGym's colours.

Each function returns a matplotlib :class:`~matplotlib.figure.Figure` built without pyplot (no global
state, nothing to close); save it with :func:`morphcomp.plots.save_figure`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pandas as pd
from matplotlib import rc_context
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from morphcomp.analysis.ols import OlsFit
from morphcomp.analysis.regression import pareto_front
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset.validated import LEVEL_COLUMNS
from morphcomp.plots import MATERIAL_COLORS

STYLE = {
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "xtick.labelsize": 10,
    "ytick.labelsize": 10,
    "legend.fontsize": 9,
    "axes.spines.top": False,
    "axes.spines.right": False,
}
FITNESS_LABEL = "fitness (best mean evaluation return)"
X1_LABEL = "composite morphological complexity $x_1$\n(mean of the 4 normalised metrics, 0–1)"
X2_LABELS = {
    "log2_flops": "control complexity $x_2$ (log$_2$ FLOPs per actor forward pass)",
    "flops": "control complexity $x_2$ (FLOPs per actor forward pass)",
}
METRIC_LABELS = {
    "heterogeneity": "heterogeneity",
    "connectivity": "connectivity",
    "symmetry": "symmetry",
    "actuator_distribution": "actuator distribution",
}
# Colour-blind-safe (Okabe–Ito) colours for the four metrics.
METRIC_COLORS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7")
CMAP = "viridis"


@contextmanager
def _style() -> Iterator[None]:
    with rc_context(STYLE):
        yield


def _padded(values: np.ndarray, fraction: float = 0.06) -> tuple[float, float]:
    lo, hi = float(np.min(values)), float(np.max(values))
    pad = (hi - lo) * fraction if hi > lo else max(0.5, abs(lo) * 0.05)
    return lo - pad, hi + pad


def tradeoff_figure(frame: pd.DataFrame, fit: OlsFit, *, task: str, x2: str = "log2_flops") -> Figure:
    """Composite (x) against control complexity (y), coloured by fitness, over the fitted plane.

    The plane (or, with an interaction term, the fitted surface) is a filled contour on the same
    colour scale as the points, banded over the plane's own range, with white lines of equal
    predicted fitness; one colour bar serves both. Where the
    fit was refused the points are drawn alone, with the reason.

    Args:
        frame: the task's runs (``composite``, ``x2`` and ``fitness`` columns).
        fit: the task's regression (:func:`morphcomp.analysis.regression.regress`).
        task: the task name, for the title.
        x2: the control-complexity column the fit used.
    """
    x = frame["composite"].to_numpy(float)
    y = frame[x2].to_numpy(float)
    fitness = frame["fitness"].to_numpy(float)
    with _style():
        figure = Figure(figsize=(7.2, 5.6), layout="constrained")
        ax = figure.add_subplot()
        x_range, y_range = _padded(x), _padded(y)
        vmin, vmax = float(fitness.min()), float(fitness.max())
        if fit.ok:
            gx, gy = np.meshgrid(np.linspace(*x_range, 160), np.linspace(*y_range, 160))
            plane = fit.predict({"composite": gx, x2: gy})
            vmin, vmax = min(vmin, float(plane.min())), max(vmax, float(plane.max()))
        if vmax <= vmin:
            vmin, vmax = vmin - 0.5, vmax + 0.5
        norm = Normalize(vmin=vmin, vmax=vmax)
        if fit.ok:
            # Bands over the plane's own range (a weak plane still shows its direction), coloured on
            # the shared scale.
            low, high = float(plane.min()), float(plane.max())
            levels = (
                MaxNLocator(nbins=12).tick_values(low, high)
                if high > low
                else np.array([low - 0.5, low + 0.5])
            )
            ax.contourf(gx, gy, plane, levels=levels, cmap=CMAP, norm=norm, extend="both")
            ax.contour(
                gx,
                gy,
                plane,
                levels=levels[1:-1],
                colors="white",
                linewidths=0.7,
                linestyles="solid",
                alpha=0.8,
            )
            params = fit.params or ()
            equation = " + ".join(
                [f"{params[0]:.3g}"]
                + [f"{b:.3g}·{_short(term, x2)}" for b, term in zip(params[1:], fit.terms[1:], strict=True)]
            ).replace("+ -", "− ")
            r2 = "undefined" if fit.r2 is None else f"{fit.r2:.3f}"
            subtitle = f"fitted plane: fitness = {equation}   (R² = {r2}, N = {fit.n})"
        else:
            subtitle = "no fitted plane: " + _wrap(fit.warnings[0] if fit.warnings else "fit refused", 80)
        points = ax.scatter(
            x, y, c=fitness, cmap=CMAP, norm=norm, s=30, edgecolors="black", linewidths=0.5, zorder=3
        )
        figure.colorbar(points, ax=ax, label=FITNESS_LABEL, extend="both" if fit.ok else "neither")
        ax.set_xlim(*x_range)
        ax.set_ylim(*y_range)
        ax.set_xlabel(X1_LABEL)
        ax.set_ylabel(X2_LABELS.get(x2, x2))
        ax.set_title(f"{task}: morphology–control trade-off\n{subtitle}", fontsize=11)
    return figure


def _short(term: str, x2: str) -> str:
    names = {"composite": "x₁", x2: "x₂"}
    return "·".join(names.get(part, part) for part in term.split(":"))


def _wrap(text: str, width: int) -> str:
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return "\n".join([*lines, line])


def sensitivity_figure(frame: pd.DataFrame, *, task: str, outcome: str = "fitness") -> Figure:
    """Box plots of log2 FLOPs (left) and the outcome (right) per level of each metric, for one task.

    The four metrics are groups of boxes, one box per level (the MAP-Elites bin, or a derived
    tertile), each metric in its own colour, with dashed lines between the metrics; the number of
    runs is written above each box (a level with no run has no box and "n=0").

    Args:
        frame: the task's runs, with ``log2_flops``, ``outcome`` and the four ``*_level`` columns.
        task: the task name, for the title.
        outcome: the column on the right: fitness (the default) or another outcome.
    """
    levels = sorted({int(v) for column in LEVEL_COLUMNS for v in frame[column].unique()} | {0, 1, 2})
    group = len(levels) + 1
    panels = (
        ("log2_flops", "control complexity (log$_2$ FLOPs)"),
        (outcome, FITNESS_LABEL if outcome == "fitness" else outcome),
    )
    with _style():
        figure = Figure(figsize=(13.5, 5.0), layout="constrained")
        axes = figure.subplots(1, 2)
        for ax, (column, label) in zip(axes, panels, strict=True):
            for i, level_column in enumerate(LEVEL_COLUMNS):
                positions, data = [], []
                for j, level in enumerate(levels):
                    values = frame.loc[frame[level_column] == level, column].to_numpy(float)
                    if len(values):
                        positions.append(i * group + j)
                        data.append(values)
                    ax.text(
                        i * group + j,
                        1.0,
                        f"n={len(values)}",
                        ha="center",
                        va="bottom",
                        fontsize=8,
                        color="#555555",
                        transform=ax.get_xaxis_transform(),
                    )
                if data:
                    ax.boxplot(
                        data,
                        positions=positions,
                        widths=0.65,
                        patch_artist=True,
                        boxprops={"facecolor": METRIC_COLORS[i], "alpha": 0.75},
                        medianprops={"color": "black", "linewidth": 1.5},
                        flierprops={"markersize": 3, "markerfacecolor": METRIC_COLORS[i]},
                    )
                if i:
                    ax.axvline(i * group - 1, color="grey", linestyle="--", linewidth=1)
            ticks = [i * group + j for i in range(len(METRIC_NAMES)) for j in range(len(levels))]
            ax.set_xticks(ticks, [str(level) for _ in METRIC_NAMES for level in levels])
            ax.set_xlim(-0.8, len(METRIC_NAMES) * group - 1.2)
            # The metric names sit on a second axis below the level numbers, each in its metric's colour.
            names = ax.secondary_xaxis("bottom")
            names.spines["bottom"].set_visible(False)
            names.tick_params(length=0, pad=20)
            names.set_xticks(
                [i * group + (len(levels) - 1) / 2 for i in range(len(METRIC_NAMES))],
                [METRIC_LABELS[m] for m in METRIC_NAMES],
            )
            for text, color in zip(names.get_xticklabels(), METRIC_COLORS, strict=True):
                text.set_color(color)
                text.set_fontweight("bold")
            names.set_xlabel("metric level (0 = lowest) under each morphology metric")
            ax.set_ylabel(label)
        axes[0].set_title("control complexity by metric level", pad=16)
        axes[1].set_title(f"{outcome} by metric level", pad=16)
        figure.suptitle(f"{task}: sensitivity to each morphology metric (N = {len(frame)} runs)")
    return figure


def _controller_order(controllers: pd.Series) -> list[str]:
    """Controllers (hidden sizes as text, e.g. ``64x64``) from smallest to largest."""

    def size(text: str) -> tuple[int, str]:
        try:
            return int(np.prod([int(part) for part in str(text).split("x")])), str(text)
        except ValueError:
            return 0, str(text)

    return sorted({str(c) for c in controllers}, key=size)


def learning_curves_figure(curves: pd.DataFrame, *, tasks: list[str] | None = None) -> Figure:
    """Evaluation return against environment steps of every run, one panel per task.

    Each run is a thin line coloured by its controller (one line collection per controller); the
    bold line of the same colour is the median over that controller's runs at each evaluation step.
    One legend below the panels names the controllers.

    Args:
        curves: ``run_key``, ``task``, ``controller``, ``timestep`` and ``mean_return`` columns, one row
            per evaluation.
        tasks: the panels' order (default: order of first appearance).
    """
    tasks = tasks or list(dict.fromkeys(curves["task"]))
    controllers = _controller_order(curves["controller"])
    colors = dict(zip(controllers, _palette(len(controllers)), strict=True))
    columns = min(3, len(tasks))
    rows = -(-len(tasks) // columns)
    with _style():
        figure = Figure(figsize=(5.2 * columns, 4.0 * rows + 0.6), layout="constrained")
        axes = np.atleast_1d(figure.subplots(rows, columns, squeeze=False)).ravel()
        handles = {}
        for ax, task in zip(axes, tasks, strict=False):
            task_curves = curves[curves["task"] == task]
            for controller in controllers:
                runs = task_curves[task_curves["controller"].astype(str) == controller]
                if runs.empty:
                    continue
                segments = [
                    run.sort_values("timestep")[["timestep", "mean_return"]].to_numpy(float)
                    for _, run in runs.groupby("run_key")
                ]
                ax.add_collection(
                    LineCollection(segments, colors=colors[controller], alpha=0.18, linewidths=0.7)
                )
                median = runs.groupby("timestep")["mean_return"].median()
                (handles[controller],) = ax.plot(
                    median.index, median.to_numpy(), color=colors[controller], lw=2.4, label=controller
                )
            ax.autoscale_view()
            ax.set_title(f"{task} ({task_curves['run_key'].nunique()} runs)")
            ax.set_xlabel("environment steps")
            ax.set_ylabel("mean evaluation return")
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        for ax in axes[len(tasks) :]:
            ax.set_visible(False)
        figure.legend(
            [handles[c] for c in controllers if c in handles],
            [f"{c} (thin: each run; bold: median)" for c in controllers if c in handles],
            title="controller hidden sizes",
            loc="outside lower center",
            ncols=min(4, len(handles)) or 1,
        )
        figure.suptitle("Learning curves of all runs")
    return figure


COST_LABELS = {
    "cost_of_transport": "cost of transport (work / (m g d), dimensionless)",
    "effort": "actuation effort (Σ |a − 1| per episode)",
    "control_energy": "control energy (FLOPs per episode)",
}
COMPLEXITY_LABELS = {"composite": X1_LABEL, "log2_flops": X2_LABELS["log2_flops"]}


def pareto_figure(frame: pd.DataFrame, *, task: str, costs: list[str]) -> Figure:
    """Fitness against each cost, one panel per cost, every run a point coloured by its controller,
    and the fitness-cost Pareto front (:func:`morphcomp.analysis.regression.pareto_front`) as a step line.

    Args:
        frame: the task's runs (``fitness``, ``controller`` and the ``costs`` columns).
        task: the task name, for the title.
        costs: the cost columns, each with at least one value.
    """
    controllers = _controller_order(frame["controller"])
    colors = dict(zip(controllers, _palette(len(controllers)), strict=True))
    with _style():
        figure = Figure(figsize=(5.0 * len(costs), 4.4), layout="constrained")
        axes = np.atleast_1d(figure.subplots(1, len(costs), squeeze=False)).ravel()
        for ax, cost in zip(axes, costs, strict=True):
            runs = frame[frame[cost].notna()]
            for controller in controllers:
                mine = runs[runs["controller"].astype(str) == controller]
                ax.scatter(mine[cost], mine["fitness"], s=30, color=colors[controller], edgecolors="black",
                           linewidths=0.5, label=controller, zorder=3)  # fmt: skip
            front = pareto_front(runs, cost=cost)
            ax.step(front[cost], front["fitness"], where="post", color="black", lw=1.4, zorder=2,
                    label="Pareto front")  # fmt: skip
            undefined = len(frame) - len(runs)
            ax.set_title(f"{len(front)} of {len(runs)} runs on the front"
                         + (f" ({undefined} undefined)" if undefined else ""), fontsize=10)  # fmt: skip
            ax.set_xlabel(COST_LABELS.get(cost, cost))
            ax.set_ylabel(FITNESS_LABEL)
        axes[0].legend(title="controller", loc="best")
        figure.suptitle(f"{task}: fitness against cost (higher and further left is better)")
    return figure


def robustness_figure(frame: pd.DataFrame, *, task: str, columns: list[str]) -> Figure:
    """Each robustness ratio against composite morphological and against control complexity: one
    row of panels per perturbation, every run a point coloured by its controller.

    Args:
        frame: the task's runs (``composite``, ``log2_flops``, ``controller`` and ``columns``).
        task: the task name, for the title.
        columns: robustness ratio columns (``robustness_<perturbation>``).
    """
    controllers = _controller_order(frame["controller"])
    colors = dict(zip(controllers, _palette(len(controllers)), strict=True))
    with _style():
        figure = Figure(figsize=(10.0, 2.6 * len(columns) + 0.8), layout="constrained")
        axes = figure.subplots(len(columns), 2, squeeze=False)
        for row, column in zip(axes, columns, strict=True):
            runs = frame[frame[column].notna()]
            for ax, complexity in zip(row, COMPLEXITY_LABELS, strict=True):
                for controller in controllers:
                    mine = runs[runs["controller"].astype(str) == controller]
                    ax.scatter(mine[complexity], mine[column], s=24, color=colors[controller],
                               edgecolors="black", linewidths=0.4, label=controller)  # fmt: skip
                ax.axhline(1.0, color="grey", lw=0.8, ls="--")
                ax.set_ylabel(f"{column.removeprefix('robustness_')}\n(fraction of return kept)")
                if not len(runs):
                    ax.text(0.5, 0.5, "undefined for every run", transform=ax.transAxes, ha="center")
        for ax, complexity in zip(axes[-1], COMPLEXITY_LABELS, strict=True):
            ax.set_xlabel(COMPLEXITY_LABELS[complexity])
        axes[0][0].legend(title="controller", loc="best", fontsize=8)
        figure.suptitle(f"{task}: robustness against morphological (left) and control (right) complexity")
    return figure


def _palette(count: int) -> list[str]:
    base = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#F0E442"]
    return [base[i % len(base)] for i in range(count)]


def body_figure(grid: np.ndarray, *, title: str = "") -> Figure:
    """A body grid in EvoGym's material colours (row 0 at the top), with voxel outlines."""
    grid = np.asarray(grid)
    height, width = grid.shape
    with _style():
        figure = Figure(figsize=(0.45 * width + 0.6, 0.45 * height + 0.7), layout="constrained")
        ax = figure.add_subplot()
        ax.imshow(grid, cmap=ListedColormap(MATERIAL_COLORS), vmin=-0.5, vmax=4.5, interpolation="nearest")
        ax.set_xticks(np.arange(-0.5, width), minor=True)
        ax.set_yticks(np.arange(-0.5, height), minor=True)
        ax.grid(which="minor", color="#888888", linewidth=0.6)
        ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
        for spine in ax.spines.values():
            spine.set_visible(True)
        if title:
            ax.set_title(title, fontsize=10)
    return figure
