"""ObstacleTraverser-v1's orientation observation for a whole batch, compiled: bit for bit
:func:`morphcomp.sim.reference.orientation`, one robot at a time.

The reference is NumPy on arrays of a few dozen points, called once per robot: about 0.1 ms each,
which made this one number 30 ms of every 256-robot env step. Here the sums run in compiled loops
in the reference's (Eigen's) order, and the arc cosines stay NumPy's, in one call for the batch:
the reference takes NumPy's, and a libm ``acos`` need not round the same way where NumPy has its
own SIMD version.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# Twice EvoGym's pi (3.1415926), as the reference writes it.
_TWO_PI = 2 * 3.1415926
_jit = njit(cache=True, error_model="numpy")


@_jit
def _eigen_rowwise_mean(values: np.ndarray, n: int) -> tuple[float, float]:
    """``reference._eigen_rowwise_sum`` of the first n rows, divided by n."""
    total_x, total_y = values[0, 0], values[0, 1]
    i = 1
    size4 = (n - 1) & ~3
    while i < size4:
        total_x = total_x + ((values[i, 0] + values[i + 1, 0]) + (values[i + 2, 0] + values[i + 3, 0]))
        total_y = total_y + ((values[i, 1] + values[i + 1, 1]) + (values[i + 2, 1] + values[i + 3, 1]))
        i += 4
    for j in range(i, n):
        total_x = total_x + values[j, 0]
        total_y = total_y + values[j, 1]
    return total_x / n, total_y / n


@_jit
def _eigen_sum(values: np.ndarray, n: int) -> float:
    """``reference._eigen_sum`` of the first n entries: two lanes, two accumulators."""
    if n < 2:
        return values[0]
    end2 = (n // 4) * 4
    end = (n // 2) * 2
    first0, first1 = values[0], values[1]
    if end > 2:
        second0, second1 = values[2], values[3]
        for i in range(4, end2, 4):
            first0, first1 = first0 + values[i], first1 + values[i + 1]
            second0, second1 = second0 + values[i + 2], second1 + values[i + 3]
        first0, first1 = first0 + second0, first1 + second1
        if end > end2:
            first0, first1 = first0 + values[end2], first1 + values[end2 + 1]
    total = first0 + first1
    for i in range(end, n):
        total = total + values[i]
    return total


@njit(cache=True, error_model="numpy", parallel=True)
def _dots(pos, pos0, n, dots, weights, cross):
    """Per robot: each point's clipped cosine between its offsets from the centre of mass now and
    at time 0 (``dots``), its distance at time 0 (``weights``), and the cross sum (``cross``)."""
    products = np.empty(pos.shape[:2])
    for r in prange(pos.shape[0]):
        k = n[r]
        mean_x, mean_y = _eigen_rowwise_mean(pos[r], k)
        mean0_x, mean0_y = _eigen_rowwise_mean(pos0[r], k)
        for p in range(k):
            new_x, new_y = pos[r, p, 0] - mean_x, pos[r, p, 1] - mean_y
            old_x, old_y = pos0[r, p, 0] - mean0_x, pos0[r, p, 1] - mean0_y
            mag_new = np.sqrt(new_x * new_x + new_y * new_y)
            mag_old = np.sqrt(old_x * old_x + old_y * old_y)
            new_x, new_y = new_x / mag_new, new_y / mag_new
            old_x, old_y = old_x / mag_old, old_y / mag_old
            dot = new_x * old_x + new_y * old_y
            if mag_new * mag_old < 0.0000001:
                dot = 0.99999
            if dot > 1.0:
                dot = 0.99999
            if dot < -1.0:
                dot = -0.99999
            dots[r, p] = dot
            weights[r, p] = mag_old
            products[r, p] = new_x * old_y - new_y * old_x
        dots[r, k:] = 0.0
        cross[r] = _eigen_sum(products[r], k)


@njit(cache=True, error_model="numpy", parallel=True)
def _angles(angles, weights, n, cross, out):
    """Per robot: the weighted mean angle, turned to 2π - angle when the cross sum is positive."""
    for r in prange(angles.shape[0]):
        k = n[r]
        weighted = angles[r, :k] * weights[r, :k]
        angle = _eigen_sum(weighted, k) / _eigen_sum(weights[r], k)
        out[r] = _TWO_PI - angle if cross[r] > 0 else angle


def orientations(pos: np.ndarray, pos0: np.ndarray, n: np.ndarray) -> np.ndarray:
    """EvoGym's orientation of N padded bodies: (N, P, 2) now, (N, P, 2) at time 0, (N,) true
    point counts -> (N,) angles in [0, 2π), each bit for bit ``reference.orientation(pos[:k],
    pos0[:k])``."""
    pos = np.ascontiguousarray(pos, np.float64)
    pos0 = np.ascontiguousarray(pos0, np.float64)
    n = np.ascontiguousarray(n, np.int64)
    dots = np.empty(pos.shape[:2])
    weights = np.empty(pos.shape[:2])
    cross = np.empty(pos.shape[0])
    _dots(pos, pos0, n, dots, weights, cross)
    out = np.empty(pos.shape[0])
    _angles(np.arccos(dots), weights, n, cross, out)
    return out
