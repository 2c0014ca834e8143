"""The four metrics: hand-computed values, an independent loop-based reference, and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import METRIC_NAMES, compute_metrics, normalized_matrix, raw_metrics
from tests.conftest import valid_grids

LOG4 = math.log(4)
H_20_20_40_20 = -(3 * 0.2 * math.log(0.2) + 0.4 * math.log(0.4)) / LOG4  # shares .2 .2 .4 .2
H_20_60_20 = -(2 * 0.2 * math.log(0.2) + 0.6 * math.log(0.6)) / LOG4  # shares .2 .6 .2

# (grid, raw values, normalised values), worked out by hand in the comments.
HAND_COMPUTED = {
    # One voxel: one material, no edges, its own mirror, one actuator at distance 0.
    # The half-diagonal of a 1x1 grid is 0, so normalised actuator distribution is defined as 0.
    "1x1": ([[3]], (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 1.0, 0.0)),
    # A row 1 2 3 4 3: 4 edges among 5 voxels; mirror 3 4 3 2 1 differs by 2,2,0,2,2 (mean 1.6);
    # actuators at columns 2,3,4 -> centroid 3, squared distances 1,0,1; half-diagonal 2.
    "1x5": (
        [[1, 2, 3, 4, 3]],
        (H_20_20_40_20, 1.6, 1 - 1.6 / 4, math.sqrt(2 / 3)),
        (H_20_20_40_20, 0.4, 0.6, math.sqrt(2 / 3) / 2),
    ),
    # 25 actuators of one kind: 40 edges; actuator rows and columns each have variance 2.
    "5x5 full": (
        [[3] * 5] * 5,
        (0.0, 80 / 25, 1.0, 2.0),
        (0.0, 0.8, 1.0, 2.0 / math.sqrt(8)),
    ),
    # 1 3 0 / 2 4 4: edges 1-3, 2-4, 4-4, 1-2, 3-4; mirror diffs 1,0,1 and 2,0,2 (mean 1);
    # actuators (0,1),(1,1),(1,2), centroid (2/3, 4/3), mean squared distance 4/9.
    "2x3 non-square": (
        [[1, 3, 0], [2, 4, 4]],
        (H_20_20_40_20, 2.0, 0.75, 2 / 3),
        (H_20_20_40_20, 0.5, 0.75, (2 / 3) / math.sqrt(1.25)),
    ),
    # A plus: centre joined to 4 arms; every row is a palindrome; actuators (0,1),(1,0),(1,1),(1,2),
    # centroid (3/4, 1), squared distances 9/16, 17/16, 1/16, 17/16 -> mean 11/16.
    "3x3 plus": (
        [[0, 4, 0], [3, 3, 3], [0, 1, 0]],
        (H_20_60_20, 1.6, 1.0, math.sqrt(11 / 16)),
        (H_20_60_20, 0.4, 1.0, math.sqrt(11 / 16) / math.sqrt(2)),
    ),
    # All four materials once: entropy ln4/ln4 = 1; a 2x2 block has 4 edges; every mirror pair
    # differs by 1; actuators (1,0),(1,1) are 0.5 from their centroid.
    "2x2 all materials": (
        [[1, 2], [3, 4]],
        (1.0, 2.0, 0.75, 0.5),
        (1.0, 0.5, 0.75, 0.5 / math.sqrt(0.5)),
    ),
}


# A U, 3 3 3 / 3 0 3 / 4 0 4: seven actuators (five H, two V), 6 edges, mirror-symmetric.


def _u_shape_expected() -> tuple[tuple[float, ...], tuple[float, ...]]:
    cells = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 2)]
    shares = np.array([5, 2]) / 7  # five H_ACT, two V_ACT
    het = float(-(shares * np.log(shares)).sum() / LOG4)
    mean_r = sum(r for r, _ in cells) / 7
    mean_c = sum(c for _, c in cells) / 7
    spread = math.sqrt(sum((r - mean_r) ** 2 + (c - mean_c) ** 2 for r, c in cells) / 7)
    return (het, 12 / 7, 1.0, spread), (het, 3 / 7, 1.0, spread / math.sqrt(2))


HAND_COMPUTED["3x3 U"] = ([[3, 3, 3], [3, 0, 3], [4, 0, 4]], *_u_shape_expected())


@pytest.mark.parametrize("name", HAND_COMPUTED)
def test_hand_computed_values(name: str) -> None:
    grid, raw, norm = HAND_COMPUTED[name]
    metrics = compute_metrics(Body.from_grid(grid))
    for metric, expected in zip(METRIC_NAMES, raw, strict=True):
        assert metrics.raw[metric] == pytest.approx(expected, abs=1e-12), metric
    for metric, expected in zip(METRIC_NAMES, norm, strict=True):
        assert metrics.normalized[metric] == pytest.approx(expected, abs=1e-12), metric
    assert metrics.composite == pytest.approx(sum(norm) / 4, abs=1e-12)


def test_other_symmetry_axes() -> None:
    plus = Body.from_grid([[0, 4, 0], [3, 3, 3], [0, 1, 0]])
    # Transpose: diffs |4-3|, |3-4|, |3-1|, |1-3| = 6 over 9 cells; top-bottom: |4-1| twice = 6.
    assert compute_metrics(plus, "transpose").raw["symmetry"] == pytest.approx(1 - 6 / 9 / 4)
    assert compute_metrics(plus, "horizontal").raw["symmetry"] == pytest.approx(1 - 6 / 9 / 4)
    row = Body.from_grid([[1, 2, 3, 4, 3]])
    assert compute_metrics(row, "horizontal").raw["symmetry"] == 1.0
    with pytest.raises(ValueError, match="needs a square grid"):
        compute_metrics(row, "transpose")


def reference_metrics(grid: np.ndarray) -> tuple[float, float, float, float]:
    """The definitions written as plain loops over cells, independent of the vectorised code."""
    height, width = grid.shape
    cells = [(r, c) for r in range(height) for c in range(width) if grid[r, c] != 0]
    n = len(cells)
    het = 0.0
    for material in (1, 2, 3, 4):
        p = sum(1 for r, c in cells if grid[r, c] == material) / n
        if p > 0:
            het -= p * math.log(p) / math.log(4)
    degree_sum = 0
    for r, c in cells:
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < height and 0 <= cc < width and grid[rr, cc] != 0:
                degree_sum += 1
    conn = degree_sum / n
    sym = sum(
        1 - abs(int(grid[r, c]) - int(grid[r, width - 1 - c])) / 4
        for r in range(height)
        for c in range(width)
    ) / (height * width)
    acts = [(r, c) for r, c in cells if grid[r, c] in (3, 4)]
    mr = sum(r for r, _ in acts) / len(acts)
    mc = sum(c for _, c in acts) / len(acts)
    spread = math.sqrt(sum((r - mr) ** 2 + (c - mc) ** 2 for r, c in acts) / len(acts))
    return het, conn, sym, spread


@given(valid_grids())
def test_vectorised_metrics_match_the_loop_reference(grid: np.ndarray) -> None:
    metrics = compute_metrics(Body.from_grid(grid))
    for metric, expected in zip(METRIC_NAMES, reference_metrics(grid), strict=True):
        assert abs(metrics.raw[metric] - expected) <= 1e-12, metric


@given(st.lists(valid_grids(shape=(5, 5)), min_size=1, max_size=8))
def test_batch_equals_one_at_a_time(grids: list[np.ndarray]) -> None:
    batch = np.stack(grids)
    matrix = normalized_matrix(batch)
    for i, grid in enumerate(batch):
        single = compute_metrics(Body.from_grid(grid))
        assert matrix[i].tolist() == [single.normalized[m] for m in METRIC_NAMES]


@given(valid_grids())
def test_metrics_stay_in_range(grid: np.ndarray) -> None:
    metrics = compute_metrics(Body.from_grid(grid))
    assert 0 <= metrics.raw["connectivity"] <= 4
    for name in METRIC_NAMES:
        assert -1e-12 <= metrics.normalized[name] <= 1 + 1e-12, name
    assert 0 <= metrics.composite <= 1 + 1e-12


@given(valid_grids(), st.permutations([1, 2, 3, 4]))
def test_heterogeneity_is_invariant_under_permuting_materials(grid: np.ndarray, perm: list[int]) -> None:
    lookup = np.array([0, *perm])
    permuted = lookup[grid]
    expected = raw_metrics(grid)["heterogeneity"][0]
    assert raw_metrics(permuted)["heterogeneity"][0] == pytest.approx(expected, abs=1e-12)


@given(valid_grids(max_side=3), st.booleans())
def test_symmetry_is_one_for_mirrored_bodies(half: np.ndarray, odd: bool) -> None:
    # A left half, an optional middle column equal to its last column, then the mirror image.
    middle = half[:, -1:] if odd else half[:, :0]
    grid = np.concatenate([half, middle, half[:, ::-1]], axis=1)
    # The mirrored grid may be disconnected (an empty inner column); symmetry needs no validity.
    assert raw_metrics(grid)["symmetry"][0] == 1.0


@given(
    valid_grids(max_side=4),
    st.integers(0, 3),
    st.integers(0, 3),
    st.integers(0, 3),
    st.integers(0, 3),
)
def test_actuator_distribution_is_invariant_under_translation(
    grid: np.ndarray, top: int, bottom: int, left: int, right: int
) -> None:
    padded = np.pad(grid, ((top, bottom), (left, right)))
    a = raw_metrics(grid)["actuator_distribution"][0]
    b = raw_metrics(padded)["actuator_distribution"][0]
    assert b == pytest.approx(a, abs=1e-12)


@given(valid_grids())
def test_a_body_and_its_mirror_have_the_same_metrics(grid: np.ndarray) -> None:
    original = compute_metrics(Body.from_grid(grid))
    mirrored = compute_metrics(Body.from_grid(grid[:, ::-1]))
    for name in METRIC_NAMES:
        assert mirrored.raw[name] == pytest.approx(original.raw[name], abs=1e-12), name
