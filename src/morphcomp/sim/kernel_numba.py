"""EvoGym 2.0.0's env step as a compiled CPU kernel (Numba), over the JAX path's padded arrays.

The algorithm is :mod:`morphcomp.sim.reference`'s, written as plain loops so that only real work is
done: springs are visited once each, and the collision search visits only voxel pairs that can
touch, with no fixed contact slots and so no overflow:

- robot with itself: every ordered pair of distinct surface voxels whose boxes overlap (weight 2,
  as EvoGym visits each pair in both orders);
- robot with terrain: for each robot surface voxel, the terrain surface voxels binned in the world
  columns its box spans (plus one either side, for rounding), tested box against box; each
  overlapping pair is resolved both ways round (weight 1).

Those candidates come from Verlet neighbour lists with a skin, as in molecular dynamics: the voxel
pairs whose boxes lie within the skin of each other are listed once, and the list is rebuilt only
after some point has moved half the skin, so most substeps test a few dozen listed pairs instead of
every pair. The lists keep the full search's pair order and are exact (no pair it would find
overlapping is missing), so the contact sums, and the instability count taken from the same list,
are bit for bit those of the full search (``tests/test_kernel_fixture.py``).

Contact forces are summed in a fixed order: self pairs (main voxel slot, then reference slot),
then robot-in-terrain pairs, then terrain-in-robot pairs (robot slot, then column, then the
column's voxels), each contact adding to its point and then to the two ends of its edge. Spring
and strain-limit sums follow the reference's order (all ``a`` ends in spring order, then all
``b`` ends), so that part is bit-identical to it; each point adds its own springs from a list in
that order (:func:`build_incidence`), in a register rather than through memory. Every spring
pass gathers the springs' end differences into contiguous rows first, so that the square roots
and divisions run packed (``vsqrtpd``/``vdivpd``), which changes no bit: both are correctly
rounded.

:func:`env_step` runs one env step (30 substeps) for N independent robots in parallel (``prange``
over contiguous chunks of robots, each of which allocates its scratch and copies the terrain into
its tables once); :func:`env_step_callback` calls it from JAX through :mod:`morphcomp.sim.host_call`, so
:class:`morphcomp.sim.env.BatchedTask` keeps its pure, jittable, vmappable API on this backend. The
JAX path (:mod:`morphcomp.sim.batched`) stays the one for GPUs.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from numba import get_num_threads, njit, prange

from morphcomp.sim import batched as bt
from morphcomp.sim import constants as c
from morphcomp.sim.host_call import host_call
from morphcomp.sim.neighbours_numba import (
    BOX_MARGIN,
    build_neighbours,
    contact_pairs,
    needs_rebuild,
    voxel_boxes,
)
from morphcomp.sim.springs_numba import build_incidence, gather_differences, slope, strain_limits

_DT = c.DT
_K_OBJECT = c.COLLISION_K_OBJECT
_DAMPING = c.COLLISION_VEL_DAMPING
_BASE_DIST = c.COLLISION_BASE_DIST
_DYN_FRICTION = c.DYNAMIC_FRICTION
_FRICTION = c.FRICTION
_CONVERGENCE = c.ACTUATOR_CONVERGENCE
_PARALLEL_TOL = c.PARALLEL_TOL
_DEGENERATE_EDGE = c.DEGENERATE_EDGE
_DEGENERATE_DIST = c.DEGENERATE_DIST
_SUBSTEPS = c.SUBSTEPS
_LOW, _HIGH = c.ACTION_LOW, c.ACTION_HIGH
# The two sides of a voxel meeting at each corner (TL, TR, BR, BL): side slots top 0, right 1, bottom 2, left 3.
_CORNER_SIDES = bt._CORNER_SIDES.astype(np.int64)
# Verlet skin of the contact neighbour lists (metres): pairs of voxel boxes within it are listed, and
# the lists are rebuilt once some point has moved half of it. See docs/simulator.md for the sweep.
DEFAULT_SKIN = 0.01
# Chunks of robots per thread: each allocates its scratch once; more than one evens out the load.
_CHUNKS_PER_THREAD = 4
# IEEE division, as in the spring passes (:mod:`morphcomp.sim.springs_numba`).
_kernel_jit = njit(cache=True, error_model="numpy")


@njit(cache=True, error_model="numpy", inline="always")
def _contact(ax, ay, bx, by, dist, vpx, vpy, vax, vay, vbx, vby):
    """The penalty force on a point at ``dist`` inside the spring a→b, the velocity damping of the
    point and of the spring's two ends, and the friction on the point: EvoGym's arithmetic, in its
    order. Scalars only, and inlined, so that the pair loop pays no call."""
    nx, ny = -(by - ay), bx - ax
    norm = math.sqrt(nx * nx + ny * ny)
    nx, ny = nx / norm, ny / norm
    gap = _BASE_DIST + dist
    fx, fy = nx * _K_OBJECT * gap, ny * _K_OBJECT * gap
    norm = math.sqrt(nx * nx + ny * ny)
    ux, uy = nx / norm, ny / norm
    along_p = ux * vpx + uy * vpy
    along_a = ux * vax + uy * vay
    along_b = ux * vbx + uy * vby
    dpx, dpy = ux * (-1) * along_p * _DAMPING, uy * (-1) * along_p * _DAMPING
    dax, day = ux * along_a * _DAMPING, uy * along_a * _DAMPING
    dbx, dby = ux * along_b * _DAMPING, uy * along_b * _DAMPING
    tx, ty = -uy, ux
    projected = tx * vpx + ty * vpy
    if projected < 0:
        projected = -projected
        tx, ty = -tx, -ty
    magnitude = math.sqrt(fx * fx + fy * fy)
    scale = _DYN_FRICTION * magnitude
    slip = math.tanh(projected / scale)
    frx = _FRICTION * tx * (-1) * _DYN_FRICTION * magnitude * slip
    fry = _FRICTION * ty * (-1) * _DYN_FRICTION * magnitude * slip
    return fx, fy, dpx, dpy, dax, day, dbx, dby, frx, fry


@_kernel_jit
def _resolve(mv, rv, weight, n_p, pts, vel, forces, ga, gb, gsurf, gvp, gve, corner_sides):
    """``resolve_boxel_collisions(main, ref)`` for main voxel mv and reference voxel rv, in the global
    tables (robot slots then terrain voxels; robot points then terrain points; robot springs then
    terrain springs), adding ``weight`` times the forces on robot points (global index < n_p)."""
    r0, r1, r2, r3 = gvp[rv, 0], gvp[rv, 1], gvp[rv, 2], gvp[rv, 3]
    c0x, c0y = pts[r0, 0], pts[r0, 1]
    c1x, c1y = pts[r1, 0], pts[r1, 1]
    c2x, c2y = pts[r2, 0], pts[r2, 1]
    c3x, c3y = pts[r3, 0], pts[r3, 1]
    for k in range(4):
        p = gvp[mv, k]
        if p in (r0, r1, r2, r3):
            continue
        px, py = pts[p, 0], pts[p, 1]
        tlx, tly = c0x - px, c0y - py
        trx, try_ = c1x - px, c1y - py
        brx, bry = c2x - px, c2y - py
        blx, bly = c3x - px, c3y - py
        a = tlx * try_ - tly * trx
        b = trx * bry - try_ * brx
        cc = brx * tly - bry * tlx
        d = tlx * bly - tly * blx
        e = blx * bry - bly * brx
        if not ((cc * a >= 0.0 and cc * b >= 0.0) or (cc * d >= 0.0 and cc * e >= 0.0)):
            continue
        best = -1
        best_dist = np.inf
        for r in range(4):
            edge = gve[rv, r]
            if not gsurf[edge]:
                continue
            ra, rb = ga[edge], gb[edge]
            a2x, a2y = pts[ra, 0], pts[ra, 1]
            d2x, d2y = pts[rb, 0] - a2x, pts[rb, 1] - a2y
            crossing = False
            for j in range(2):
                own = gve[mv, corner_sides[k, j]]
                oa, ob = ga[own], gb[own]
                a1x, a1y = pts[oa, 0], pts[oa, 1]
                d1x, d1y = pts[ob, 0] - a1x, pts[ob, 1] - a1y
                det = -d1x * d2y + d2x * d1y
                if abs(det) < _PARALLEL_TOL:
                    continue
                x_diff = a2x - a1x
                y_diff = a2y - a1y
                t = (-d2y * x_diff + d2x * y_diff) / det
                s = (-d1y * x_diff + d1x * y_diff) / det
                if t >= 0 and t <= 1 and s >= 0 and s <= 1:
                    crossing = True
                    break
            if not crossing:
                continue
            length = math.sqrt(d2x * d2x + d2y * d2y)
            if length < _DEGENERATE_EDGE:
                dist = _DEGENERATE_DIST
            else:
                sx, sy = px - a2x, py - a2y
                dist = abs(d2x * sy - sx * d2y) / length
            if dist < best_dist:
                best, best_dist = edge, dist
        if best < 0:
            continue
        ea, eb = ga[best], gb[best]
        fx, fy, dpx, dpy, dax, day, dbx, dby, frx, fry = _contact(
            pts[ea, 0], pts[ea, 1], pts[eb, 0], pts[eb, 1], best_dist,
            vel[p, 0], vel[p, 1], vel[ea, 0], vel[ea, 1], vel[eb, 0], vel[eb, 1],
        )  # fmt: skip
        if p < n_p:
            forces[p, 0] += weight * (fx + dpx)
            forces[p, 1] += weight * (fy + dpy)
        if ea < n_p:
            forces[ea, 0] += -weight * (fx / 2 + dax / 2)
            forces[ea, 1] += -weight * (fy / 2 + day / 2)
        if eb < n_p:
            forces[eb, 0] += -weight * (fx / 2 + dbx / 2)
            forces[eb, 1] += -weight * (fy / 2 + dby / 2)
        if p < n_p:
            forces[p, 0] += weight * frx
            forces[p, 1] += weight * fry
        if ea < n_p:
            forces[ea, 0] += -weight * (frx / 2)
            forces[ea, 1] += -weight * (fry / 2)
        if eb < n_p:
            forces[eb, 0] += -weight * (frx / 2)
            forces[eb, 1] += -weight * (fry / 2)


@_kernel_jit
def _collisions(n_p, n_pairs, pairs, pts, vel, forces, glo, ghi, ga, gb, gsurf, gvp, gve, corner_sides):
    """Contact forces on the robot (into ``forces``, zeroed here) from the overlapping voxel pairs.

    Helpers taking arrays are kept out of the pair loop on purpose: each such call costs Numba
    reference-count updates (about 30 ns), more than the filter itself.
    """
    forces[:] = 0.0
    for q in range(n_pairs):
        main, ref = pairs[q, 0], pairs[q, 1]
        # Cheap, conservative filter: some corner of main not shared with ref lies in ref's box
        # widened by BOX_MARGIN (EvoGym's cross-product test can only err by rounding).
        candidate = False
        for k in range(4):
            if not (pairs[q, 3] >> k) & 1:
                continue
            p = gvp[main, k]
            if (
                glo[ref, 0] - BOX_MARGIN <= pts[p, 0] <= ghi[ref, 0] + BOX_MARGIN
                and glo[ref, 1] - BOX_MARGIN <= pts[p, 1] <= ghi[ref, 1] + BOX_MARGIN
            ):
                candidate = True
                break
        if candidate:
            _resolve(main, ref, float(pairs[q, 2]), n_p, pts, vel, forces, ga, gb, gsurf, gvp, gve,
                     corner_sides)  # fmt: skip


@_kernel_jit
def _env_step_one(pos, vel, vel_true, action, point_mask, edge_a, edge_b, edge_length, edge_k, drive,
                  drive_count, act_mask, vox_points, vox_edges, vox_surface, vox_xy, edge_surface, waves,
                  wave_mask, columns, first_column, corner_sides, skin, pts, vel_all, ga, gb, gsurf, gvp,
                  gve, glo, ghi, point_work, kx, kv, spring_vectors, spring_scalars, incidence, self_pairs, self_far,
                  terrain_start, terrain_slots, pairs, out_pos, out_vel, out_vel_true):  # fmt: skip
    """One env step of one robot into the out arrays; returns EvoGym's instability flag.

    Everything else it writes is scratch that the caller allocated once for many robots: the robot's
    rows of the global tables (the caller fills the terrain's rows once), and per-point, per-spring and
    neighbour-list work arrays. The robot's positions and true velocities live in their rows of the
    global tables (``pts``, ``vel_all``), where the collision search reads them.
    """
    n_p = pos.shape[0]
    n_m = edge_a.shape[0]
    n_v = vox_points.shape[0]
    x, v_true = pts[:n_p], vel_all[:n_p]
    v, x0, xs, vs, contact, built_at = point_work[0], point_work[1], point_work[2], point_work[3], \
        point_work[4], point_work[5]  # fmt: skip
    goal, rest = spring_scalars[0], spring_scalars[1]
    start, mid, cursor, incident = incidence[: n_p + 1], incidence[n_p + 1 : 2 * n_p + 1], \
        incidence[2 * n_p + 1 : 3 * n_p + 1], incidence[3 * n_p + 1 :]  # fmt: skip
    build_incidence(n_p, edge_a, edge_b, edge_k, start, mid, cursor, incident)
    for e in range(n_m):
        total = 0.0
        for j in range(drive.shape[1]):
            if act_mask[j] and drive[e, j] != 0:
                total += drive[e, j] * min(max(action[j], _LOW), _HIGH)
        if drive_count[e] > 0:
            goal[e] = total * (edge_length[e] / drive_count[e])
        else:
            goal[e] = edge_length[e]
    x[:] = pos
    v[:] = vel
    v_true[:] = vel_true
    ga[:n_m], gb[:n_m], gsurf[:n_m] = edge_a, edge_b, edge_surface
    gvp[:n_v], gve[:n_v] = vox_points, vox_edges
    n_surface = 0
    for i in range(n_v):
        n_surface += vox_surface[i]
    n_self = 0
    for substep in range(_SUBSTEPS):
        voxel_boxes(n_v, vox_surface, pts, gvp, glo, ghi)
        if substep == 0 or needs_rebuild(x, built_at, 0.5 * skin - BOX_MARGIN):
            n_self = build_neighbours(n_v, vox_surface, vox_xy, gvp, glo, ghi, columns, first_column, skin,
                                       self_pairs, self_far, terrain_start, terrain_slots)  # fmt: skip
            built_at[:] = x
        n_pairs, far = contact_pairs(n_v, vox_surface, glo, ghi, columns, first_column, n_self, self_pairs,
                                      self_far, terrain_start, terrain_slots, pairs)  # fmt: skip
        # EvoGym's is_any_robot_self_colliding: overlapping non-neighbour pairs outnumber surface voxels.
        if far > n_surface:
            out_pos[:] = pos
            out_vel[:] = vel
            out_vel_true[:] = vel_true
            return True
        _collisions(
            n_p, n_pairs, pairs, pts, vel_all, contact, glo, ghi, ga, gb, gsurf, gvp, gve, corner_sides
        )
        qx, qy = spring_vectors[0], spring_vectors[1]
        gather_differences(x, edge_a, edge_b, qx, qy)
        for e in range(n_m):
            dist = math.sqrt(qx[e] * qx[e] + qy[e] * qy[e])
            moved = dist + (goal[e] - dist) * _CONVERGENCE
            rest[e] = moved if edge_k[e] != 0 else edge_length[e]
        x0[:] = x
        for stage in range(4):
            if stage == 0:
                xs[:] = x0
                vs[:] = v
            else:
                half = 0.5 if stage < 3 else 1.0
                for p in range(n_p):
                    for k in range(2):
                        if half == 1.0:
                            xs[p, k] = x0[p, k] + kx[stage - 1, p, k]
                            vs[p, k] = v[p, k] + kv[stage - 1, p, k]
                        else:
                            xs[p, k] = x0[p, k] + kx[stage - 1, p, k] * 0.5
                            vs[p, k] = v[p, k] + kv[stage - 1, p, k] * 0.5
            slope(xs, vs, rest, contact, edge_a, edge_b, edge_k, point_mask, spring_vectors, start, mid, incident, kx[stage],
                   kv[stage])  # fmt: skip
        for p in range(n_p):
            for k in range(2):
                x[p, k] = x0[p, k] + (kx[0, p, k] + 2 * kx[1, p, k] + 2 * kx[2, p, k] + kx[3, p, k]) / 6
                v[p, k] = v[p, k] + (kv[0, p, k] + 2 * kv[1, p, k] + 2 * kv[2, p, k] + kv[3, p, k]) / 6
        strain_limits(x, edge_a, edge_b, edge_length, edge_k, waves, wave_mask, spring_vectors, start, mid,
                       incident)  # fmt: skip
        for p in range(n_p):
            for k in range(2):
                v_true[p, k] = (x[p, k] - x0[p, k]) / _DT
    out_pos[:] = x
    out_vel[:] = v
    out_vel_true[:] = v_true
    return False


@_kernel_jit
def _robot_scratch(n_p, n_m, n_v, tpos, t_edge_a, t_edge_b, t_edge_surface, t_vox_points, t_vox_edges, t_lo,
                   t_hi, n_slots):  # fmt: skip
    """The scratch of :func:`_env_step_one` for robots padded to (n_p points, n_m springs, n_v voxels),
    with the terrain's rows of the global tables filled in: allocated once, reused for many robots."""
    n_t, m_t, v_t = tpos.shape[0], t_edge_a.shape[0], t_vox_points.shape[0]
    # Global tables for the collision search: robot rows then terrain rows (indices shifted).
    pts = np.empty((n_p + n_t, 2))
    pts[n_p:] = tpos
    vel_all = np.zeros((n_p + n_t, 2))
    ga = np.empty(n_m + m_t, np.int64)
    gb = np.empty(n_m + m_t, np.int64)
    gsurf = np.empty(n_m + m_t, np.bool_)
    ga[n_m:], gb[n_m:], gsurf[n_m:] = t_edge_a + n_p, t_edge_b + n_p, t_edge_surface
    gvp = np.empty((n_v + v_t, 4), np.int64)
    gve = np.empty((n_v + v_t, 4), np.int64)
    gvp[n_v:], gve[n_v:] = t_vox_points + n_p, t_vox_edges + n_m
    glo = np.zeros((n_v + v_t, 2))
    ghi = np.zeros((n_v + v_t, 2))
    glo[n_v:], ghi[n_v:] = t_lo, t_hi
    point_work = np.empty((6, n_p, 2))
    kx = np.empty((4, n_p, 2))
    kv = np.empty((4, n_p, 2))
    spring_vectors = np.empty((6, n_m))
    spring_scalars = np.empty((2, n_m))
    incidence = np.empty(3 * n_p + 1 + 2 * n_m, np.int64)
    self_pairs = np.empty((n_v * n_v, 3), np.int64)
    self_far = np.empty(n_v * n_v, np.int64)
    terrain_start = np.empty(n_v + 1, np.int64)
    terrain_slots = np.empty(n_v * n_slots, np.int64)
    pairs = np.empty((n_v * n_v + 2 * n_v * n_slots, 4), np.int64)
    return (pts, vel_all, ga, gb, gsurf, gvp, gve, glo, ghi, point_work, kx, kv, spring_vectors, spring_scalars, incidence,
            self_pairs, self_far, terrain_start, terrain_slots, pairs)  # fmt: skip


@njit(cache=True, parallel=True, error_model="numpy")
def _env_step_batch(pos, vel, vel_true, action, point_mask, edge_a, edge_b, edge_length, edge_k, drive,
                    drive_count, act_mask, vox_points, vox_edges, vox_surface, vox_xy, edge_surface, waves,
                    wave_mask, tpos, t_edge_a, t_edge_b, t_edge_surface, t_vox_points, t_vox_edges, t_lo,
                    t_hi, columns, first_column, corner_sides, skin, n_chunks, out_pos, out_vel,
                    out_vel_true, unstable):  # fmt: skip
    n = pos.shape[0]
    n_p, n_m, n_v = pos.shape[1], edge_a.shape[1], vox_points.shape[1]
    # Robots in contiguous chunks, so that each chunk allocates its scratch and copies the terrain
    # into its global tables once, however many robots it steps.
    for chunk in prange(n_chunks):
        (pts, vel_all, ga, gb, gsurf, gvp, gve, glo, ghi, point_work, kx, kv, spring_vectors, spring_scalars, incidence,
         self_pairs, self_far, terrain_start, terrain_slots, pairs) = _robot_scratch(
            n_p, n_m, n_v, tpos, t_edge_a, t_edge_b, t_edge_surface, t_vox_points, t_vox_edges, t_lo, t_hi,
            columns.size)  # fmt: skip
        for i in range(chunk * n // n_chunks, (chunk + 1) * n // n_chunks):
            unstable[i] = _env_step_one(pos[i], vel[i], vel_true[i], action[i], point_mask[i], edge_a[i],
                                        edge_b[i], edge_length[i], edge_k[i], drive[i], drive_count[i],
                                        act_mask[i], vox_points[i], vox_edges[i], vox_surface[i], vox_xy[i],
                                        edge_surface[i], waves[i], wave_mask[i], columns, first_column,
                                        corner_sides, skin, pts, vel_all, ga, gb, gsurf, gvp, gve, glo, ghi,
                                        point_work, kx, kv, spring_vectors, spring_scalars, incidence, self_pairs,
                                        self_far, terrain_start, terrain_slots, pairs, out_pos[i],
                                        out_vel[i], out_vel_true[i])  # fmt: skip


# Body fields the kernel reads, in its argument order, with the dtypes it is compiled for: those of
# ``batched.body_params``, so that a vmapped call hands JAX's buffers over without a copy.
_BODY_FIELDS = (
    ("point_mask", np.bool_),
    ("edge_a", np.int32),
    ("edge_b", np.int32),
    ("edge_length", np.float64),
    ("edge_k", np.float64),
    ("drive", np.float64),
    ("drive_count", np.float64),
    ("act_mask", np.bool_),
    ("vox_points", np.int32),
    ("vox_edges", np.int32),
    ("vox_surface", np.bool_),
    ("vox_xy", np.int32),
    ("edge_surface", np.bool_),
    ("waves", np.int32),
    ("wave_mask", np.bool_),
)


def host_terrain(terrain: bt.TerrainParams) -> tuple:
    """The terrain arrays the kernel reads, as contiguous NumPy arrays, in its argument order."""
    return (
        np.ascontiguousarray(terrain.pos, np.float64),
        np.ascontiguousarray(terrain.edge_a, np.int64),
        np.ascontiguousarray(terrain.edge_b, np.int64),
        np.ascontiguousarray(terrain.edge_surface, np.bool_),
        np.ascontiguousarray(terrain.vox_points, np.int64),
        np.ascontiguousarray(terrain.vox_edges, np.int64),
        np.ascontiguousarray(terrain.vox_lo, np.float64),
        np.ascontiguousarray(terrain.vox_hi, np.float64),
        np.ascontiguousarray(terrain.columns, np.int64),
        float(terrain.first_column),
        _CORNER_SIDES,
    )


def env_step(
    body: dict[str, np.ndarray], terrain: tuple, pos: np.ndarray, vel: np.ndarray, vel_true: np.ndarray,
    action: np.ndarray, skin: float = DEFAULT_SKIN,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One env step for N robots in parallel, on NumPy arrays with a leading robot axis.

    Args:
        body: the :class:`~morphcomp.sim.batched.BodyParams` fields of ``_BODY_FIELDS``, each (N, ...).
        terrain: :func:`host_terrain` of the task's terrain.
        pos, vel, vel_true: (N, P, 2) state.
        action: (N, A) padded actions (clipped here).
        skin: the contact neighbour lists' skin in metres; any positive value gives the same results
            (the lists are exact), only the speed changes.

    Returns:
        (pos, vel, vel_true, unstable): the new state, or the old one where unstable (EvoGym keeps
        its last snapshot), and the (N,) instability flags.
    """
    n = pos.shape[0]
    pos = np.ascontiguousarray(pos, np.float64)
    vel = np.ascontiguousarray(vel, np.float64)
    vel_true = np.ascontiguousarray(vel_true, np.float64)
    action = np.ascontiguousarray(action, np.float64)
    fields = [np.ascontiguousarray(body[name], dtype) for name, dtype in _BODY_FIELDS]
    out = np.empty_like(pos), np.empty_like(pos), np.empty_like(pos)
    unstable = np.zeros(n, np.bool_)
    _env_step_batch(pos, vel, vel_true, action, *fields, *terrain, skin, min(n, _CHUNKS_PER_THREAD * get_num_threads()), *out,
                    unstable)  # fmt: skip
    return (*out, unstable)


def env_step_callback(
    terrain: tuple, params: bt.BodyParams, state: bt.State, action: jax.Array
) -> tuple[bt.State, jax.Array, jax.Array]:
    """:func:`morphcomp.sim.batched.env_step` on this kernel, through :func:`~morphcomp.sim.host_call.host_call`.

    Same signature and results as the JAX function (``overflow`` is always False: the kernel has no
    fixed contact slots), jittable and vmappable (vmapped calls reach the kernel as one batch).
    """
    names = [name for name, _ in _BODY_FIELDS]
    dtype = state.pos.dtype

    def host(pos, vel, vel_true, action, *fields):
        lead = pos.shape[:-2]
        flat = [np.asarray(x).reshape(-1, *np.shape(x)[len(lead) :]) for x in (pos, vel, vel_true, action)]
        body = {
            name: np.asarray(f).reshape(-1, *np.shape(f)[len(lead) :])
            for name, f in zip(names, fields, strict=True)
        }
        p, v, vt, unstable = env_step(body, terrain, *flat)
        shape = pos.shape
        return (
            p.reshape(shape).astype(dtype, copy=False),
            v.reshape(shape).astype(dtype, copy=False),
            vt.reshape(shape).astype(dtype, copy=False),
            unstable.reshape(lead),
        )

    shapes = (
        jax.ShapeDtypeStruct(state.pos.shape, dtype),
        jax.ShapeDtypeStruct(state.pos.shape, dtype),
        jax.ShapeDtypeStruct(state.pos.shape, dtype),
        jax.ShapeDtypeStruct(state.pos.shape[:-2], np.bool_),
    )
    args = (state.pos, state.vel, state.vel_true, action, *(getattr(params, name) for name in names))
    pos, vel, vel_true, unstable = host_call(host, shapes, *args, vmap_method="broadcast_all")
    return bt.State(pos=pos, vel=vel, vel_true=vel_true), unstable, jax.numpy.zeros_like(unstable)
