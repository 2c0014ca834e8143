"""The control sweep's figure and its table of means: values checked by hand, the figure's lines."""

from __future__ import annotations

import math

import pandas as pd
import pytest
from matplotlib.collections import PolyCollection

from morphcomp.analysis.comparisons import controller_means
from morphcomp.errors import MorphcompError
from morphcomp.plots.sweep import control_sweep_figure
from tests.cli_helpers import assert_one_line_error, morphcomp

# Three bodies x two controllers on one task, and one body x one controller on another.
RUNS = pd.DataFrame(
    [
        ("Walker-v0", "a", "8x8", 10.0, 1.0),
        ("Walker-v0", "b", "8x8", 10.5, 2.0),
        ("Walker-v0", "c", "8x8", 11.0, 3.0),
        ("Walker-v0", "a", "16x16", 12.0, 2.0),
        ("Walker-v0", "b", "16x16", 12.5, 4.0),
        ("Walker-v0", "c", "16x16", 13.0, float("nan")),
        ("ObstacleTraverser-v1", "a", "8x8", 10.0, 0.5),
    ],
    columns=["task", "body_key", "controller", "log2_flops", "fitness"],
)


def test_controller_means_are_t_intervals_over_bodies() -> None:
    means = controller_means(RUNS).set_index(["task", "controller"])
    small = means.loc[("Walker-v0", "8x8")]
    # Student's t quantiles in closed form: df 2, (2p - 1) sqrt(2 / (4 p (1 - p))); df 1, tan(pi (p - 1/2)).
    t2 = 0.95 * math.sqrt(2 / (4 * 0.975 * 0.025))
    t1 = math.tan(math.pi * 0.475)
    # mean 2, sd 1 over 3 bodies.
    assert (small["n"], small["log2_flops"], small["mean"]) == (3, 10.5, 2.0)
    assert small["ci_high"] - 2.0 == pytest.approx(t2 / math.sqrt(3), rel=1e-9)
    # The NaN run is left out: (2 + 4) / 2, sd sqrt(2) over 2 bodies.
    large = means.loc[("Walker-v0", "16x16")]
    assert (large["n"], large["mean"], large["log2_flops"]) == (2, 3.0, 12.25)  # of the runs counted
    assert large["ci_low"] == pytest.approx(3.0 - t1 * math.sqrt(2) / math.sqrt(2), rel=1e-9)
    # One body gives no interval.
    assert math.isnan(means.loc[("ObstacleTraverser-v1", "8x8")]["ci_low"])


def test_the_figure_has_a_line_per_body_and_the_mean_with_its_band() -> None:
    figure = control_sweep_figure(RUNS)
    [ax] = figure.axes  # the task without a sweep gets no panel
    body_lines = [line for line in ax.lines if line.get_linewidth() < 1 and len(line.get_xdata())]
    assert len(body_lines) == 3
    [mean_line] = [line for line in ax.lines if line.get_linewidth() > 2]
    assert list(mean_line.get_ydata()) == [2.0, 3.0]
    assert any(isinstance(c, PolyCollection) for c in ax.collections)


def test_no_sweep_is_one_clear_error() -> None:
    with pytest.raises(MorphcompError, match="more than one controller"):
        control_sweep_figure(RUNS[RUNS["controller"] == "8x8"])
    with pytest.raises(MorphcompError, match="no column 'effort'"):
        control_sweep_figure(RUNS, "effort")


def test_analyze_writes_the_sweep_figure_of_the_published_sweep(tmp_path) -> None:
    figure = tmp_path / "sweep.png"
    done = morphcomp("analyze", "results/control-sweep/runs.csv", "--sweep-figure", str(figure))
    assert done.returncode == 0, done.stderr
    assert "256x256  log2 FLOPs  17.37  n  27  mean 2.674" in done.stdout
    assert figure.stat().st_size > 10_000 and figure.with_suffix(".svg").is_file()
    assert_one_line_error(
        morphcomp("analyze", "results/reproduction/runs.csv", "--sweep-figure", str(figure)),
        "more than one controller",
    )
