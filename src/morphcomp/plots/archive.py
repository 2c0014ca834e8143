"""Figures of a MAP-Elites archive: a nested heatmap of the 4-D grid, and a gallery of the bodies.

The 4-D grid of ``L`` levels per metric is drawn as an ``L²×L²`` heatmap (pyribs draws 1-D and 2-D
archives only): the outer blocks are heterogeneity (rows) × connectivity (columns), and inside each
block symmetry (rows) × actuator distribution (columns); level 0 is at the bottom left. The gallery
puts each body where its cell is in the heatmap (one body per cell), or in cell order when a cell
holds several. :func:`draw_archive_figures` writes both into an archive folder.
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path

import numpy as np

from morphcomp.bodies.map_elites import ARCHIVE_FIGURES, Archive
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.plots import MATERIAL_COLORS, MATERIAL_LABELS, save_figure

OUTER_ROW, OUTER_COL, INNER_ROW, INNER_COL = METRIC_NAMES
_SHORT = {
    "heterogeneity": "heterogeneity",
    "connectivity": "connectivity",
    "symmetry": "symmetry",
    "actuator_distribution": "actuator dist.",
}
_EMPTY_HATCH = "#c8c8c8"


def level_ranges(edges: np.ndarray) -> list[str]:
    """Text of each bin's interval on the normalised metric: ``<e1``, ``[e1, e2)``, …, ``≥e_last``."""
    edges = [float(e) for e in edges]
    if not edges:
        return ["all"]
    labels = [f"<{edges[0]:.3g}"]
    labels += [f"[{a:.3g}, {b:.3g})" for a, b in itertools.pairwise(edges)]
    labels.append(f"≥{edges[-1]:.3g}")
    return labels


def nested_position(cell: tuple[int, int, int, int], levels: int) -> tuple[int, int]:
    """(row, column) of a cell in the ``L²×L²`` nested layout, row 0 at the bottom."""
    h, c, s, a = cell
    return h * levels + s, c * levels + a


def _label_nested_axes(ax, archive: Archive, size: float) -> None:
    """Outer-metric ticks at block centres, inner-metric level ticks on the opposite sides."""
    levels = archive.config.levels
    block = size / levels
    centres = [block * (i + 0.5) for i in range(levels)]
    outer_col = level_ranges(archive.edges[OUTER_COL])
    outer_row = level_ranges(archive.edges[OUTER_ROW])
    ax.set_xticks(centres, [f"{i}: {r}" for i, r in enumerate(outer_col)])
    ax.set_yticks(centres, [f"{i}: {r}" for i, r in enumerate(outer_row)], rotation=90, va="center")
    ax.set_xlabel(f"{_SHORT[OUTER_COL]} level (outer columns)")
    ax.set_ylabel(f"{_SHORT[OUTER_ROW]} level (outer rows)")
    ax.tick_params(length=0)
    inner = block / levels
    inner_ticks = [inner * (i + 0.5) + block * b for b in range(levels) for i in range(levels)]
    inner_labels = [str(i) for _ in range(levels) for i in range(levels)]
    top = ax.secondary_xaxis("top")
    top.set_xticks(inner_ticks, inner_labels, fontsize=7)
    top.set_xlabel(
        f"{_SHORT[INNER_COL]} level (inner columns): "
        + ", ".join(f"{i} {r}" for i, r in enumerate(level_ranges(archive.edges[INNER_COL]))),
        fontsize=8,
    )
    right = ax.secondary_yaxis("right")
    right.set_yticks(inner_ticks, inner_labels, fontsize=7)
    right.set_ylabel(
        f"{_SHORT[INNER_ROW]} level (inner rows): "
        + ", ".join(f"{i} {r}" for i, r in enumerate(level_ranges(archive.edges[INNER_ROW]))),
        fontsize=8,
    )
    for b in range(1, levels):
        ax.axhline(b * block, color="black", linewidth=1.6)
        ax.axvline(b * block, color="black", linewidth=1.6)


def plot_archive(archive: Archive, path: Path, formats: tuple[str, ...] = ("png",)) -> list[Path]:
    """Draws the nested heatmap of the archive, coloured by composite complexity; empty cells hatched.

    With several bodies per cell the colour is their mean composite and the count is printed.

    Returns:
        The files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    levels = archive.config.levels
    side = levels * levels
    total = np.zeros((side, side))
    count = np.zeros((side, side), dtype=int)
    for elite in archive.elites:
        row, col = nested_position(elite.cell, levels)
        total[row, col] += elite.metrics.composite
        count[row, col] += 1
    with np.errstate(invalid="ignore"):
        composite = np.where(count > 0, total / np.maximum(count, 1), np.nan)

    # About 0.6 inch a cell, widened for few levels so the labels fit (at least 6 inches) and shrunk
    # for many so the figure stays printable (at most ~16 inches).
    inches = max(min(0.62, 16 / side), 6 / side)
    annotate = side <= 16
    figure, ax = plt.subplots(figsize=(1.0 + inches * side, 0.8 + 0.9 * inches * side), layout="constrained")
    ax.add_patch(
        Rectangle(
            (0, 0), side, side, facecolor="white", edgecolor=_EMPTY_HATCH, hatch="///", linewidth=0, zorder=0
        )
    )
    filled = composite[~np.isnan(composite)]
    vmin, vmax = (float(filled.min()), float(filled.max())) if filled.size else (0.0, 1.0)
    image = ax.imshow(
        np.ma.masked_invalid(composite),
        origin="lower",
        extent=(0, side, 0, side),
        cmap="viridis",
        vmin=vmin,
        vmax=vmax if vmax > vmin else vmin + 1e-9,
        interpolation="nearest",
        zorder=1,
    )
    norm = image.norm
    cells = [(row, col) for row in range(side) for col in range(side)] if annotate else []
    for row, col in cells:
        if count[row, col] == 0:
            ax.text(col + 0.5, row + 0.5, "empty", ha="center", va="center", fontsize=5.5, color="#888888")
            continue
        text = f"{composite[row, col]:.3f}"
        if archive.config.per_cell > 1:
            text += f"\n×{count[row, col]}"
        shade = "black" if norm(composite[row, col]) > 0.55 else "white"
        ax.text(col + 0.5, row + 0.5, text, ha="center", va="center", fontsize=6.5, color=shade)
    for k in range(side + 1):
        ax.axhline(k, color="white", linewidth=0.5)
        ax.axvline(k, color="white", linewidth=0.5)
    _label_nested_axes(ax, archive, side)
    ax.set_xlim(0, side)
    ax.set_ylim(0, side)
    figure.colorbar(image, ax=ax, shrink=0.8, pad=0.02, label="composite morphological complexity")
    ax.set_title(
        f"MAP-Elites archive {archive.config.grid[0]}x{archive.config.grid[1]}, {archive.config.bins} bins: "
        f"{archive.n_filled}/{archive.config.n_cells} cells filled, {archive.n_evaluated:,} bodies evaluated",
        fontsize=9,
    )
    written = save_figure(figure, path, formats)
    plt.close(figure)
    return written


def _material_image(grids: list[np.ndarray], origins: list[tuple[int, int]], width: int, height: int):
    """RGBA canvas (one pixel per voxel) with each grid placed with its top-left at ``origin``."""
    from matplotlib.colors import to_rgba

    palette = np.array([to_rgba(c) for c in MATERIAL_COLORS])
    canvas = np.zeros((height, width, 4))
    for grid, (x0, y0) in zip(grids, origins, strict=True):
        h, w = grid.shape
        canvas[y0 : y0 + h, x0 : x0 + w] = palette[grid]
    return canvas


def plot_gallery(archive: Archive, path: Path, formats: tuple[str, ...] = ("png",)) -> list[Path]:
    """Draws every elite as a voxel grid in EvoGym's colours, labelled with its cell.

    With one body per cell, bodies sit where their cells are in :func:`plot_archive`; otherwise they
    are laid out in cell order, labelled ``cell_slot``.

    Returns:
        The files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Patch

    levels = archive.config.levels
    height, width = archive.config.grid
    # Each body gets a slot of (height + 3) x (width + 1) voxels: its label above, a gap left and below.
    slot_w, slot_h = width + 1, height + 3
    nested = archive.config.per_cell == 1
    if nested:
        columns = rows = levels * levels
        places = []
        for elite in archive.elites:
            row, col = nested_position(elite.cell, levels)
            places.append((col, rows - 1 - row))
    else:
        columns = max(1, math.ceil(math.sqrt(len(archive.elites) * 1.3)))
        rows = max(1, math.ceil(len(archive.elites) / columns))
        places = [(i % columns, i // columns) for i in range(len(archive.elites))]
    canvas_w, canvas_h = columns * slot_w + 1, rows * slot_h
    origins = [(col * slot_w + 1, row * slot_h + 2) for col, row in places]
    grids = [np.asarray(e.body.grid) for e in archive.elites]

    scale = min(0.16 * max(1.0, 5.0 / max(height, width)), 30 / max(canvas_w, canvas_h))
    figure, ax = plt.subplots(figsize=(1.2 + canvas_w * scale, 1.4 + canvas_h * scale), layout="constrained")
    ax.imshow(
        _material_image(grids, origins, canvas_w, canvas_h),
        extent=(0, canvas_w, canvas_h, 0),
        interpolation="nearest",
    )
    # Voxel borders: light lines so black rigid voxels and neighbours of the same material read apart,
    # and a frame marking each body's H×W bounding grid.
    borders, frames = [], []
    for x0, y0 in origins:
        for r in range(height + 1):
            borders.append([(x0, y0 + r), (x0 + width, y0 + r)])
        for c in range(width + 1):
            borders.append([(x0 + c, y0), (x0 + c, y0 + height)])
        frames.append([(x0, y0), (x0 + width, y0), (x0 + width, y0 + height), (x0, y0 + height), (x0, y0)])
    ax.add_collection(LineCollection(borders, colors="#e6e6e6", linewidths=0.35))
    ax.add_collection(LineCollection(frames, colors="#9a9a9a", linewidths=0.6))
    for elite, (x0, y0) in zip(archive.elites, origins, strict=True):
        ax.text(x0 + width / 2, y0 - 0.25, elite.name, ha="center", va="bottom", fontsize=6.5)
    ax.set_xlim(0, canvas_w)
    ax.set_ylim(canvas_h, 0)
    if nested:
        # Same orientation as the heatmap: level 0 bottom left, outer blocks separated by lines.
        block_w, block_h = levels * slot_w, levels * slot_h
        for b in range(1, levels):
            ax.axvline(b * block_w + 0.5, color="black", linewidth=1.0)
            ax.axhline(b * block_h, color="black", linewidth=1.0)
        ranges_col = level_ranges(archive.edges[OUTER_COL])
        ranges_row = level_ranges(archive.edges[OUTER_ROW])
        ax.set_xticks(
            [block_w * (i + 0.5) for i in range(levels)], [f"{i}: {r}" for i, r in enumerate(ranges_col)]
        )
        ax.set_yticks(
            [canvas_h - block_h * (i + 0.5) for i in range(levels)],
            [f"{i}: {r}" for i, r in enumerate(ranges_row)],
            rotation=90,
            va="center",
        )
        ax.set_xlabel(
            f"{_SHORT[OUTER_COL]} level (outer columns); inside each block {_SHORT[INNER_COL]} level "
            "grows to the right"
        )
        ax.set_ylabel(f"{_SHORT[OUTER_ROW]} level (outer rows); inside, {_SHORT[INNER_ROW]} grows upwards")
        ax.tick_params(length=0)
    else:
        ax.set_xticks([])
        ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(nested)
    handles = [
        Patch(facecolor=color, edgecolor="#9a9a9a", label=label)
        for color, label in zip(MATERIAL_COLORS[1:], MATERIAL_LABELS[1:], strict=True)
    ]
    figure.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=8, frameon=False)
    ax.set_title(
        f"{len(archive.elites)} elites, labelled with their cell "
        f"(levels of {', '.join(_SHORT[n] for n in METRIC_NAMES)})",
        fontsize=9,
    )
    written = save_figure(figure, path, formats)
    plt.close(figure)
    return written


def draw_archive_figures(archive: Archive, folder: str | os.PathLike[str]) -> list[Path]:
    """Draws the heatmap and the gallery of ``archive`` into ``folder`` as its ``ARCHIVE_FIGURES``.

    Each file is written atomically. Passed as ``Archive.save(folder, extras=draw_archive_figures)``,
    the figures are drawn into the staged folder and appear together with the data.

    Returns:
        The files written: ``archive.png`` and ``gallery.png``.
    """
    heatmap, gallery = (Path(folder) / name for name in ARCHIVE_FIGURES)
    return [*plot_archive(archive, heatmap), *plot_gallery(archive, gallery)]
