"""Archive figures: the nested layout, interval labels, voxel colours, and readable PNG files."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from PIL import Image

from morphcomp.bodies.map_elites import Archive, MapElitesConfig, run_map_elites
from morphcomp.plots import MATERIAL_COLORS
from morphcomp.plots.archive import (
    _material_image,
    draw_archive_figures,
    level_ranges,
    nested_position,
    plot_archive,
    plot_gallery,
)


@pytest.fixture(scope="module")
def archive():
    return run_map_elites(MapElitesConfig(generations=200, reference=1000), progress=False)


def test_level_ranges_name_each_interval() -> None:
    assert level_ranges(np.array([0.25, 0.5])) == ["<0.25", "[0.25, 0.5)", "≥0.5"]
    assert level_ranges(np.array([0.123456])) == ["<0.123", "≥0.123"]
    assert level_ranges(np.array([])) == ["all"]


@pytest.mark.parametrize("levels", [1, 2, 3, 4])
def test_nested_layout_puts_every_cell_in_its_own_square(levels: int) -> None:
    cells = list(itertools.product(range(levels), repeat=4))
    positions = {nested_position(cell, levels) for cell in cells}
    side = levels * levels
    assert positions == set(itertools.product(range(side), range(side)))
    # Outer block = (heterogeneity, connectivity); position inside it = (symmetry, actuator distribution).
    for h, c, s, a in cells:
        row, col = nested_position((h, c, s, a), levels)
        assert (row // levels, col // levels, row % levels, col % levels) == (h, c, s, a)


def test_voxels_are_drawn_in_evogym_colours() -> None:
    grid = np.array([[0, 1, 2], [3, 4, 0]])
    canvas = _material_image([grid], [(1, 2)], width=5, height=5)
    palette = np.array([to_rgba(c) for c in MATERIAL_COLORS])
    assert np.array_equal(canvas[2:4, 1:4], palette[grid])
    outside = np.ones((5, 5), dtype=bool)
    outside[2:4, 1:4] = False
    assert (canvas[outside][:, 3] == 0).all()  # transparent around the body


def _grey_pixels(path) -> int:
    """Pixels of the light grey of the empty-cell hatching (r = g = b, between 150 and 235)."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    grey = (np.ptp(rgb, axis=2) <= 6) & (rgb[..., 0] > 150) & (rgb[..., 0] < 235)
    return int(grey.sum())


def test_heatmap_shows_empty_cells_as_empty(tmp_path, archive) -> None:
    full = plot_archive(archive, tmp_path / "full.png")[0]
    half = dataclasses.replace(archive, elites=archive.elites[::2])
    sparse = plot_archive(half, tmp_path / "sparse.png")[0]
    empty = plot_archive(dataclasses.replace(archive, elites=[]), tmp_path / "empty.png")[0]
    for path in (full, sparse, empty):
        with Image.open(path) as image:
            assert image.format == "PNG" and image.width > 800 and image.height > 700
    assert _grey_pixels(full) < _grey_pixels(sparse) < _grey_pixels(empty)


def test_gallery_in_both_layouts(tmp_path, archive) -> None:
    nested = plot_gallery(archive, tmp_path / "gallery.png")[0]
    several = dataclasses.replace(archive, config=dataclasses.replace(archive.config, per_cell=2))
    flat = plot_gallery(several, tmp_path / "flat.png", formats=("png", "svg"))
    assert [p.suffix for p in flat] == [".png", ".svg"]
    for path in (nested, flat[0]):
        with Image.open(path) as image:
            assert image.format == "PNG" and image.width > 800


def test_archive_figures_are_drawn_into_a_saved_folder(tmp_path, archive) -> None:
    out = archive.save(tmp_path / "bodies", extras=draw_archive_figures)
    assert sorted(p.name for p in out.iterdir()) == ["archive.json", "archive.png", "bodies", "gallery.png"]
    # Redrawn into the published folder, each figure is replaced in place.
    written = draw_archive_figures(Archive.load(out), out)
    assert written == [out / "archive.png", out / "gallery.png"]
    for path in written:
        with Image.open(path) as image:
            assert image.format == "PNG"
    assert sorted(p.name for p in out.iterdir()) == ["archive.json", "archive.png", "bodies", "gallery.png"]
