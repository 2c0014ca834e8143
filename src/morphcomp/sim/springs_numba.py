"""The spring passes of the Numba kernel (:mod:`morphcomp.sim.kernel_numba`): RK4 slopes and strain
limits, in the NumPy reference's order, bit for bit.

Every pass first gathers the springs' end differences into contiguous rows, the only step that
indexes points, so that the square roots and divisions after it run packed (``vsqrtpd``/``vdivpd``
on 4 springs with AVX2, 8 with AVX-512); both are correctly rounded, so packing changes no bit.
Each point then adds its own springs from a list (:func:`build_incidence`) in the reference's order
(every ``a`` end in spring order, then every ``b`` end), in a register rather than through memory.
"""

from __future__ import annotations

import math

from numba import njit

from morphcomp.sim import constants as c

_DT = c.DT
_MASS = c.POINT_MASS
_DRAG = c.VISCOUS_DRAG
_GRAVITY = c.GRAVITY
_K_GROUND = c.COLLISION_K_GROUND
_DYN_FRICTION = c.DYNAMIC_FRICTION
_LIMIT = c.STRAIN_LIMIT
_LIMIT_RIGID = c.STRAIN_LIMIT_RIGID
_RELAX = c.STRAIN_RELAX
_RELAX_RIGID = c.STRAIN_RELAX_RIGID
# IEEE division (x/0 is inf or nan) instead of Python's ZeroDivisionError check, whose branch keeps
# LLVM from packing the spring loops; no division here has a zero divisor on a valid body.
_jit = njit(cache=True, error_model="numpy")


@_jit
def gather_differences(pos, edge_a, edge_b, qx, qy):
    """Each spring's end difference ``pos[a] - pos[b]`` into the contiguous rows (qx, qy).

    This is the only spring pass that indexes points; the dear arithmetic then runs on contiguous
    rows, which LLVM packs (``vsqrtpd``/``vdivpd`` on 4 springs with AVX2, 8 with AVX-512)."""
    for e in range(edge_a.shape[0]):
        a, b = edge_a[e], edge_b[e]
        qx[e] = pos[a, 0] - pos[b, 0]
        qy[e] = pos[a, 1] - pos[b, 1]


@_jit
def build_incidence(n_p, edge_a, edge_b, edge_k, start, mid, cursor, incident):
    """Each point's springs, in the order the reference sums them into it: the springs whose ``a``
    end it is (in spring order), then those whose ``b`` end it is. Point p's are
    ``incident[start[p]:mid[p]]`` (a ends) and ``incident[mid[p]:start[p + 1]]`` (b ends);
    ``cursor`` is scratch.

    Summing a point's springs from this list keeps the reference's order, but adds in a register:
    a spring loop that adds into its ends' rows waits on each store before the next add to the
    same point, and that, not the arithmetic, bounded the spring sums."""
    start[: n_p + 1] = 0
    mid[:n_p] = 0
    for e in range(edge_a.shape[0]):
        if edge_k[e] != 0:
            start[edge_a[e] + 1] += 1
            start[edge_b[e] + 1] += 1
            mid[edge_a[e]] += 1
    for q in range(n_p):
        start[q + 1] += start[q]
        mid[q] += start[q]
        cursor[q] = start[q]
    for e in range(edge_a.shape[0]):
        if edge_k[e] != 0:
            incident[cursor[edge_a[e]]] = e
            cursor[edge_a[e]] += 1
    cursor[:n_p] = mid[:n_p]
    for e in range(edge_a.shape[0]):
        if edge_k[e] != 0:
            incident[cursor[edge_b[e]]] = e
            cursor[edge_b[e]] += 1


@njit(cache=True, error_model="numpy", inline="always")
def _incident_sum(x, y, values_x, values_y, p, start, mid, incident):
    """(x, y) less the values of the springs whose ``a`` end point p is, then plus those whose ``b``
    end it is, each in spring order: the reference's order of adding springs into a point."""
    for j in range(start[p], mid[p]):
        x -= values_x[incident[j]]
        y -= values_y[incident[j]]
    for j in range(mid[p], start[p + 1]):
        x += values_x[incident[j]]
        y += values_y[incident[j]]
    return x, y


@_jit
def slope(pos, vel, rest, contact, edge_a, edge_b, edge_k, point_mask, springs, start, mid, incident, kx,
           kv):  # fmt: skip
    """``get_pos_vel_slope`` times dt into (kx, kv); ``springs`` is (4, springs) scratch, and
    (start, mid, incident) is :func:`build_incidence`'s."""
    n_p = pos.shape[0]
    n_m = edge_a.shape[0]
    qx, qy, force_x, force_y = springs[0], springs[1], springs[2], springs[3]
    gather_differences(pos, edge_a, edge_b, qx, qy)
    for e in range(n_m):  # packed; padding springs (k = 0) compute garbage that is never summed
        dist = math.sqrt(qx[e] * qx[e] + qy[e] * qy[e])
        scale = (dist - rest[e]) * edge_k[e] / dist
        force_x[e], force_y[e] = qx[e] * scale, qy[e] * scale
    for p in range(n_p):
        if not point_mask[p]:
            kx[p, 0] = kx[p, 1] = kv[p, 0] = kv[p, 1] = 0.0
            continue
        spring_x, spring_y = _incident_sum(0.0, 0.0, force_x, force_y, p, start, mid, incident)
        fx = spring_x + vel[p, 0] * (-_DRAG)
        fy = spring_y + vel[p, 1] * (-_DRAG)
        fy = fy + _MASS * (-_GRAVITY)
        fx = fx + contact[p, 0]
        fy = fy + contact[p, 1]
        below = pos[p, 1] < 0
        normal = (pos[p, 1] if below else 0.0) * (-_K_GROUND)
        fy = fy + normal
        # Only points below the ground feel friction; tanh is the dearest call here, so skip it above.
        slide = math.tanh(vel[p, 0] * normal * _DYN_FRICTION) if below else 0.0
        fx = fx + (-10 * _DYN_FRICTION) * (normal * slide)
        kx[p, 0], kx[p, 1] = vel[p, 0] * _DT, vel[p, 1] * _DT
        kv[p, 0], kv[p, 1] = fx / _MASS * _DT, fy / _MASS * _DT


@_jit
def strain_limits(pos, edge_a, edge_b, edge_length, edge_k, waves, wave_mask, springs, start, mid, incident):
    """``resolve_edge_constraints`` in place: Jacobi on all springs, then Gauss-Seidel on rigid sides.

    ``springs`` is (6, springs) scratch and (start, mid, incident) :func:`build_incidence`'s.
    Lengths and strains are packed over contiguous rows; a correction's divisions are done only for
    the few springs outside their limits (the others' correction is 0 either way)."""
    n_p = pos.shape[0]
    n_m = edge_a.shape[0]
    qx, qy, dist, stress, fix_x, fix_y = springs[0], springs[1], springs[2], springs[3], springs[4], \
        springs[5]  # fmt: skip
    gather_differences(pos, edge_a, edge_b, qx, qy)
    for e in range(n_m):
        dist[e] = math.sqrt(qx[e] * qx[e] + qy[e] * qy[e])
        stress[e] = dist[e] / edge_length[e]
    for e in range(n_m):
        ox = oy = ux = uy = 0.0
        if stress[e] > (1 + _LIMIT):
            over = (dist[e] - edge_length[e] * (1 + _LIMIT)) / (dist[e] * 2)
            ox, oy = qx[e] * over, qy[e] * over
        if stress[e] < (1 - _LIMIT):
            under = (dist[e] - edge_length[e] * (1 - _LIMIT)) / (dist[e] * 2)
            ux, uy = qx[e] * under, qy[e] * under
        fix_x[e], fix_y[e] = (ox + ux) * _RELAX, (oy + uy) * _RELAX
    for p in range(n_p):
        pos[p, 0], pos[p, 1] = _incident_sum(pos[p, 0], pos[p, 1], fix_x, fix_y, p, start, mid, incident)
    for w in range(waves.shape[0]):  # entries of a wave share no point: sequential = EvoGym's order
        for j in range(waves.shape[1]):
            if not wave_mask[w, j]:
                continue
            e = waves[w, j]
            a, b, rest = edge_a[e], edge_b[e], edge_length[e]
            side_x, side_y = pos[a, 0] - pos[b, 0], pos[a, 1] - pos[b, 1]
            length = math.sqrt(side_x * side_x + side_y * side_y)
            strain = length / rest
            ox = oy = ux = uy = 0.0
            if not strain < (1 + _LIMIT_RIGID):
                over = (length - rest * (1 + _LIMIT_RIGID)) / (length * 2)
                ox, oy = side_x * over, side_y * over
            if not strain > (1 - _LIMIT_RIGID):
                under = (length - rest * (1 - _LIMIT_RIGID)) / (length * 2)
                ux, uy = side_x * under, side_y * under
            fx, fy = (ox + ux) * _RELAX_RIGID, (oy + uy) * _RELAX_RIGID
            pos[a, 0] -= fx
            pos[a, 1] -= fy
            pos[b, 0] += fx
            pos[b, 1] += fy
