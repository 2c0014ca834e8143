"""The contact neighbour lists of :mod:`morphcomp.sim.kernel_numba`: Verlet lists with a skin, as in
molecular dynamics. The voxel pairs whose boxes lie within the skin of each other are listed once
(:func:`build_neighbours`), and the list is rebuilt only after some point has moved half the skin
(:func:`needs_rebuild`); each substep tests only the listed pairs (:func:`contact_pairs`). The
lists keep the full search's pair order and are exact, so the contact sums are bit for bit those of
the full search (``tests/test_kernel_fixture.py``)."""

from __future__ import annotations

import math

from numba import njit

from morphcomp.sim import constants as c

_CELL = c.CELL_SIZE

# A point EvoGym's point-in-voxel test (cross products, closed) finds inside lies in the voxel's
# corner box up to rounding (~1e-16 m at these coordinates); the pre-filter widens the box by far
# more than that, so it never drops a pair EvoGym would resolve.
BOX_MARGIN = 1e-9


@njit(cache=True, inline="always")
def apart(ilo_x, ilo_y, ihi_x, ihi_y, jlo_x, jlo_y, jhi_x, jhi_y):
    """True when closed boxes i and j do not overlap (scalars: array arguments cost refcount updates)."""
    return ilo_x > jhi_x or ilo_y > jhi_y or ihi_x < jlo_x or ihi_y < jlo_y


@njit(cache=True, inline="always")
def column_slots(lo_x, hi_x, first_column, n_cols, per_column):
    """First and last slot of the terrain column table in the world columns a box spans, one more
    either side for rounding; (0, -1) when the box is not finite."""
    if not (math.isfinite(lo_x) and math.isfinite(hi_x)):
        return 0, -1
    lo_col = max(math.floor(lo_x / _CELL) - 1 - first_column, 0.0)
    hi_col = min(math.floor(hi_x / _CELL) + 1 - first_column, n_cols - 1.0)
    return int(lo_col) * per_column, int(hi_col) * per_column + per_column - 1


@njit(cache=True)
def voxel_boxes(n_v, vox_surface, pts, gvp, glo, ghi):
    """Axis-aligned boxes of the robot's surface voxels into the first n_v rows of (glo, ghi)."""
    for v in range(n_v):
        if vox_surface[v]:
            for k in range(2):
                lo_k = pts[gvp[v, 0], k]
                hi_k = lo_k
                for q in range(1, 4):
                    x = pts[gvp[v, q], k]
                    lo_k = min(lo_k, x)
                    hi_k = max(hi_k, x)
                glo[v, k], ghi[v, k] = lo_k, hi_k


@njit(cache=True)
def needs_rebuild(x, built_at, half_skin):
    """True when some point moved more than half the skin since the neighbour lists were built
    (or is not finite: a NaN displacement compares false, so it rebuilds)."""
    limit = half_skin * half_skin
    for p in range(x.shape[0]):
        dx, dy = x[p, 0] - built_at[p, 0], x[p, 1] - built_at[p, 1]
        if not (dx * dx + dy * dy <= limit):
            return True
    return False


@njit(cache=True)
def build_neighbours(n_v, vox_surface, vox_xy, gvp, glo, ghi, columns, first_column, skin, self_pairs,
                      self_far, terrain_start, terrain_slots):  # fmt: skip
    """Verlet lists of the voxel pairs whose boxes lie within ``skin`` of each other, in the order the
    full search visits them; returns the number of self pairs.

    While no point has moved more than half the skin, no box edge has moved more than that, so a pair
    further apart than the skin now cannot overlap: the lists hold every pair the full search would
    find overlapping, and visiting them in order sums the contacts exactly as it would.

    ``self_pairs`` (ordered pairs of distinct surface voxels, i major, and the bit mask of i's corners
    that are not corners of j: the only ones that can be in contact with j, fixed by the topology)
    with ``self_far`` (the pair counts towards EvoGym's instability rule: not lattice neighbours);
    ``terrain_slots[
    terrain_start[i]:terrain_start[i + 1]]`` the terrain column-table slots near robot voxel i,
    ascending.
    """
    n_self = 0
    for i in range(n_v):
        if not vox_surface[i]:
            continue
        for j in range(n_v):
            if j == i or not vox_surface[j]:
                continue
            if apart(glo[i, 0] - skin, glo[i, 1] - skin, ghi[i, 0] + skin, ghi[i, 1] + skin, glo[j, 0],
                      glo[j, 1], ghi[j, 0], ghi[j, 1]):  # fmt: skip
                continue
            own_corners = 0
            for k in range(4):
                if gvp[i, k] not in (gvp[j, 0], gvp[j, 1], gvp[j, 2], gvp[j, 3]):
                    own_corners |= 1 << k
            self_pairs[n_self, 0], self_pairs[n_self, 1], self_pairs[n_self, 2] = i, j, own_corners
            self_far[n_self] = not (
                abs(vox_xy[i, 0] - vox_xy[j, 0]) < 1.001 and abs(vox_xy[i, 1] - vox_xy[j, 1]) < 1.001
            )
            n_self += 1
    n_cols, per_column = columns.shape
    count = 0
    for i in range(n_v):
        terrain_start[i] = count
        if not vox_surface[i]:
            continue
        first, last = column_slots(glo[i, 0] - skin, ghi[i, 0] + skin, first_column, n_cols, per_column)
        for slot in range(first, last + 1):
            j = columns[slot // per_column, slot % per_column]
            if j < 0:
                continue
            j += n_v
            if apart(glo[i, 0] - skin, glo[i, 1] - skin, ghi[i, 0] + skin, ghi[i, 1] + skin, glo[j, 0],
                      glo[j, 1], ghi[j, 0], ghi[j, 1]):  # fmt: skip
                continue
            terrain_slots[count] = slot
            count += 1
    terrain_start[n_v] = count
    return n_self


@njit(cache=True)
def contact_pairs(n_v, vox_surface, glo, ghi, columns, first_column, n_self, self_pairs, self_far,
                   terrain_start, terrain_slots, pairs):  # fmt: skip
    """The listed voxel pairs whose boxes overlap now, as (main, reference, weight code) rows of
    ``pairs`` in the full search's order, with the mask of main's corners not shared with the
    reference: robot with itself (weight 2, as EvoGym visits each pair in
    both orders), robot points in terrain voxels, terrain points in robot voxels (weight 1 each).

    Returns (number of pairs, number of overlapping non-neighbour self pairs).
    """
    n = 0
    far = 0
    for q in range(n_self):
        i, j = self_pairs[q, 0], self_pairs[q, 1]
        if apart(glo[i, 0], glo[i, 1], ghi[i, 0], ghi[i, 1], glo[j, 0], glo[j, 1], ghi[j, 0], ghi[j, 1]):
            continue
        far += self_far[q]
        pairs[n, 0], pairs[n, 1], pairs[n, 2], pairs[n, 3] = i, j, 2, self_pairs[q, 2]
        n += 1
    n_cols, per_column = columns.shape
    for stage in range(1, 3):
        for i in range(n_v):
            if not vox_surface[i]:
                continue
            # The listed slots are a superset of the columns the box spans now; keep only those.
            first, last = column_slots(glo[i, 0], ghi[i, 0], first_column, n_cols, per_column)
            for q in range(terrain_start[i], terrain_start[i + 1]):
                slot = terrain_slots[q]
                if slot < first or slot > last:
                    continue
                j = columns[slot // per_column, slot % per_column] + n_v
                if apart(glo[i, 0], glo[i, 1], ghi[i, 0], ghi[i, 1], glo[j, 0], glo[j, 1], ghi[j, 0],
                          ghi[j, 1]):  # fmt: skip
                    continue
                # A robot voxel and a terrain voxel share no corner.
                pairs[n, 0], pairs[n, 1], pairs[n, 2], pairs[n, 3] = (
                    (j, i, 1, 15) if stage == 2 else (i, j, 1, 15)
                )
                n += 1
    return n, far
