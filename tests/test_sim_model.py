"""morphcomp.sim.model / tasks: bodies to point masses and springs, placed as EvoGym 2.0.0 places them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from morphcomp.bodies.body import Body, InvalidBodyError
from morphcomp.errors import MorphcompError
from morphcomp.sim import constants as c
from morphcomp.sim.model import WorldError, build_world, full_connectivity, load_terrain
from morphcomp.sim.reference import ReferenceEnv
from morphcomp.sim.tasks import finish_line_return, task_spec, task_terrain, task_world
from tests.sim_helpers import (
    EDGE_CASES,
    TASK_IDS,
    action_sequence,
    evogym_all_pos,
    evogym_goals,
    evogym_robot_pos,
    grid_of,
    make_evogym,
    random_bodies,
)

BODIES = {f"random {i}": grid for i, grid in enumerate(random_bodies(20, seed=7))}
BODIES |= {name: grid_of(text) for name, text in EDGE_CASES.items()}


@pytest.mark.parametrize("task", TASK_IDS)
def test_initial_points_and_first_observation_match_evogym(task: str) -> None:
    # Acceptance: >= 20 random valid 5x5 bodies plus edge cases, positions and first obs to 1e-12.
    worst_pos = worst_obs = 0.0
    for name, grid in BODIES.items():
        env, obs = make_evogym(task, grid)
        try:
            world = task_world(task, grid)
            evogym_pos = evogym_all_pos(env)
            n = world.robot.n_points
            assert evogym_pos.shape[0] == n + world.terrain.n_points, name
            worst_pos = max(worst_pos, np.abs(evogym_pos[:n] - world.robot.pos).max())
            worst_pos = max(worst_pos, np.abs(evogym_pos[n:] - world.terrain.pos).max())
            actuators = env.unwrapped.get_actuator_indices("robot")
            np.testing.assert_array_equal(world.robot.actuator_grid_indices, actuators, err_msg=name)
            ours = ReferenceEnv(task, grid, goals=evogym_goals(env)).reset()
            assert ours.shape == obs.shape, name
            worst_obs = max(worst_obs, np.abs(ours - obs).max())
        finally:
            env.close()
    assert worst_pos <= 1e-12
    assert worst_obs <= 1e-12


def test_pinch_corner_gets_two_coincident_points() -> None:
    # 333/303/330: voxels (1,2) and (2,1) touch only at corner (2,2) of the grid, whose other
    # cells (1,1) and (2,2) are empty; the ring joins them, and EvoGym gives that corner two points.
    robot = task_world("Walker-v0", grid_of("333/303/330")).robot
    assert robot.n_points == 16
    corner = np.array([0.1 + 2 * 0.1, (0.1 + 3 * 0.1) - 2 * 0.1])
    at_corner = np.flatnonzero(np.all(np.abs(robot.pos - corner) < 1e-12, axis=1))
    assert at_corner.size == 2
    owners = [set(np.flatnonzero((robot.voxel_points == p).any(axis=1))) for p in at_corner]
    assert owners[0].isdisjoint(owners[1])


def _raw(text: str) -> np.ndarray:
    """A grid without Body validation (the model layer also builds passive objects)."""
    return np.array([[int(ch) for ch in row] for row in text.split("/")])


def test_springs_of_one_soft_voxel_by_hand() -> None:
    robot = task_world("Walker-v0", _raw("2")).robot
    # Points TL, TR, BL, BR in creation order; robot at cell (1, 1): x from 0.1, y from 0.1.
    np.testing.assert_array_equal(
        robot.pos, [[0.1, 0.2], [0.2, 0.2], [0.1, 0.1 + 0.1 - 0.1], [0.2, 0.1 + 0.1 - 0.1]]
    )
    # Sides top, bottom, left, right, then the diagonals TR-BL and TL-BR. The bottom and left sides
    # are outer sides whose end points EvoGym swaps so their left normal points outwards.
    np.testing.assert_array_equal(robot.edge_a, [0, 3, 2, 1, 1, 0])
    np.testing.assert_array_equal(robot.edge_b, [1, 2, 0, 3, 2, 3])
    np.testing.assert_array_equal(robot.edge_length, [0.1] * 4 + [np.sqrt(0.1 * 0.1 + 0.1 * 0.1)] * 2)
    np.testing.assert_array_equal(robot.edge_k, [3e8 / 6] * 4 + [3e8 / 6 / 4] * 2)
    np.testing.assert_array_equal(robot.edge_surface, [True] * 4 + [False] * 2)


@pytest.mark.parametrize(
    ("text", "shared_k"), [("23", c.ACTUATOR_MAIN_K), ("32", c.SOFT_MAIN_K), ("13", c.ACTUATOR_MAIN_K)]
)
def test_shared_side_takes_the_constant_of_the_later_voxel(text: str, shared_k: float) -> None:
    robot = task_world("Walker-v0", _raw(text)).robot
    left, right = robot.voxel_edges
    shared = left[1]  # the left voxel's right side ...
    assert right[3] == shared  # ... is the right voxel's left side
    assert robot.edge_k[shared] == shared_k
    assert robot.edge_a.shape[0] == 4 + 3 + 2 * 2  # 7 sides, 2 diagonals per voxel


def test_rigid_and_fixed_voxels_use_rigid_constants() -> None:
    robot = task_world("Walker-v0", _raw("1")).robot
    np.testing.assert_array_equal(robot.edge_k, [3e8 / 3.5] * 4 + [3e8 / 3.5 / 2] * 2)
    ground = task_world("Walker-v0", _raw("1")).terrain
    assert ground.fixed.all()
    assert set(np.unique(ground.edge_k)) == {3e8 / 3.5, 3e8 / 3.5 / 2}


def _distinct_corners(grid: np.ndarray) -> int:
    corners = {
        (y + dy, x + dx) for y, x in zip(*np.nonzero(grid), strict=True) for dy in (0, 1) for dx in (0, 1)
    }
    return len(corners)


def _pinches(grid: np.ndarray) -> int:
    """Corners where exactly two diagonally opposite cells of the 2x2 block around them are filled."""
    filled = np.pad(grid != 0, 1)
    a, b, cc, d = filled[:-1, :-1], filled[:-1, 1:], filled[1:, :-1], filled[1:, 1:]
    return int(((a & d & ~b & ~cc) | (b & cc & ~a & ~d)).sum())


@st.composite
def bodies(draw: st.DrawFn) -> np.ndarray:
    h, w = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    cells = draw(st.lists(st.integers(0, 4), min_size=h * w, max_size=h * w))
    grid = np.array(cells).reshape(h, w)
    try:
        Body.from_grid(grid)
    except InvalidBodyError:
        grid = np.full((h, w), 3)
    return grid


@settings(max_examples=150, deadline=None)
@given(bodies())
def test_point_and_spring_counts(grid: np.ndarray) -> None:
    robot = task_world("Walker-v0", grid).robot
    v = int((grid != 0).sum())
    assert robot.n_points == _distinct_corners(grid) + _pinches(grid)
    shared_sides = int(
        ((grid[:, 1:] != 0) & (grid[:, :-1] != 0)).sum() + ((grid[1:] != 0) & (grid[:-1] != 0)).sum()
    )
    assert robot.edge_a.shape[0] == 4 * v - shared_sides + 2 * v
    # Each voxel has 4 distinct corners at its own grid corners; every spring joins two of them.
    assert all(len(set(row)) == 4 for row in robot.voxel_points.tolist())
    lengths = np.linalg.norm(robot.pos[robot.edge_a] - robot.pos[robot.edge_b], axis=1)
    np.testing.assert_allclose(lengths, robot.edge_length, rtol=0, atol=1e-15)
    assert (robot.edge_surface.sum()) == 4 * v - 2 * shared_sides
    np.testing.assert_array_equal(np.sort(robot.actuator_grid_indices), robot.actuator_grid_indices)
    assert robot.voxel_surface.sum() >= 1


def test_full_connectivity_flags_are_symmetric() -> None:
    flags = full_connectivity(grid_of("30/34"))
    assert flags[0, 0].tolist() == [False, True, False, False]  # top-left voxel: only below
    assert flags[1, 0].tolist() == [True, False, False, True]
    assert flags[1, 1].tolist() == [False, False, True, False]


def test_terrains_load_from_evogym_world_files() -> None:
    walker = task_terrain("Walker-v0")
    assert walker.grid.shape == (1, 100) and walker.cell == (0, 0)
    obstacle = task_terrain("ObstacleTraverser-v1")
    assert int((obstacle.grid != 0).sum()) == 195 and obstacle.world_size == (60, 10)


def test_overlapping_robot_is_rejected() -> None:
    with pytest.raises(WorldError, match="overlaps the terrain"):
        build_world(grid_of("3"), task_terrain("Walker-v0"), (4, 0))
    with pytest.raises(WorldError, match="negative"):
        build_world(grid_of("3"), task_terrain("Walker-v0"), (-1, 1))


def test_non_fixed_terrain_is_rejected(tmp_path) -> None:
    path = tmp_path / "world.json"
    path.write_text(
        json.dumps(
            {
                "grid_width": 2,
                "grid_height": 1,
                "objects": {"g": {"indices": [0, 1], "types": [5, 2], "neighbors": {"0": [1], "1": [0]}}},
            }
        )
    )
    with pytest.raises(WorldError, match="non-fixed"):
        load_terrain(path)


def test_disconnected_terrain_is_rejected(tmp_path) -> None:
    path = tmp_path / "world.json"
    path.write_text(
        json.dumps(
            {
                "grid_width": 3,
                "grid_height": 1,
                "objects": {"g": {"indices": [0, 2], "types": [5, 5], "neighbors": {"0": [], "2": []}}},
            }
        )
    )
    with pytest.raises(WorldError, match="not connected"):
        build_world(grid_of("3"), load_terrain(path), (0, 1))


def test_unknown_task_names_the_choices() -> None:
    with pytest.raises(MorphcompError, match="Walker-v0"):
        task_spec("Walker-v9")


def test_the_finish_line_return_of_a_full_body_by_hand() -> None:
    # A full 5x5 body's 36 points sit on a 6x6 lattice, so its mass starts at the lattice's middle
    # column: x = (robot cell + 2.5 voxels) * 0.1 m.
    full = grid_of("33333/33333/33333/33333/33333")
    assert finish_line_return("Walker-v0", full) == pytest.approx(99 * 0.1 + 1.0 - 0.35, abs=1e-12)
    assert finish_line_return("ObstacleTraverser-v1", full) == pytest.approx(59 * 0.1 + 2.0 - 0.45, abs=1e-12)
    assert finish_line_return("BidirectionalWalker-v0", full) is None


@pytest.mark.parametrize("task", ["Walker-v0", "ObstacleTraverser-v1"])
def test_evogym_returns_telescope_to_the_finish_line_return(task: str) -> None:
    # EvoGym's own rewards: after any number of steps short of the finish, the return so far is the
    # finish-line return less the bonus and the distance still to go.
    spec = task_spec(task)
    for grid in random_bodies(4, seed=5):
        env, _ = make_evogym(task, grid)
        try:
            n = task_world(task, grid).robot.n_points
            actions = action_sequence("sinusoid", env.action_space.shape[0], 60, seed=2)
            total = 0.0
            for action in actions:
                _, reward, terminated, _, _ = env.step(action.copy())
                total += reward
                assert not terminated
            still_to_go = spec.success_x - evogym_robot_pos(env, n)[:, 0].mean()
            assert total == pytest.approx(
                finish_line_return(task, grid) - spec.success_bonus - still_to_go, abs=1e-9
            )
        finally:
            env.close()
