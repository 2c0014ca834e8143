"""Voxel objects to point masses and springs, exactly as EvoGym 2.0.0's ObjectCreator builds them.

EvoGym turns a voxel grid (row 0 at the top) into point masses at voxel corners and springs on
voxel sides and diagonals. The rules reproduced here, from ``ObjectCreator.cpp``:

- Voxels are visited in raster order (top row first). A voxel reuses a corner point already made
  by the voxel above (its bottom corner), to its left (its right corner) or diagonally above (its
  opposite corner) *only if it is connected to that voxel* through cardinal connections (directly,
  or through the cell between them). Two voxels that touch only at a corner whose two other cells
  are empty therefore get two distinct, coincident points there (a "pinch" corner).
- Sides are shared the same way (from the voxel above and the voxel to the left); diagonals are
  never shared.
- Spring constants: every side starts rigid; a soft or actuator voxel then overwrites the constant
  of its four sides, in raster order, so a side shared by a soft and an actuator voxel takes the
  constant of the later one. Diagonals take the constant of their voxel's material.
- C++ marks an unset point or side index with ``NULL`` (0), so a neighbour whose point has global
  index 0 counts as having none. This is reproduced, although with the robot loaded first (as
  ``EvoSim`` does) index 0 is the top-left corner of the first voxel, which no later voxel can share.
- Outer sides are re-oriented (their two end points swapped) so that the left-hand normal of
  a->b points out of the object; collisions use that orientation.

Positions are computed with the same floating-point operations as C++ (no fused multiply-add),
so they are bit-identical to EvoGym's, which the parity tests check.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morphcomp.errors import MorphcompError
from morphcomp.sim import constants as c

EMPTY, RIGID, SOFT, H_ACT, V_ACT, FIXED = 0, 1, 2, 3, 4, 5
#: Neighbour slots of a voxel, as in EvoGym's ``direction`` enum.
TOP, BOT, LEFT, RIGHT, TOP_LEFT, TOP_RIGHT, BOT_LEFT, BOT_RIGHT = range(8)
#: Corner slots of :attr:`VoxelObject.voxel_points`, in EvoGym's ``Boxel::points`` order.
TL, TR, BR, BL = range(4)
#: Side slots of :attr:`VoxelObject.voxel_edges`, in EvoGym's ``Boxel::edges`` order.
SIDE_TOP, SIDE_RIGHT, SIDE_BOT, SIDE_LEFT = range(4)

_DIAGONAL_K = {
    RIGID: c.RIGID_DIAGONAL_K,
    FIXED: c.RIGID_DIAGONAL_K,
    SOFT: c.SOFT_DIAGONAL_K,
    H_ACT: c.ACTUATOR_DIAGONAL_K,
    V_ACT: c.ACTUATOR_DIAGONAL_K,
}


class WorldError(MorphcompError):
    """A world that EvoGym would refuse to build (overlap, out of the grid, disconnected)."""


@dataclass(frozen=True, kw_only=True)
class VoxelObject:
    """One object's point masses, springs and voxels, indexed locally (0-based).

    Attributes:
        name: object name, as in EvoGym.
        grid: H×W material codes, row 0 at the top.
        pos: (n, 2) initial point positions in metres (x, y).
        fixed: (n,) whether each point is fixed (corners of FIXED voxels).
        edge_a, edge_b: (m,) end points of each spring, after EvoGym's surface re-orientation.
        edge_length: (m,) rest length of each spring at creation (``init_length_eq``).
        edge_k: (m,) spring constants.
        edge_surface: (m,) whether each spring is an outer side (``Edge::isOnSurface``).
        voxel_grid_index: (v,) raster index y*W+x of each voxel, in raster order.
        voxel_type: (v,) material code of each voxel.
        voxel_points: (v, 4) point indices, order TL, TR, BR, BL.
        voxel_edges: (v, 4) spring indices of the sides, order top, right, bottom, left.
        voxel_neighbors: (v, 8) connection flags, EvoGym's ``direction`` order.
        voxel_surface: (v,) whether each voxel lacks a cardinal neighbour (it is in the collision tree).
    """

    name: str
    grid: np.ndarray
    pos: np.ndarray
    fixed: np.ndarray
    edge_a: np.ndarray
    edge_b: np.ndarray
    edge_length: np.ndarray
    edge_k: np.ndarray
    edge_surface: np.ndarray
    voxel_grid_index: np.ndarray
    voxel_type: np.ndarray
    voxel_points: np.ndarray
    voxel_edges: np.ndarray
    voxel_neighbors: np.ndarray
    voxel_surface: np.ndarray

    @property
    def n_points(self) -> int:
        """Number of point masses."""
        return int(self.pos.shape[0])

    @property
    def actuator_voxels(self) -> np.ndarray:
        """Indices (into the voxel arrays) of the actuator voxels, in EvoGym's action order."""
        return np.flatnonzero((self.voxel_type == H_ACT) | (self.voxel_type == V_ACT))

    @property
    def actuator_grid_indices(self) -> np.ndarray:
        """Raster indices of the actuator voxels: ``EvoSim.get_actuator_indices``."""
        return self.voxel_grid_index[self.actuator_voxels]


def full_connectivity(grid: np.ndarray) -> np.ndarray:
    """(H, W, 4) connection flags [top, bottom, left, right]: every pair of adjacent voxels joined.

    This is what EvoGym uses for a robot built without explicit connections
    (``evogym.utils.get_full_connectivity``).
    """
    filled = np.asarray(grid) != EMPTY
    flags = np.zeros((*filled.shape, 4), dtype=bool)
    flags[1:, :, TOP] = filled[1:] & filled[:-1]
    flags[:-1, :, BOT] = filled[:-1] & filled[1:]
    flags[:, 1:, LEFT] = filled[:, 1:] & filled[:, :-1]
    flags[:, :-1, RIGHT] = filled[:, :-1] & filled[:, 1:]
    return flags


def build_object(
    name: str,
    grid: np.ndarray,
    connections: np.ndarray,
    cell: tuple[int, int],
    *,
    point_offset: int = 0,
) -> VoxelObject:
    """Builds one object as ``ObjectCreator::read_object_from_array`` does.

    Args:
        name: object name.
        grid: H×W material codes (0..5), row 0 at the top.
        connections: (H, W, 4) flags [top, bottom, left, right], symmetric.
        cell: world cell (x, y) of the grid's bottom-left cell, y counted upwards.
        point_offset: number of points already in the world; only used to reproduce EvoGym's
            treatment of global point index 0 as "unset".

    Returns:
        The object, with local point and spring indices.

    Raises:
        WorldError: if the non-empty voxels are not one connected component.
    """
    grid = np.asarray(grid, dtype=np.int64)
    height, width = grid.shape
    size = c.CELL_SIZE
    start_x = float(cell[0]) * size
    start_y = float(cell[1]) * size
    max_y = start_y + height * size

    neighbors = np.zeros((height * width, 8), dtype=bool)
    neighbors[:, :4] = np.asarray(connections, dtype=bool).reshape(height * width, 4)
    # Global indices, 0 meaning unset as in C++.
    corner = np.zeros((height * width, 4), dtype=np.int64)  # TL, TR, BR, BL
    side = np.zeros((height * width, 4), dtype=np.int64)  # top, right, bottom, left
    pos: list[tuple[float, float]] = []
    edges: list[list[float]] = []  # a, b, length, k (global indices)

    def make_point(x: float, y: float) -> int:
        pos.append((x, y))
        return len(pos) + point_offset - 1

    def make_edge(a: int, b: int, length: float, k: float) -> int:
        edges.append([a, b, length, k])
        # Local side indices: 0 is the first voxel's top side, which no voxel shares (sides come
        # from the bottom side above or the right side to the left), so reading 0 as unset is harmless.
        return len(edges) - 1

    def idx(x: int, y: int) -> int:
        return y * width + x

    for y in range(height):
        for x in range(width):
            i = idx(x, y)
            if grid[y, x] == EMPTY:
                continue
            nb = neighbors[i]
            top = idx(x, y - 1) if nb[TOP] else None
            bot = idx(x, y + 1) if nb[BOT] else None
            left = idx(x - 1, y) if nb[LEFT] else None
            right = idx(x + 1, y) if nb[RIGHT] else None
            top_left, top_right, bot_left, bot_right = _diagonal_neighbours(
                neighbors, (top, bot, left, right), x, y, width
            )

            # Each corner: the last set candidate wins, in EvoGym's order (cardinal, cardinal, diagonal).
            shares = (
                (TL, ((top, BL), (left, TR), (top_left, BR)), (x, y)),
                (TR, ((top, BR), (right, TL), (top_right, BL)), (x + 1, y)),
                (BL, ((bot, TL), (left, BR), (bot_left, TR)), (x, y + 1)),
                (BR, ((bot, TR), (right, BL), (bot_right, TL)), (x + 1, y + 1)),
            )
            for slot, candidates, (cx, cy) in shares:
                for other, other_slot in candidates:
                    if other is not None and corner[other, other_slot] != 0:
                        corner[i, slot] = corner[other, other_slot]
                if corner[i, slot] == 0:
                    corner[i, slot] = make_point(start_x + cx * size, max_y - cy * size)

            # Sides: shared from the voxel above and to the left, which are already built. (EvoGym
            # also looks at the voxel below and to the right, which are never built yet.)
            if top is not None and side[top, SIDE_BOT] != 0:
                side[i, SIDE_TOP] = side[top, SIDE_BOT]
            if side[i, SIDE_TOP] == 0:
                side[i, SIDE_TOP] = make_edge(corner[i, TL], corner[i, TR], abs(size), c.RIGID_MAIN_K)
            side[i, SIDE_BOT] = make_edge(corner[i, BL], corner[i, BR], abs(size), c.RIGID_MAIN_K)
            if left is not None and side[left, SIDE_RIGHT] != 0:
                side[i, SIDE_LEFT] = side[left, SIDE_RIGHT]
            if side[i, SIDE_LEFT] == 0:
                side[i, SIDE_LEFT] = make_edge(corner[i, TL], corner[i, BL], abs(size), c.RIGID_MAIN_K)
            side[i, SIDE_RIGHT] = make_edge(corner[i, TR], corner[i, BR], abs(size), c.RIGID_MAIN_K)

    _add_materials(grid, corner, side, edges, size)

    filled = grid.reshape(-1) != EMPTY
    _check_connected(neighbors, filled, width, name)

    return _frozen_object(name, grid, pos, edges, corner, side, neighbors, filled, point_offset)


def _frozen_object(
    name: str,
    grid: np.ndarray,
    pos: list[tuple[float, float]],
    edges: list[list[float]],
    corner: np.ndarray,
    side: np.ndarray,
    neighbors: np.ndarray,
    filled: np.ndarray,
    point_offset: int,
) -> VoxelObject:
    """The built object as read-only arrays with local indices, its surface springs oriented."""
    points = np.array(pos, dtype=np.float64).reshape(-1, 2)
    n_points = points.shape[0]
    edge_array = np.array(edges, dtype=np.float64)
    edge_a = edge_array[:, 0].astype(np.int64) - point_offset
    edge_b = edge_array[:, 1].astype(np.int64) - point_offset
    voxel_cells = np.flatnonzero(filled)
    voxel_points = corner[voxel_cells] - point_offset
    voxel_edges = side[voxel_cells]
    voxel_type = grid.reshape(-1)[voxel_cells]
    voxel_neighbors = neighbors[voxel_cells]

    fixed = np.zeros(n_points, dtype=bool)
    fixed[voxel_points[voxel_type == FIXED].reshape(-1)] = True

    edge_surface = _orient_surfaces(points, edge_a, edge_b, voxel_neighbors, voxel_edges)
    voxel_surface = ~voxel_neighbors[:, :4].all(axis=1)

    arrays = {
        "pos": points,
        "fixed": fixed,
        "edge_a": edge_a,
        "edge_b": edge_b,
        "edge_length": edge_array[:, 2].copy(),
        "edge_k": edge_array[:, 3].copy(),
        "edge_surface": edge_surface,
        "voxel_grid_index": voxel_cells.astype(np.int64),
        "voxel_type": voxel_type.astype(np.int64),
        "voxel_points": voxel_points.astype(np.int64),
        "voxel_edges": voxel_edges.astype(np.int64),
        "voxel_neighbors": voxel_neighbors.copy(),
        "voxel_surface": voxel_surface,
    }
    for array in arrays.values():
        array.setflags(write=False)
    grid = grid.copy()
    grid.setflags(write=False)
    return VoxelObject(name=name, grid=grid, **arrays)


def _diagonal_neighbours(
    neighbors: np.ndarray, cardinal: tuple[int | None, ...], x: int, y: int, width: int
) -> tuple[int | None, ...]:
    """The cell indices of voxel (x, y)'s diagonal neighbours (None where not connected through a
    cardinal one), as EvoGym finds them; sets the voxel's diagonal flags in ``neighbors``."""
    top, bot, left, right = cardinal
    i = y * width + x
    top_left = top_right = bot_left = bot_right = None
    if (top is not None and neighbors[top, LEFT]) or (left is not None and neighbors[left, TOP]):
        top_left = (y - 1) * width + x - 1
    if (top is not None and neighbors[top, RIGHT]) or (right is not None and neighbors[right, TOP]):
        top_right = (y - 1) * width + x + 1
    if (bot is not None and neighbors[bot, LEFT]) or (left is not None and neighbors[left, BOT]):
        bot_left = (y + 1) * width + x - 1
    if (bot is not None and neighbors[bot, RIGHT]) or (right is not None and neighbors[right, BOT]):
        bot_right = (y + 1) * width + x + 1
    neighbors[i, TOP_LEFT] = top_left is not None
    neighbors[i, TOP_RIGHT] = top_right is not None
    neighbors[i, BOT_LEFT] = bot_left is not None
    neighbors[i, BOT_RIGHT] = bot_right is not None
    return top_left, top_right, bot_left, bot_right


def _add_materials(
    grid: np.ndarray, corner: np.ndarray, side: np.ndarray, edges: list[list[float]], size: float
) -> None:
    """Each voxel's material: its sides' stiffness (soft and actuator voxels) and its two diagonal
    springs, appended to ``edges`` after every side, in EvoGym's order."""
    height, width = grid.shape
    diagonal = np.sqrt(size * size + size * size)
    for y in range(height):
        for x in range(width):
            i = y * width + x
            code = int(grid[y, x])
            if code == EMPTY:
                continue
            if code in (SOFT, H_ACT, V_ACT):
                k_main = c.SOFT_MAIN_K if code == SOFT else c.ACTUATOR_MAIN_K
                for s in range(4):
                    edges[side[i, s]][3] = k_main
            edges.append([corner[i, TR], corner[i, BL], diagonal, _DIAGONAL_K[code]])
            edges.append([corner[i, TL], corner[i, BR], diagonal, _DIAGONAL_K[code]])


def _orient_surfaces(
    points: np.ndarray,
    edge_a: np.ndarray,
    edge_b: np.ndarray,
    voxel_neighbors: np.ndarray,
    voxel_edges: np.ndarray,
) -> np.ndarray:
    """Which springs are surface sides (ObjectCreator's COMPUTE SURFACES: a side with no neighbour
    across it), each turned in place so that its outward normal points away from its voxel."""
    edge_surface = np.zeros(edge_a.shape[0], dtype=bool)
    outward = {SIDE_TOP: (TOP, (0.0, 1.0)), SIDE_BOT: (BOT, (0.0, -1.0))}
    outward |= {SIDE_LEFT: (LEFT, (-1.0, 0.0)), SIDE_RIGHT: (RIGHT, (1.0, 0.0))}
    for v in range(voxel_edges.shape[0]):
        for s, (direction, ref) in outward.items():
            if voxel_neighbors[v, direction]:
                continue
            e = voxel_edges[v, s]
            if edge_surface[e]:
                continue
            edge_surface[e] = True
            diff = points[edge_b[e]] - points[edge_a[e]]
            if ref[0] * -diff[1] + ref[1] * diff[0] < 0:
                edge_a[e], edge_b[e] = edge_b[e], edge_a[e]
    return edge_surface


def _check_connected(neighbors: np.ndarray, filled: np.ndarray, width: int, name: str) -> None:
    """Raises WorldError unless the filled cells form one component through the connections."""
    start = np.flatnonzero(filled)
    if start.size == 0:
        raise WorldError(f"object {name!r} has no voxels")
    seen = {int(start[0])}
    stack = [int(start[0])]
    steps = {TOP: -width, BOT: width, LEFT: -1, RIGHT: 1}
    while stack:
        i = stack.pop()
        for direction, step in steps.items():
            if neighbors[i, direction] and filled[i + step] and i + step not in seen:
                seen.add(i + step)
                stack.append(i + step)
    if len(seen) != start.size:
        raise WorldError(
            f"object {name!r} is not connected: EvoGym needs one connected component; "
            "join its voxels or split it into separate objects"
        )


@dataclass(frozen=True, kw_only=True)
class Terrain:
    """A static object of FIXED voxels read from an EvoGym world file."""

    name: str
    grid: np.ndarray
    connections: np.ndarray
    cell: tuple[int, int]
    world_size: tuple[int, int]


def load_terrain(path: str | Path) -> Terrain:
    """Reads the single terrain object of an EvoGym ``sim_files`` JSON world.

    The JSON stores voxel indices y*W+x with y counted upwards and lists each voxel's connected
    neighbours; the object sits at the bottom-left corner of its bounding box, as in
    ``WorldObject.load_from_parsed_json``.

    Raises:
        WorldError: if the file holds other than one object, or a non-FIXED voxel.
    """
    data = json.loads(Path(path).read_text())
    world_w, world_h = int(data["grid_width"]), int(data["grid_height"])
    objects = data["objects"]
    if len(objects) != 1:
        raise WorldError(f"{path}: expected one terrain object, found {len(objects)}")
    ((name, obj),) = objects.items()
    indices = [int(i) for i in obj["indices"]]
    types = [int(t) for t in obj["types"]]
    if any(t != FIXED for t in types):
        raise WorldError(f"{path}: terrain {name!r} has non-fixed voxels, which this simulator does not move")
    xs = np.array([i % world_w for i in indices])
    ys = np.array([i // world_w for i in indices])
    x0, y0 = int(xs.min()), int(ys.min())
    width, height = int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1
    grid = np.zeros((height, width), dtype=np.int64)
    rows = (height - 1) - (ys - y0)  # row 0 at the top
    grid[rows, xs - x0] = types
    connections = np.zeros((height, width, 4), dtype=bool)
    where = {i: (int(r), int(x - x0)) for i, r, x in zip(indices, rows, xs, strict=True)}
    for i in indices:
        r, col = where[i]
        for j in obj["neighbors"][str(i)]:
            # EvoGym sets the flags of both voxels of every listed pair.
            rj, cj = where[int(j)]
            if (rj, cj) == (r - 1, col):
                connections[r, col, TOP] = connections[rj, cj, BOT] = True
            elif (rj, cj) == (r + 1, col):
                connections[r, col, BOT] = connections[rj, cj, TOP] = True
            elif (rj, cj) == (r, col - 1):
                connections[r, col, LEFT] = connections[rj, cj, RIGHT] = True
            elif (rj, cj) == (r, col + 1):
                connections[r, col, RIGHT] = connections[rj, cj, LEFT] = True
    return Terrain(
        name=name, grid=grid, connections=connections, cell=(x0, y0), world_size=(world_w, world_h)
    )


@dataclass(frozen=True, kw_only=True)
class World:
    """A robot and its terrain, with global indices: robot points and springs first, as in EvoSim.

    Attributes:
        robot: the robot object (local indices are global ones).
        terrain: the terrain object (local indices; add ``robot.n_points`` for global ones).
        robot_cell: world cell (x, y) of the body grid's bottom-left cell.
        terrain_cell: world cell (x, y) of the terrain grid's bottom-left cell.
    """

    robot: VoxelObject
    terrain: VoxelObject
    robot_cell: tuple[int, int]
    terrain_cell: tuple[int, int]

    @property
    def terrain_pos(self) -> np.ndarray:
        """Terrain point positions (constant)."""
        return self.terrain.pos


def build_world(body_grid: np.ndarray, terrain: Terrain, robot_cell: tuple[int, int]) -> World:
    """Places a robot (fully connected, as EvoGym's tasks build it) in a terrain's world.

    Args:
        body_grid: H×W robot material codes (0..4), row 0 at the top, already validated.
        terrain: the task's terrain.
        robot_cell: world cell (x, y) of the body grid's bottom-left cell.
        terrain_cell: world cell (x, y) of the terrain grid's bottom-left cell.

    Raises:
        WorldError: if the robot overlaps the terrain.
    """
    body_grid = np.asarray(body_grid, dtype=np.int64)
    height, width = body_grid.shape
    if robot_cell[0] < 0 or robot_cell[1] < 0:
        raise WorldError(f"robot cell {robot_cell} is negative; EvoGym places objects at cells >= 0")
    # EvoWorld grows the world grid to fit an object, so only overlap with the terrain is an error.
    t_h, t_w = terrain.grid.shape
    for r in range(height):
        for col in range(width):
            if body_grid[r, col] == EMPTY:
                continue
            wx, wy = robot_cell[0] + col, robot_cell[1] + (height - 1 - r)
            tr, tc = terrain.cell[1] + t_h - 1 - wy, wx - terrain.cell[0]
            if 0 <= tr < t_h and 0 <= tc < t_w and terrain.grid[tr, tc] != EMPTY:
                raise WorldError(f"robot voxel ({r}, {col}) overlaps the terrain at cell ({wx}, {wy})")
    robot = build_object("robot", body_grid, full_connectivity(body_grid), robot_cell)
    ground = build_object(
        terrain.name, terrain.grid, terrain.connections, terrain.cell, point_offset=robot.n_points
    )
    return World(robot=robot, terrain=ground, robot_cell=robot_cell, terrain_cell=terrain.cell)
