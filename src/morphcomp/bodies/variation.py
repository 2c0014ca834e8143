"""Drawing and mutating bodies as EvoGym does: voxels drawn from its distribution
(:data:`SAMPLE_PD`), kept when valid (:func:`is_valid`: connected, with an actuator), vectorised
over (B, H, W) stacks: :func:`sample_bodies` and :func:`mutate`, the variation operators of
:func:`morphcomp.bodies.map_elites.run_map_elites` and of a co-design; and reading a body shape
(:func:`parse_grid`)."""

from __future__ import annotations

import reprlib
from typing import Any

import numpy as np
from scipy import ndimage

from morphcomp import limits
from morphcomp.bodies.body import ACTUATORS
from morphcomp.errors import MorphcompError

# EvoGym's sample_robot and GA mutation distribution: pd [0.6, .2, .2, .2, .2] (empty, rigid, soft,
# horizontal, vertical actuator), normalised, so a voxel is empty with probability 3/7.
SAMPLE_PD = np.array([0.6, 0.2, 0.2, 0.2, 0.2]) / 1.4


# A mutation is redrawn from its parent until the child is valid and differs from the parent; EvoGym's
# GA gives up after 50 tries too. A child that never succeeds is dropped (counted in n_failed).
MUTATION_TRIES = 50


# sample_bodies gives up, rather than loop for hours as EvoGym's sample_robot would, when the acceptance
# rate seen after SAMPLING_PROBE draws says that more than this many voxels would have to be drawn.
SAMPLING_PROBE = 20_000


MAX_SAMPLED_VOXELS = 5_000_000_000


# ndimage.label over a (B, H, W) stack with 4-connectivity inside each grid and none across grids.
_PLANE_FOUR_NEIGHBOURS = np.pad(
    np.array([[[0, 1, 0], [1, 1, 1], [0, 1, 0]]], dtype=bool), ((1, 1), (0, 0), (0, 0))
)


def config_error(name: str, message: str) -> MorphcompError:
    # A key from a user's file may hold a line break; its repr keeps the message on one line.
    shown = name if name.isidentifier() else repr(name)
    return MorphcompError(f"map-elites {shown}: {message}")


def positive_int(name: str, value: Any, minimum: int = 1, limit: limits.Limit | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise config_error(name, f"expected an integer >= {minimum}, got {_shown(value)}")
    if value < minimum:
        raise config_error(name, f"must be >= {minimum}, got {value}")
    if limit is not None:
        try:
            limit.check(value, name)
        except MorphcompError as err:
            raise config_error(name, str(err)) from None
    return int(value)


def _shown(value: Any) -> str:
    return reprlib.repr(value)


def parse_grid(value: Any) -> tuple[int, int]:
    """Reads a body shape given as ``"5x5"`` or a pair ``(5, 5)``; raises MorphcompError otherwise."""
    fix = "expected HxW with two positive integers, e.g. 5x5"
    if isinstance(value, str):
        parts = value.lower().replace("×", "x").split("x")
        if len(parts) != 2 or not all(part.strip().isdigit() for part in parts):
            raise config_error("grid", f"cannot read {_shown(value)}: {fix}")
        value = tuple(int(part) for part in parts)
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise config_error("grid", f"cannot read {_shown(value)}: {fix}")
    height, width = (positive_int("grid", side, limit=limits.BODY_SIDE) for side in value)
    return height, width


def is_connected(grids: np.ndarray) -> np.ndarray:
    """Whether each grid of a ``(B, H, W)`` batch is non-empty and 4-connected (EvoGym's is_connected).

    One ``scipy.ndimage.label`` call labels the whole stack; a grid is connected when its non-empty
    voxels carry a single label.
    """
    filled = np.asarray(grids) != 0
    labels, _ = ndimage.label(filled, structure=_PLANE_FOUR_NEIGHBOURS)
    highest = labels.max(axis=(1, 2))
    lowest = np.where(filled, labels, np.iinfo(labels.dtype).max).min(axis=(1, 2))
    return filled.any(axis=(1, 2)) & (highest == lowest)


def is_valid(grids: np.ndarray) -> np.ndarray:
    """Whether each grid is a valid EvoGym robot: connected and with at least one actuator."""
    grids = np.asarray(grids)
    return is_connected(grids) & np.isin(grids, ACTUATORS).any(axis=(1, 2))


def _draw_codes(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.choice(len(SAMPLE_PD), size=shape, p=SAMPLE_PD).astype(np.int8)


def sample_bodies(rng: np.random.Generator, n: int, shape: tuple[int, int]) -> np.ndarray:
    """``n`` random valid bodies from EvoGym's ``sample_robot`` distribution, as an ``(n, H, W)`` int8 array.

    Each voxel is drawn independently with probabilities 3/7 empty and 1/7 for each material, and a
    grid is kept if it is connected and has an actuator (rejection sampling), in the order drawn.

    Raises:
        MorphcompError: when valid bodies of this shape are too rare to sample (large grids).
    """
    height, width = parse_grid(shape)
    voxels = height * width
    kept: list[np.ndarray] = []
    n_kept = n_drawn = 0
    while n_kept < n:
        # Draw enough for the rest at the acceptance rate seen so far, within ~4M voxels a batch.
        rate = max(n_kept / n_drawn, 1e-4) if n_drawn else 0.1
        batch = int(min(max((n - n_kept) / rate * 1.1, 256), max(4_000_000 // voxels, 256)))
        grids = _draw_codes(rng, (batch, height, width))
        valid = grids[is_valid(grids)]
        kept.append(valid)
        n_kept += len(valid)
        n_drawn += batch
        if n_kept < n and n_drawn >= SAMPLING_PROBE:
            rate = n_kept / n_drawn
            if rate == 0 or (n - n_kept) / rate * voxels > MAX_SAMPLED_VOXELS:
                raise MorphcompError(
                    f"cannot sample {n:,} valid {height}x{width} bodies: only {n_kept} of {n_drawn:,} random "
                    "grids were connected with an actuator; use a smaller grid or fewer bodies"
                )
    return np.concatenate(kept)[:n] if kept else np.zeros((0, height, width), dtype=np.int8)


def mutate(
    rng: np.random.Generator, parents: np.ndarray, rate: float, tries: int = MUTATION_TRIES
) -> tuple[np.ndarray, np.ndarray]:
    """Mutates each parent: every voxel is redrawn from ``SAMPLE_PD`` with probability ``rate``.

    A child that is invalid or equal to its parent is redrawn from the parent, up to ``tries`` times.

    Returns:
        ``(children, ok)``: the children and a mask of those that succeeded (others are parents).
    """
    children = parents.copy()
    ok = np.zeros(len(parents), dtype=bool)
    todo = np.arange(len(parents))
    for _ in range(tries):
        if todo.size == 0:
            break
        base = parents[todo]
        resample = rng.random(base.shape) < rate
        candidates = np.where(resample, _draw_codes(rng, base.shape), base)
        good = is_valid(candidates) & (candidates != base).any(axis=(1, 2))
        children[todo[good]] = candidates[good]
        ok[todo[good]] = True
        todo = todo[~good]
    return children, ok
