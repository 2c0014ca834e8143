"""Analysis figures: each is drawn, saved as PNG and SVG, is not blank, and shows what it claims."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.contour import ContourSet
from PIL import Image

from morphcomp.analysis.regression import analyze, fit_ols
from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset.validated import LEVEL_COLUMNS, prepare_dataset
from morphcomp.plots import MATERIAL_COLORS, save_figure
from morphcomp.plots.analysis import body_figure, learning_curves_figure, sensitivity_figure, tradeoff_figure
from tests.analysis_helpers import synthetic_study


@pytest.fixture(scope="module")
def study():
    runs, curves = synthetic_study(n_bodies=40, controllers=((32, 32), (256, 256)))
    dataset = prepare_dataset(runs, source="test")
    return dataset, analyze(dataset), curves


def assert_saved_and_not_blank(figure, path: Path) -> np.ndarray:
    """Saves PNG and SVG; both are readable, and the PNG has real content (not one flat colour)."""
    png, svg = save_figure(figure, path, formats=("png", "svg"))
    assert ET.parse(svg).getroot().tag.endswith("svg")
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=float)
    assert min(pixels.shape[:2]) >= 200
    assert pixels.std() > 20, "the figure is nearly one colour"
    assert (pixels.min(axis=2) < 200).mean() > 0.05, "almost nothing is drawn"
    return pixels


def test_a_figure_drawn_twice_is_the_same_file(tmp_path, study) -> None:
    """No date and no random ids: a republished figure changes only where its data does."""
    dataset, analysis, _ = study
    files = []
    for name in ("a", "b"):
        figure = tradeoff_figure(
            dataset.task_frame("Walker-v0"), analysis.regression["Walker-v0"], task="Walker-v0"
        )
        files.append(
            [
                p.read_bytes()
                for p in save_figure(figure, tmp_path / f"{name}.png", formats=("png", "svg", "pdf"))
            ]
        )
    assert files[0] == files[1]


def test_tradeoff_scatter_over_the_fitted_plane_shares_one_colour_scale(tmp_path, study) -> None:
    dataset, analysis, _ = study
    task = "Walker-v0"
    frame, fit = dataset.task_frame(task), analysis.regression[task]
    figure = tradeoff_figure(frame, fit, task=task)
    ax, colorbar_ax = figure.axes[:2]
    contours = [c for c in ax.collections if isinstance(c, ContourSet)]
    (points,) = [c for c in ax.collections if isinstance(c, PathCollection) and not isinstance(c, ContourSet)]
    assert len(contours) == 2  # the filled plane and its iso-fitness lines
    np.testing.assert_array_equal(points.get_array(), frame["fitness"].to_numpy())
    np.testing.assert_array_equal(points.get_offsets(), frame[["composite", "log2_flops"]].to_numpy())
    assert contours[0].norm.vmin == points.norm.vmin and contours[0].norm.vmax == points.norm.vmax
    # The colour scale covers both the runs and the plane over the plotted range.
    corners = fit.predict(
        {
            "composite": np.array(ax.get_xlim())[[0, 0, 1, 1]],
            "log2_flops": np.array(ax.get_ylim())[[0, 1, 0, 1]],
        }
    )
    assert points.norm.vmin <= min(frame["fitness"].min(), corners.min()) + 1e-9
    assert points.norm.vmax >= max(frame["fitness"].max(), corners.max()) - 1e-9
    assert "fitness" in colorbar_ax.get_ylabel()
    assert "composite" in ax.get_xlabel() and "FLOPs" in ax.get_ylabel()
    assert "R² = " in ax.get_title() and "N = 80" in ax.get_title()
    pixels = assert_saved_and_not_blank(figure, tmp_path / "tradeoff.png")
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 200  # a filled, graded plane, not lines only


def test_tradeoff_without_a_fit_shows_the_points_and_the_reason(tmp_path, study) -> None:
    dataset, _, _ = study
    frame = dataset.task_frame("Walker-v0").assign(log2_flops=17.0)
    fit = fit_ols(frame, "fitness", ("composite", "log2_flops"))
    assert not fit.ok
    figure = tradeoff_figure(frame, fit, task="Walker-v0")
    assert not [c for c in figure.axes[0].collections if isinstance(c, ContourSet)]
    assert "no fitted plane: log2_flops is constant" in figure.axes[0].get_title()
    assert_saved_and_not_blank(figure, tmp_path / "no-plane.png")


def test_sensitivity_box_plots_per_metric_and_level(tmp_path, study) -> None:
    dataset, _, _ = study
    frame = dataset.task_frame("ObstacleTraverser-v1")
    figure = sensitivity_figure(frame, task="ObstacleTraverser-v1")
    left, right = figure.axes[:2]
    assert "FLOPs" in left.get_ylabel() and "fitness" in right.get_ylabel()
    for ax in (left, right):
        counts = [int(t.get_text()[2:]) for t in ax.texts if t.get_text().startswith("n=")]
        expected = [int((frame[c] == level).sum()) for c in LEVEL_COLUMNS for level in (0, 1, 2)]
        assert counts == expected
        assert len(ax.patches) == sum(1 for n in expected if n)  # one box per non-empty level
        dashed = [line for line in ax.lines if line.get_linestyle() == "--"]
        assert len(dashed) == len(METRIC_NAMES) - 1
    names = [t.get_text() for t in left.child_axes[0].get_xticklabels()]
    assert names == ["heterogeneity", "connectivity", "symmetry", "actuator distribution"]
    assert_saved_and_not_blank(figure, tmp_path / "sensitivity.png")


def test_sensitivity_marks_an_empty_level(tmp_path, study) -> None:
    dataset, _, _ = study
    frame = dataset.task_frame("Walker-v0")
    frame = frame[frame["symmetry_level"] != 0]
    figure = sensitivity_figure(frame, task="Walker-v0")
    assert "n=0" in [t.get_text() for t in figure.axes[0].texts]
    assert_saved_and_not_blank(figure, tmp_path / "sensitivity-gap.png")


def test_learning_curves_one_panel_per_task_with_medians(tmp_path, study) -> None:
    _, _, curves = study
    figure = learning_curves_figure(curves)
    panels = [ax for ax in figure.axes if ax.get_visible()]
    assert [ax.get_title() for ax in panels] == [
        "Walker-v0 (80 runs)",
        "BidirectionalWalker-v0 (80 runs)",
        "ObstacleTraverser-v1 (80 runs)",
    ]
    walker = curves[curves["task"] == "Walker-v0"]
    runs = [c for c in panels[0].collections if isinstance(c, LineCollection)]
    assert [len(c.get_segments()) for c in runs] == [40, 40]  # every run, per controller
    first = walker[walker["run_key"] == walker["run_key"].iloc[0]]
    assert any(
        np.array_equal(seg, first[["timestep", "mean_return"]].to_numpy(float))
        for seg in runs[0].get_segments()
    )
    medians = {line.get_label(): line for line in panels[0].lines}
    assert set(medians) == {"32x32", "256x256"}
    expected = walker[walker["controller"] == "256x256"].groupby("timestep")["mean_return"].median()
    np.testing.assert_allclose(medians["256x256"].get_ydata(), expected.to_numpy())
    assert panels[0].get_xlabel() == "environment steps"
    (legend,) = figure.legends
    assert [t.get_text() for t in legend.get_texts()] == [
        "32x32 (thin: each run; bold: median)",
        "256x256 (thin: each run; bold: median)",
    ]
    assert_saved_and_not_blank(figure, tmp_path / "curves.png")


def test_body_figure_uses_evogym_colours(tmp_path) -> None:
    body = Body.from_text("0342/1234/0330")
    png = save_figure(body_figure(body.grid, title="a body"), tmp_path / "body.png")[0]
    pixels = np.asarray(Image.open(png).convert("RGB"))
    colours = {tuple(int(c[i : i + 2], 16) for i in (1, 3, 5)) for c in MATERIAL_COLORS}
    found = {tuple(p) for p in pixels.reshape(-1, 3)} & colours
    assert found == colours  # every material of this body, and empty, is drawn in EvoGym's colour
