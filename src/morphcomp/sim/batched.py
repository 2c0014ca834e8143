"""EvoGym 2.0.0's physics in JAX: pure, jittable, vmappable; padded bodies with masks.

The algorithm is :mod:`morphcomp.sim.reference`'s (see its module docstring for EvoGym's steps),
rewritten over fixed-size padded arrays so that many bodies and environments run in one call:

- every body is padded to the same number of points, springs, actuators and voxel slots (the
  H×W grid cells); padded springs have zero stiffness, padded points never move, padded voxels
  are masked out of collisions;
- collision candidates are (point, reference voxel) pairs: all of them for the robot with
  itself, and for robot and terrain only the terrain voxels and points of a window of world
  columns around the robot (the terrain is static, so its surface voxels and its points are binned
  once by column; this replaces EvoGym's bounding-box trees). The cheap point-in-voxel test runs
  on all candidates; the few that pass are compacted to ``max_contacts`` slots and resolved once
  per "main" voxel of the point (EvoGym resolves voxel pairs) for the costly part (edge
  intersections, nearest edge, forces). Overflowing either the window or the contact slots is
  reported in ``overflow`` rather than silently dropped.

Float64 needs ``jax_enable_x64``; :func:`enable_x64` turns it on. All functions here take and
return arrays of whatever float type the parameters hold.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from morphcomp.sim import constants as c
from morphcomp.sim.model import H_ACT, SIDE_BOT, SIDE_LEFT, SIDE_RIGHT, SIDE_TOP, V_ACT, World
from morphcomp.sim.padding import Padding
from morphcomp.sim.reference import rigid_waves

_CORNER_SIDES = np.array(
    [[SIDE_TOP, SIDE_LEFT], [SIDE_TOP, SIDE_RIGHT], [SIDE_BOT, SIDE_RIGHT], [SIDE_BOT, SIDE_LEFT]]
)


def enable_x64() -> None:
    """Turns on JAX float64 (EvoGym parity needs it). Call before building parameters."""
    jax.config.update("jax_enable_x64", True)


class BodyParams(NamedTuple):
    """One body's padded arrays (stack them along a leading axis for a batch)."""

    pos0: jax.Array  # (P, 2)
    point_mask: jax.Array  # (P,)
    edge_a: jax.Array  # (M,)
    edge_b: jax.Array
    edge_length: jax.Array
    edge_k: jax.Array
    drive: jax.Array  # (M, A) 1 where actuator j drives spring i
    drive_count: jax.Array  # (M,)
    act_mask: jax.Array  # (A,)
    vox_points: jax.Array  # (V, 4) TL TR BR BL
    vox_edges: jax.Array  # (V, 4) top right bottom left
    vox_surface: jax.Array  # (V,)
    vox_xy: jax.Array  # (V, 2) grid x, y
    edge_surface: jax.Array  # (M,)
    waves: jax.Array  # (W, Wmax) spring indices of rigid sides
    wave_mask: jax.Array  # (W, Wmax)
    point_voxels: jax.Array  # (P, 4) surface voxel slots having the point as a corner
    point_corners: jax.Array  # (P, 4) which corner of that voxel it is
    point_voxel_mask: jax.Array  # (P, 4)


class TerrainParams(NamedTuple):
    """The task's static terrain, shared by every body."""

    pos: jax.Array  # (Nt, 2)
    edge_a: jax.Array  # (Mt,)
    edge_b: jax.Array
    edge_surface: jax.Array
    vox_points: jax.Array  # (Vt, 4)
    vox_edges: jax.Array  # (Vt, 4)
    vox_lo: jax.Array  # (Vt, 2)
    vox_hi: jax.Array
    columns: jax.Array  # (n_columns, R) surface voxel indices per world column, -1 padded
    point_columns: jax.Array  # (n_columns + 1, Rp) point indices per world column (x = column), -1 padded
    point_voxels: jax.Array  # (Nt, 4) surface voxels having the point as a corner
    point_corners: jax.Array  # (Nt, 4)
    point_voxel_mask: jax.Array  # (Nt, 4)
    first_column: int
    window: int


class State(NamedTuple):
    """Dynamic state of one robot (batch it along leading axes)."""

    pos: jax.Array  # (P, 2)
    vel: jax.Array
    vel_true: jax.Array


def body_params(world: World, pad: Padding, dtype: type = np.float64) -> BodyParams:
    """Pads one world's robot to ``pad``.

    Voxel slots are the robot's grid cells in raster order (empty cells masked), so slot i of
    every body is the same grid cell.
    """
    robot = world.robot
    n, m = robot.n_points, robot.edge_a.shape[0]
    pos0 = np.zeros((pad.points, 2))
    pos0[:n] = robot.pos
    point_mask = np.arange(pad.points) < n
    edge_a = np.zeros(pad.edges, np.int32)
    edge_b = np.zeros(pad.edges, np.int32)
    edge_a[:m], edge_b[:m] = robot.edge_a, robot.edge_b
    edge_b[m:] = min(1, max(n - 1, 0))  # a padded spring joins two distinct points, with zero stiffness
    length = np.ones(pad.edges)
    length[:m] = robot.edge_length
    k = np.zeros(pad.edges)
    k[:m] = robot.edge_k
    surface = np.zeros(pad.edges, bool)
    surface[:m] = robot.edge_surface
    act = robot.actuator_voxels
    drive = np.zeros((pad.edges, pad.actuators))
    for j, v in enumerate(act):
        if robot.voxel_type[v] == H_ACT:
            sides = robot.voxel_edges[v, [SIDE_TOP, SIDE_BOT]]
        else:
            assert robot.voxel_type[v] == V_ACT
            sides = robot.voxel_edges[v, [SIDE_LEFT, SIDE_RIGHT]]
        drive[sides, j] = 1.0
    act_mask = np.arange(pad.actuators) < act.size
    grid_w = robot.grid.shape[1]
    vox_points = np.zeros((pad.voxels, 4), np.int32)
    vox_edges = np.zeros((pad.voxels, 4), np.int32)
    vox_surface = np.zeros(pad.voxels, bool)
    slots = robot.voxel_grid_index
    vox_points[slots] = robot.voxel_points
    vox_edges[slots] = robot.voxel_edges
    vox_surface[slots] = robot.voxel_surface
    cells = np.arange(pad.voxels)
    vox_xy = np.stack([cells % grid_w, cells // grid_w], -1).astype(np.int32)
    waves = np.zeros((pad.waves, pad.wave_width), np.int32)
    wave_mask = np.zeros((pad.waves, pad.wave_width), bool)
    for i, wave in enumerate(rigid_waves(world)):
        waves[i, : wave.size] = wave
        wave_mask[i, : wave.size] = True
    pv = _point_voxels(pad.points, robot.voxel_points, robot.voxel_surface, robot.voxel_grid_index)
    return BodyParams(
        pos0=jnp.asarray(pos0, dtype),
        point_mask=jnp.asarray(point_mask),
        edge_a=jnp.asarray(edge_a),
        edge_b=jnp.asarray(edge_b),
        edge_length=jnp.asarray(length, dtype),
        edge_k=jnp.asarray(k, dtype),
        drive=jnp.asarray(drive, dtype),
        drive_count=jnp.asarray(drive.sum(axis=1), dtype),
        act_mask=jnp.asarray(act_mask),
        vox_points=jnp.asarray(vox_points),
        vox_edges=jnp.asarray(vox_edges),
        vox_surface=jnp.asarray(vox_surface),
        vox_xy=jnp.asarray(vox_xy),
        edge_surface=jnp.asarray(surface),
        waves=jnp.asarray(waves),
        wave_mask=jnp.asarray(wave_mask),
        point_voxels=jnp.asarray(pv[0]),
        point_corners=jnp.asarray(pv[1]),
        point_voxel_mask=jnp.asarray(pv[2]),
    )


def terrain_params(world: World, window: int = 10, dtype: type = np.float64) -> TerrainParams:
    """The static terrain arrays, with surface voxels binned by world column.

    Args:
        world: any world of the task (the terrain is the same for every body).
        window: number of consecutive world columns searched for terrain contacts per substep;
            it must cover the robot's width plus one column either side.
    """
    t = world.terrain
    corners = t.pos[t.voxel_points]
    surface = np.flatnonzero(t.voxel_surface)
    grid_w = t.grid.shape[1]
    column = t.voxel_grid_index[surface] % grid_w  # local column; world column = + cell x
    counts = np.bincount(column, minlength=grid_w)
    columns = np.full((grid_w, max(int(counts.max()), 1)), -1, np.int32)
    fill = np.zeros(grid_w, int)
    for v, col in zip(surface, column, strict=True):
        columns[col, fill[col]] = v
        fill[col] += 1
    point_column = np.rint(t.pos[:, 0] / c.CELL_SIZE).astype(int) - world.terrain_cell[0]
    point_counts = np.bincount(point_column, minlength=grid_w + 1)
    point_columns = np.full((grid_w + 1, max(int(point_counts.max()), 1)), -1, np.int32)
    fill = np.zeros(grid_w + 1, int)
    for i, col in enumerate(point_column):
        point_columns[col, fill[col]] = i
        fill[col] += 1
    tv, tk, tm = _point_voxels(
        t.n_points, t.voxel_points, t.voxel_surface, np.arange(t.voxel_points.shape[0])
    )
    if window > grid_w:
        window = grid_w
    return TerrainParams(
        pos=jnp.asarray(t.pos, dtype),
        edge_a=jnp.asarray(t.edge_a, jnp.int32),
        edge_b=jnp.asarray(t.edge_b, jnp.int32),
        edge_surface=jnp.asarray(t.edge_surface),
        vox_points=jnp.asarray(t.voxel_points, jnp.int32),
        vox_edges=jnp.asarray(t.voxel_edges, jnp.int32),
        vox_lo=jnp.asarray(corners.min(axis=1), dtype),
        vox_hi=jnp.asarray(corners.max(axis=1), dtype),
        columns=jnp.asarray(columns),
        point_columns=jnp.asarray(point_columns),
        point_voxels=jnp.asarray(tv),
        point_corners=jnp.asarray(tk),
        point_voxel_mask=jnp.asarray(tm),
        first_column=int(world.terrain_cell[0]),
        window=int(window),
    )


def _point_voxels(n_points: int, voxel_points: np.ndarray, surface: np.ndarray, slots: np.ndarray):
    """(n, 4) tables: for each point, the surface voxels (as ``slots``) it is a corner of, and which corner."""
    vox = np.zeros((n_points, 4), np.int32)
    corner = np.zeros((n_points, 4), np.int32)
    mask = np.zeros((n_points, 4), bool)
    fill = np.zeros(n_points, int)
    for v in np.flatnonzero(surface):
        for k in range(4):
            p = voxel_points[v, k]
            vox[p, fill[p]], corner[p, fill[p]], mask[p, fill[p]] = slots[v], k, True
            fill[p] += 1
    return vox, corner, mask


def stack(items: list[BodyParams]) -> BodyParams:
    """Stacks bodies along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


def initial_state(params: BodyParams) -> State:
    """Rest state at time 0."""
    zeros = jnp.zeros_like(params.pos0)
    return State(pos=params.pos0, vel=zeros, vel_true=zeros)


def goal_lengths(params: BodyParams, action: jax.Array) -> jax.Array:
    """Spring length goals for a clipped, padded action (``update_actuator_goals``)."""
    total = params.drive @ jnp.where(params.act_mask, action, 0.0)
    driven = params.drive_count > 0
    return jnp.where(
        driven, total * (params.edge_length / jnp.where(driven, params.drive_count, 1.0)), params.edge_length
    )


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _norm(v: jax.Array) -> jax.Array:
    return jnp.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _overlap(lo_a: jax.Array, hi_a: jax.Array, lo_b: jax.Array, hi_b: jax.Array) -> jax.Array:
    return ~((lo_a > hi_b) | (hi_a < lo_b)).any(axis=-1)


def _inside(p: jax.Array, corners: jax.Array) -> jax.Array:
    """``Boxel::point_in_boxel`` of points p (..., 2) in voxels with corners (..., 4, 2)."""
    tl = corners[..., 0, :] - p
    tr = corners[..., 1, :] - p
    br = corners[..., 2, :] - p
    bl = corners[..., 3, :] - p
    a, b, cc = _cross(tl, tr), _cross(tr, br), _cross(br, tl)
    d, e = _cross(tl, bl), _cross(bl, br)
    return ((cc * a >= 0.0) & (cc * b >= 0.0)) | ((cc * d >= 0.0) & (cc * e >= 0.0))


def _first_k(mask: jax.Array, k: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Indices of the first k True entries of a 1-D mask (order kept), their validity, and the count."""
    csum = jnp.cumsum(mask.astype(jnp.int32))
    idx = jnp.searchsorted(csum, jnp.arange(1, k + 1, dtype=jnp.int32))
    return jnp.minimum(idx, mask.shape[0] - 1), jnp.arange(k) < csum[-1], csum[-1]


def _terrain_window(
    terrain: TerrainParams, lo: jax.Array, hi: jax.Array, surf: jax.Array
) -> tuple[jax.Array, ...]:
    """The terrain voxels and points of the world columns the robot's surface voxels can reach
    (indices, validity masks), and whether the window was too narrow for them."""
    # Terrain window: the world columns whose voxels can overlap the robot's surface voxels (one
    # more either side, for rounding), as local columns of the terrain's table.
    x_min = jnp.min(jnp.where(surf, lo[:, 0], jnp.inf))
    x_max = jnp.max(jnp.where(surf, hi[:, 0], -jnp.inf))
    n_cols = terrain.columns.shape[0]
    need_lo = jnp.floor(x_min / c.CELL_SIZE).astype(jnp.int32) - 1 - terrain.first_column
    need_hi = jnp.floor(x_max / c.CELL_SIZE).astype(jnp.int32) + 1 - terrain.first_column
    start = jnp.clip(need_lo, 0, n_cols - terrain.window)
    window_overflow = jnp.minimum(need_hi, n_cols - 1) >= start + terrain.window
    tv = jax.lax.dynamic_slice_in_dim(terrain.columns, start, terrain.window, axis=0).reshape(-1)
    tv_valid = tv >= 0
    tv = jnp.where(tv_valid, tv, 0)
    # Terrain points that can lie in a robot voxel: those of the same columns.
    tp = jax.lax.dynamic_slice_in_dim(terrain.point_columns, start, terrain.window, axis=0).reshape(-1)
    tp_valid = tp >= 0
    tp = jnp.where(tp_valid, tp, 0)
    return tv, tv_valid, tp, tp_valid, window_overflow


def _intersecting(
    pos_all: jax.Array, edge_a: jax.Array, edge_b: jax.Array, e1: jax.Array, e2: jax.Array
) -> jax.Array:
    """Whether springs ``e1`` and ``e2`` cross (EvoGym's segment test; parallel ones do not)."""
    a1, a2 = pos_all[edge_a[e1]], pos_all[edge_a[e2]]
    d1 = pos_all[edge_b[e1]] - a1
    d2 = pos_all[edge_b[e2]] - a2
    det = -d1[..., 0] * d2[..., 1] + d2[..., 0] * d1[..., 1]
    x_diff = a2[..., 0] - a1[..., 0]
    y_diff = a2[..., 1] - a1[..., 1]
    safe = jnp.where(jnp.abs(det) < c.PARALLEL_TOL, 1.0, det)
    t = (-d2[..., 1] * x_diff + d2[..., 0] * y_diff) / safe
    s = (-d1[..., 1] * x_diff + d1[..., 0] * y_diff) / safe
    return (jnp.abs(det) >= c.PARALLEL_TOL) & (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)


def _contact_forces(
    pos_all: jax.Array,
    vel_all: jax.Array,
    edge_a: jax.Array,
    edge_b: jax.Array,
    pt: jax.Array,
    ref: jax.Array,
    viable: jax.Array,
    w: jax.Array,
    n_p: int,
) -> jax.Array:
    """The robot points' forces from the kept (point, main voxel) contacts: each against the
    nearest viable surface spring of its reference voxel, penalty, damping and friction as
    EvoGym adds them, weighted by ``w`` (0 for a dropped contact)."""
    ea_all, eb_all = edge_a[ref], edge_b[ref]
    base = pos_all[eb_all] - pos_all[ea_all]
    length = _norm(base)
    slant = pos_all[pt][:, None, :] - pos_all[ea_all]
    cross = jnp.abs(base[..., 0] * slant[..., 1] - slant[..., 0] * base[..., 1])
    dist = jnp.where(
        length < c.DEGENERATE_EDGE, c.DEGENERATE_DIST, cross / jnp.where(length > 0, length, 1.0)
    )
    score = jnp.where(viable, dist, jnp.inf)
    best = jnp.argmin(score, axis=1)
    has = viable.any(axis=1) & (w != 0)
    w = jnp.where(has, w, 0.0)
    edge = jnp.take_along_axis(ref, best[:, None], axis=1)[:, 0]
    d = jnp.take_along_axis(dist, best[:, None], axis=1)[:, 0]
    ea, eb = edge_a[edge], edge_b[edge]
    slope = pos_all[eb] - pos_all[ea]
    normal = jnp.stack([-slope[:, 1], slope[:, 0]], -1)
    normal = normal / jnp.where(has, _norm(normal), 1.0)[:, None]
    normal_force = normal * c.COLLISION_K_OBJECT * (c.COLLISION_BASE_DIST + jnp.where(has, d, 0.0))[:, None]
    unit = normal / jnp.where(has, _norm(normal), 1.0)[:, None]

    def along(v: jax.Array) -> jax.Array:
        return (unit[:, 0] * v[:, 0] + unit[:, 1] * v[:, 1])[:, None]

    damp_p = unit * (-1) * along(vel_all[pt]) * c.COLLISION_VEL_DAMPING
    damp_a = unit * along(vel_all[ea]) * c.COLLISION_VEL_DAMPING
    damp_b = unit * along(vel_all[eb]) * c.COLLISION_VEL_DAMPING
    tangent = jnp.stack([-unit[:, 1], unit[:, 0]], -1)
    projected = tangent[:, 0] * vel_all[pt, 0] + tangent[:, 1] * vel_all[pt, 1]
    flip = projected < 0
    projected = jnp.where(flip, -projected, projected)
    tangent = jnp.where(flip[:, None], -tangent, tangent)
    magnitude = _norm(normal_force)
    scale = jnp.where(has, c.DYNAMIC_FRICTION * magnitude, 1.0)
    friction = c.FRICTION * tangent * (-1) * c.DYNAMIC_FRICTION * magnitude[:, None]
    friction = friction * jnp.tanh(projected / scale)[:, None]
    w2 = w[:, None]
    n_all = pos_all.shape[0]
    idx_all = jnp.concatenate([pt, ea, eb, pt, ea, eb])
    val_all = jnp.concatenate(
        [
            w2 * (normal_force + damp_p),
            -w2 * (normal_force / 2 + damp_a / 2),
            -w2 * (normal_force / 2 + damp_b / 2),
            w2 * friction,
            -w2 * (friction / 2),
            -w2 * (friction / 2),
        ]
    )
    forces = jax.ops.segment_sum(val_all, idx_all, num_segments=n_all)[:n_p]
    return forces


def collision_forces(
    params: BodyParams, terrain: TerrainParams, state: State, max_contacts: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Contact forces on the robot, the robot voxel boxes, and an overflow flag.

    Candidates are (point, reference voxel) pairs: robot points in robot voxels, robot points in
    window terrain voxels, window terrain points in robot voxels. A pair counts if the point is
    inside the voxel, is not one of its corners, and some surface voxel having the point as a
    corner (a "main" voxel in EvoGym's terms) has a box overlapping the reference voxel's. Up to
    ``max_contacts`` such pairs are kept; each is then resolved once per main voxel, as EvoGym does.
    Global indices: robot points then terrain points, robot springs then terrain springs.
    """
    n_p = params.pos0.shape[0]
    n_m = params.edge_a.shape[0]
    pos_all = jnp.concatenate([state.pos, terrain.pos])
    vel_all = jnp.concatenate([state.vel_true, jnp.zeros_like(terrain.pos)])
    edge_a = jnp.concatenate([params.edge_a, terrain.edge_a + n_p])
    edge_b = jnp.concatenate([params.edge_b, terrain.edge_b + n_p])
    edge_surface = jnp.concatenate([params.edge_surface, terrain.edge_surface])

    corners = state.pos[params.vox_points]  # (V, 4, 2)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    surf = params.vox_surface
    n_v = surf.shape[0]

    tv, tv_valid, tp, tp_valid, window_overflow = _terrain_window(terrain, lo, hi, surf)
    t_lo, t_hi = terrain.vox_lo[tv], terrain.vox_hi[tv]
    t_corners = terrain.pos[terrain.vox_points[tv]]  # (T, 4, 2)

    # Main voxels of each candidate point and their boxes.
    r_main, r_main_ok = params.point_voxels, params.point_voxel_mask  # (P, 4)
    r_main_lo, r_main_hi = lo[r_main], hi[r_main]  # (P, 4, 2)
    t_main = terrain.point_voxels[tp]  # (Tp, 4)
    t_main_ok = terrain.point_voxel_mask[tp] & tp_valid[:, None]
    t_main_lo, t_main_hi = terrain.vox_lo[t_main], terrain.vox_hi[t_main]

    def any_main(main_ok, main_lo, main_hi, ref_lo, ref_hi):  # (N,4), (N,4,2) vs (R,2) -> (N, R)
        hit = _overlap(main_lo[:, :, None, :], main_hi[:, :, None, :], ref_lo[None, None], ref_hi[None, None])
        return (hit & main_ok[:, :, None]).any(axis=1)

    is_corner = (jnp.arange(n_p)[:, None, None] == params.vox_points[None]).any(-1)  # (P, V)
    self_pairs = (
        _inside(state.pos[:, None, :], corners[None])
        & surf[None, :]
        & ~is_corner
        & any_main(r_main_ok, r_main_lo, r_main_hi, lo, hi)
    )
    rt_pairs = (
        _inside(state.pos[:, None, :], t_corners[None])
        & tv_valid[None, :]
        & any_main(r_main_ok, r_main_lo, r_main_hi, t_lo, t_hi)
    )
    tr_pairs = (
        _inside(terrain.pos[tp][:, None, :], corners[None])
        & surf[None, :]
        & any_main(t_main_ok, t_main_lo, t_main_hi, lo, hi)
    )
    n1, n2 = self_pairs.size, rt_pairs.size
    mask = jnp.concatenate([self_pairs.ravel(), rt_pairs.ravel(), tr_pairs.ravel()])
    sel, live, count = _first_k(mask, max_contacts)

    # Decode the kept pairs.
    g_self, g_rt = sel < n1, (sel >= n1) & (sel < n1 + n2)
    g_tr = sel >= n1 + n2
    n_t = tv.shape[0]
    p_robot = jnp.where(g_self, sel // n_v, (sel - n1) // n_t)
    r_robot = jnp.where(g_self, sel % n_v, (sel - n1 - n2) % n_v)
    p_terrain = (sel - n1 - n2) // n_v
    r_terrain = (sel - n1) % n_t
    on_robot_ref = ~g_rt
    point = jnp.where(g_tr, tp[p_terrain] + n_p, p_robot)  # global
    ref_edges = jnp.where(
        on_robot_ref[:, None], params.vox_edges[r_robot], terrain.vox_edges[tv[r_terrain]] + n_m
    )
    ref_lo = jnp.where(on_robot_ref[:, None], lo[r_robot], t_lo[r_terrain])
    ref_hi = jnp.where(on_robot_ref[:, None], hi[r_robot], t_hi[r_terrain])
    main_ok = jnp.where(g_tr[:, None], t_main_ok[p_terrain], r_main_ok[p_robot])  # (K, 4)
    main_lo = jnp.where(g_tr[:, None, None], t_main_lo[p_terrain], r_main_lo[p_robot])
    main_hi = jnp.where(g_tr[:, None, None], t_main_hi[p_terrain], r_main_hi[p_robot])
    sides = jnp.asarray(_CORNER_SIDES)
    # The two sides of each main voxel meeting at the point: (K, 4 mains, 2).
    r_own = params.vox_edges[r_main[p_robot][..., None], sides[params.point_corners[p_robot]]]
    t_own = terrain.vox_edges[t_main[p_terrain][..., None], sides[terrain.point_corners[tp[p_terrain]]]] + n_m
    own = jnp.where(g_tr[:, None, None], t_own, r_own)
    valid = live[:, None] & main_ok & _overlap(main_lo, main_hi, ref_lo[:, None], ref_hi[:, None])
    weight = jnp.where(g_self, 2.0, 1.0).astype(state.pos.dtype)
    k4 = max_contacts * 4
    pt = jnp.repeat(point, 4)
    own = own.reshape(k4, 2)
    ref = jnp.repeat(ref_edges, 4, axis=0)  # (K*4, 4)
    w = jnp.where(valid.reshape(k4), jnp.repeat(weight, 4), 0.0)

    viable = edge_surface[ref] & (
        _intersecting(pos_all, edge_a, edge_b, own[:, :1], ref)
        | _intersecting(pos_all, edge_a, edge_b, own[:, 1:], ref)
    )
    forces = _contact_forces(pos_all, vel_all, edge_a, edge_b, pt, ref, viable, w, n_p)
    overflow = (count > max_contacts) | window_overflow
    return forces, (lo, hi), overflow


def is_unstable(params: BodyParams, boxes: tuple[jax.Array, jax.Array]) -> jax.Array:
    """EvoGym's instability rule (see the reference)."""
    lo, hi = boxes
    surf = params.vox_surface
    overlap = _overlap(lo[:, None], hi[:, None], lo[None], hi[None]) & surf[:, None] & surf[None, :]
    gap = jnp.abs(params.vox_xy[:, None, :] - params.vox_xy[None, :, :])
    far = ~((gap[..., 0] < 1.001) & (gap[..., 1] < 1.001))
    return (overlap & far).sum() > surf.sum()


def _slope(params: BodyParams, pos: jax.Array, vel: jax.Array, rest: jax.Array, contact: jax.Array):
    a, b = params.edge_a, params.edge_b
    q = pos[a] - pos[b]
    dist = jnp.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
    safe = jnp.where(params.edge_k != 0, dist, 1.0)
    spring = q * ((dist - rest) * params.edge_k / safe)[:, None]
    n_p = pos.shape[0]
    force = jax.ops.segment_sum(jnp.concatenate([-spring, spring]), jnp.concatenate([a, b]), num_segments=n_p)
    force = force + vel * (-c.VISCOUS_DRAG)
    force = force.at[:, 1].add(c.POINT_MASS * (-c.GRAVITY))
    force = force + contact
    below = pos[:, 1] < 0
    normal = jnp.where(below, pos[:, 1], 0.0) * (-c.COLLISION_K_GROUND)
    force = force.at[:, 1].add(normal)
    slide = jnp.tanh(vel[:, 0] * normal * c.DYNAMIC_FRICTION)
    force = force.at[:, 0].add((-10 * c.DYNAMIC_FRICTION) * (normal * jnp.where(below, slide, 0.0)))
    live = params.point_mask[:, None]
    return jnp.where(live, vel, 0.0), jnp.where(live, force / c.POINT_MASS, 0.0)


def _strain_limits(params: BodyParams, pos: jax.Array) -> jax.Array:
    a, b, rest = params.edge_a, params.edge_b, params.edge_length
    real = params.edge_k != 0
    q = pos[a] - pos[b]
    dist = jnp.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
    safe = jnp.where(real, dist, 1.0)
    over = (dist - rest * (1 + c.STRAIN_LIMIT)) / (safe * 2)
    under = (dist - rest * (1 - c.STRAIN_LIMIT)) / (safe * 2)
    stress = dist / rest
    over_fix = jnp.where(((stress > (1 + c.STRAIN_LIMIT)) & real)[:, None], q * over[:, None], 0.0)
    under_fix = jnp.where(((stress < (1 - c.STRAIN_LIMIT)) & real)[:, None], q * under[:, None], 0.0)
    fix = (over_fix + under_fix) * c.STRAIN_RELAX
    n_p = pos.shape[0]
    pos = pos + jax.ops.segment_sum(jnp.concatenate([-fix, fix]), jnp.concatenate([a, b]), num_segments=n_p)

    def wave(i: int, pos: jax.Array) -> jax.Array:
        e, live = params.waves[i], params.wave_mask[i]
        wa, wb, wl = a[e], b[e], rest[e]
        q = pos[wa] - pos[wb]
        dist = jnp.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
        safe = jnp.where(live, dist, 1.0)
        over = (dist - wl * (1 + c.STRAIN_LIMIT_RIGID)) / (safe * 2)
        under = (dist - wl * (1 - c.STRAIN_LIMIT_RIGID)) / (safe * 2)
        stress = dist / wl
        over_fix = jnp.where((stress < (1 + c.STRAIN_LIMIT_RIGID))[:, None], 0.0, q * over[:, None])
        under_fix = jnp.where((stress > (1 - c.STRAIN_LIMIT_RIGID))[:, None], 0.0, q * under[:, None])
        fix = jnp.where(live[:, None], (over_fix + under_fix) * c.STRAIN_RELAX_RIGID, 0.0)
        # Entries of one wave share no point, so these scatters only ever touch a point once.
        return pos.at[wa].add(-fix).at[wb].add(fix)

    return jax.lax.fori_loop(0, params.waves.shape[0], wave, pos)


def substep(
    params: BodyParams, terrain: TerrainParams, state: State, goal: jax.Array, max_contacts: int = 64
) -> tuple[State, jax.Array, jax.Array]:
    """One ``Environment::step``: new state, instability flag, overflow flag."""
    contact, boxes, overflow = collision_forces(params, terrain, state, max_contacts)
    a, b = params.edge_a, params.edge_b
    q = state.pos[a] - state.pos[b]
    dist = jnp.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
    rest = dist + (goal - dist) * c.ACTUATOR_CONVERGENCE
    dt = c.DT
    x0, v0 = state.pos, state.vel
    k1x, k1v = (s * dt for s in _slope(params, x0, v0, rest, contact))
    k2x, k2v = (s * dt for s in _slope(params, x0 + k1x * 0.5, v0 + k1v * 0.5, rest, contact))
    k3x, k3v = (s * dt for s in _slope(params, x0 + k2x * 0.5, v0 + k2v * 0.5, rest, contact))
    k4x, k4v = (s * dt for s in _slope(params, x0 + k3x, v0 + k3v, rest, contact))
    pos = x0 + (k1x + 2 * k2x + 2 * k3x + k4x) / 6
    vel = v0 + (k1v + 2 * k2v + 2 * k3v + k4v) / 6
    pos = _strain_limits(params, pos)
    vel_true = (pos - x0) / dt
    return State(pos=pos, vel=vel, vel_true=vel_true), is_unstable(params, boxes), overflow


def env_step(
    params: BodyParams, terrain: TerrainParams, state: State, action: jax.Array, max_contacts: int = 64
) -> tuple[State, jax.Array, jax.Array]:
    """30 substeps under one action: (state, unstable, overflow).

    On instability EvoGym stops mid-step and keeps its last snapshot, so the returned state is
    then the state before the step (what EvoGym's observations and rewards see).
    """
    action = jnp.clip(action, c.ACTION_LOW, c.ACTION_HIGH)
    goal = goal_lengths(params, action)

    def body(_: int, carry: tuple[State, jax.Array, jax.Array]) -> tuple[State, jax.Array, jax.Array]:
        current, unstable, overflow = carry
        new, now_unstable, now_overflow = substep(params, terrain, current, goal, max_contacts)
        # After EvoGym stops, nothing moves: keep the state frozen for the remaining substeps.
        new = jax.tree.map(lambda x, y: jnp.where(unstable, x, y), current, new)
        return new, unstable | now_unstable, overflow | (now_overflow & ~unstable)

    false = jnp.zeros((), bool)
    final, unstable, overflow = jax.lax.fori_loop(0, c.SUBSTEPS, body, (state, false, false))
    final = jax.tree.map(lambda x, y: jnp.where(unstable, x, y), state, final)
    return final, unstable, overflow
