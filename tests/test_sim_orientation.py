"""The compiled batch orientation is, bit for bit, the NumPy reference's, one robot at a time."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from morphcomp.sim.orientation_numba import orientations
from morphcomp.sim.reference import orientation
from morphcomp.sim.tasks import task_world
from tests.sim_helpers import EDGE_CASES, grid_of, random_bodies


def _rest_positions() -> list[np.ndarray]:
    grids = [grid_of(text) for text in EDGE_CASES.values()] + random_bodies(8, seed=3)
    return [task_world("ObstacleTraverser-v1", grid).robot.pos for grid in grids]


def _padded(clouds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    width = max(c.shape[0] for c in clouds) + 3  # padding rows that must not count
    out = np.full((len(clouds), width, 2), 7.0)
    for i, cloud in enumerate(clouds):
        out[i, : cloud.shape[0]] = cloud
    return out, np.array([c.shape[0] for c in clouds])


def _reference(now: list[np.ndarray], rest: list[np.ndarray]) -> np.ndarray:
    return np.array([orientation(p, p0) for p, p0 in zip(now, rest, strict=True)])


def test_at_rest_every_body_matches_the_reference_bit_for_bit() -> None:
    # At rest the cosines round about 1 and the cross sum is a sum of exact zeros and rounding:
    # the cases where the last bit of every product picks the answer.
    rest = _rest_positions()
    pos0, n = _padded(rest)
    got = orientations(pos0, pos0, n)
    np.testing.assert_array_equal(got.view(np.int64), _reference(rest, rest).view(np.int64))


@settings(max_examples=40, deadline=None)
@given(
    angle=st.floats(-np.pi, np.pi),
    shift=st.floats(-2.0, 2.0),
    noise=st.floats(0.0, 0.02),
    seed=st.integers(0, 2**16),
    mirrored=st.booleans(),
)
def test_moved_bodies_match_the_reference_bit_for_bit(
    angle: float, shift: float, noise: float, seed: int, mirrored: bool
) -> None:
    rng = np.random.default_rng(seed)
    rest = _rest_positions()
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    now = []
    for cloud in rest:
        moved = cloud @ rotation.T + shift + rng.normal(0.0, noise, cloud.shape)
        if mirrored:  # a mirror-symmetric deformation: a cross sum of nearly nothing
            moved = cloud * np.array([1.0 + noise, 1.0 - noise])
        now.append(moved)
    pos, n = _padded(now)
    pos0, _ = _padded(rest)
    got = orientations(pos, pos0, n)
    np.testing.assert_array_equal(got.view(np.int64), _reference(now, rest).view(np.int64))
