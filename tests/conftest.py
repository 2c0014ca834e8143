"""Shared fixtures and hypothesis strategies."""

from __future__ import annotations

import os

import numpy as np
from hypothesis import settings
from hypothesis import strategies as st

settings.register_profile("ci", max_examples=200, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=100, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


def _grow_connected(rng: np.random.Generator, height: int, width: int, size: int) -> np.ndarray:
    """A random 4-connected set of ``size`` cells, grown cell by cell from a random start."""
    mask = np.zeros((height, width), dtype=bool)
    mask[rng.integers(height), rng.integers(width)] = True
    while mask.sum() < size:
        frontier = np.zeros_like(mask)
        frontier[1:, :] |= mask[:-1, :]
        frontier[:-1, :] |= mask[1:, :]
        frontier[:, 1:] |= mask[:, :-1]
        frontier[:, :-1] |= mask[:, 1:]
        cells = np.argwhere(frontier & ~mask)
        r, c = cells[rng.integers(len(cells))]
        mask[r, c] = True
    return mask


@st.composite
def valid_grids(draw: st.DrawFn, max_side: int = 6, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Valid bodies up to ``max_side`` (or of ``shape``): connected, with at least one actuator."""
    height, width = shape or (draw(st.integers(1, max_side)), draw(st.integers(1, max_side)))
    size = draw(st.integers(1, height * width))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    mask = _grow_connected(rng, height, width, size)
    grid = np.where(mask, rng.integers(1, 5, size=(height, width)), 0)
    cells = np.argwhere(mask)
    r, c = cells[rng.integers(len(cells))]
    grid[r, c] = draw(st.sampled_from([3, 4]))
    return grid
