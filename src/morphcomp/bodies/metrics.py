"""The four morphology metrics and the composite, vectorised over batches of grids.

Definitions (N = number of non-empty voxels; docs/metrics.md sets each beside the paper's formula):

* heterogeneity: ``-Σ p_i ln p_i / ln 4`` over materials 1..4, p_i = share of the N voxels; [0, 1].
* connectivity: mean degree ``2|E| / N`` of the 4-adjacency graph of non-empty voxels; raw [0, 4],
  normalised = raw / 4.
* symmetry: ``(1/(H·W)) Σ (1 − |g[r][c] − g'[r][c]| / 4)`` over all cells, g' the mirror image
  (vertical axis by default); [0, 1].
* actuator distribution: RMS distance of actuator cells from their centroid, in voxels;
  normalised by the grid's half-diagonal ``sqrt(((H−1)/2)² + ((W−1)/2)²)`` (0 for a 1×1 grid).
* composite: mean of the four normalised values.

Every function takes a batch ``(B, H, W)`` of integer grids and returns arrays of length B, so
MAP-Elites can score thousands of offspring in one call. Grids are not validated here; an empty
grid or one with no actuator gives NaN where a metric is undefined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from morphcomp.bodies.body import ACTUATORS, MATERIALS, Body
from morphcomp.errors import MorphcompError

METRIC_NAMES = ("heterogeneity", "connectivity", "symmetry", "actuator_distribution")
SymmetryAxis = Literal["vertical", "horizontal", "transpose"]
SYMMETRY_AXES: tuple[SymmetryAxis, ...] = ("vertical", "horizontal", "transpose")


class MetricError(MorphcompError, ValueError):
    """A metric asked of a grid it is not defined for (e.g. a transpose mirror of a non-square grid)."""


def _as_batch(grids: np.ndarray) -> np.ndarray:
    grids = np.asarray(grids)
    if grids.ndim == 2:
        grids = grids[None]
    if grids.ndim != 3:
        raise ValueError(f"expected grids of shape (B, H, W), got {grids.shape}")
    return grids


def heterogeneity(grids: np.ndarray) -> np.ndarray:
    """Normalised Shannon entropy of the material shares, in [0, 1]."""
    grids = _as_batch(grids)
    counts = np.stack([(grids == m).sum(axis=(1, 2)) for m in MATERIALS], axis=1).astype(float)
    n = counts.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = counts / n
        terms = np.where(p > 0, -p * np.log(np.where(p > 0, p, 1.0)), 0.0)
    entropy = terms.sum(axis=1) / math.log(len(MATERIALS))
    return np.where(n[:, 0] > 0, entropy, np.nan)


def connectivity(grids: np.ndarray) -> np.ndarray:
    """Mean degree 2|E|/N of the 4-adjacency graph of non-empty voxels, in [0, 4]."""
    filled = _as_batch(grids) != 0
    edges = (filled[:, :, 1:] & filled[:, :, :-1]).sum(axis=(1, 2)) + (
        filled[:, 1:, :] & filled[:, :-1, :]
    ).sum(axis=(1, 2))
    n = filled.sum(axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n > 0, 2.0 * edges / n, np.nan)


def mirror(grids: np.ndarray, axis: SymmetryAxis = "vertical") -> np.ndarray:
    """The mirror images used by :func:`symmetry`: left–right, top–bottom, or the transpose."""
    grids = _as_batch(grids)
    if axis == "vertical":
        return grids[:, :, ::-1]
    if axis == "horizontal":
        return grids[:, ::-1, :]
    if axis == "transpose":
        if grids.shape[1] != grids.shape[2]:
            raise MetricError(
                f"symmetry axis 'transpose' needs a square grid, got {grids.shape[1]}x{grids.shape[2]}; "
                "use axis 'vertical' or 'horizontal'"
            )
        return grids.transpose(0, 2, 1)
    raise MetricError(f"unknown symmetry axis {axis!r}: choose one of {', '.join(SYMMETRY_AXES)}")


def symmetry(grids: np.ndarray, axis: SymmetryAxis = "vertical") -> np.ndarray:
    """Mean over all H·W cells of ``1 − |g − mirror(g)| / 4``, in [0, 1]."""
    grids = _as_batch(grids).astype(np.int64)
    diff = np.abs(grids - mirror(grids, axis))
    return 1.0 - diff.mean(axis=(1, 2)) / 4.0


def actuator_distribution(grids: np.ndarray) -> np.ndarray:
    """RMS Euclidean distance of actuator cells (r, c) from their centroid, in voxel units."""
    grids = _as_batch(grids)
    height, width = grids.shape[1:]
    is_act = np.isin(grids, ACTUATORS).astype(float)
    count = is_act.sum(axis=(1, 2))
    rows = np.arange(height, dtype=float)[None, :, None]
    cols = np.arange(width, dtype=float)[None, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_r = (is_act * rows).sum(axis=(1, 2)) / count
        mean_c = (is_act * cols).sum(axis=(1, 2)) / count
        sq = (rows - mean_r[:, None, None]) ** 2 + (cols - mean_c[:, None, None]) ** 2
        variance = (is_act * sq).sum(axis=(1, 2)) / count
    return np.where(count > 0, np.sqrt(np.maximum(variance, 0.0)), np.nan)


def half_diagonal(height: int, width: int) -> float:
    """``sqrt(((H−1)/2)² + ((W−1)/2)²)``: the largest possible actuator distribution on H×W."""
    return math.hypot((height - 1) / 2, (width - 1) / 2)


def raw_metrics(grids: np.ndarray, symmetry_axis: SymmetryAxis = "vertical") -> dict[str, np.ndarray]:
    """The four raw metrics of a batch, keyed by :data:`METRIC_NAMES`."""
    grids = _as_batch(grids)
    return {
        "heterogeneity": heterogeneity(grids),
        "connectivity": connectivity(grids),
        "symmetry": symmetry(grids, symmetry_axis),
        "actuator_distribution": actuator_distribution(grids),
    }


def normalize(raw: dict[str, np.ndarray], shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """Maps raw metrics of H×W grids onto [0, 1]."""
    diag = half_diagonal(*shape)
    actuator = (
        raw["actuator_distribution"] / diag if diag > 0 else np.zeros_like(raw["actuator_distribution"])
    )
    return {
        "heterogeneity": raw["heterogeneity"],
        "connectivity": raw["connectivity"] / 4.0,
        "symmetry": raw["symmetry"],
        "actuator_distribution": actuator,
    }


def normalized_matrix(grids: np.ndarray, symmetry_axis: SymmetryAxis = "vertical") -> np.ndarray:
    """A ``(B, 4)`` array of normalised metrics, columns in :data:`METRIC_NAMES` order."""
    grids = _as_batch(grids)
    norm = normalize(raw_metrics(grids, symmetry_axis), grids.shape[1:])
    return np.stack([norm[name] for name in METRIC_NAMES], axis=1)


@dataclass(frozen=True)
class MorphologyMetrics:
    """The metrics of one body.

    Attributes:
        raw: the four raw values, keyed by metric name.
        normalized: the four values on [0, 1].
        composite: the mean of the normalised values.
    """

    raw: dict[str, float]
    normalized: dict[str, float]
    composite: float

    def to_json(self) -> dict[str, object]:
        """``{<four raw values>, "normalized": {...}, "composite": x}``, as ``morphcomp metrics --json``."""
        return {**self.raw, "normalized": dict(self.normalized), "composite": self.composite}


def compute_metrics(body: Body, symmetry_axis: SymmetryAxis = "vertical") -> MorphologyMetrics:
    """The four metrics and the composite of a validated body."""
    raw = raw_metrics(body.grid, symmetry_axis)
    norm = normalize(raw, body.shape)
    raw_values = {name: float(raw[name][0]) for name in METRIC_NAMES}
    norm_values = {name: float(norm[name][0]) for name in METRIC_NAMES}
    return MorphologyMetrics(
        raw=raw_values,
        normalized=norm_values,
        composite=float(np.mean([norm_values[name] for name in METRIC_NAMES])),
    )
