"""A plain-NumPy reference of EvoGym 2.0.0's physics, one robot at a time: the oracle for the JAX code.

It follows ``Environment::step`` (one substep) exactly, in EvoGym's internal units (metres, unit
point mass, seconds):

1. **Collisions** (``PhysicsEngine::resolve_collisions``), from the positions and "true" velocities
   at the start of the substep, held constant through the RK4 stages. EvoGym walks bounding-box
   trees of each object's surface voxels; the pairs it reaches are exactly the pairs of surface
   voxels whose axis-aligned boxes overlap (a node's box is the union of its children's), so they
   are found here by testing those boxes directly. For every such pair each voxel's corner points
   are tested against the other voxel (``resolve_boxel_collisions``, both ways round). EvoGym
   visits a pair of voxels of the *same* object once in each order, so self-contact forces count
   twice; robot-terrain pairs count once.
2. **Actuators** (``update_actuators``): every spring's rest length becomes
   ``dist + (goal - dist) * 0.006``, where ``goal`` is the initial length, or for an actuated side
   the initial length times the mean action of the actuators sharing it.
3. **RK4** with dt = 1e-4 on springs, viscous drag, gravity, the collision forces and the penalty
   floor at y = 0 with its friction (``step_rk4``, ``get_pos_vel_slope``).
4. **Strain limits** (``resolve_edge_constraints``): every spring strained beyond 25 % is pulled back
   80 % of the excess (Jacobi, all springs at once), then each side of each rigid voxel beyond 3 %
   is pulled back 50 % (Gauss-Seidel, in voxel order). The Gauss-Seidel sweep is run here in
   "waves" of springs that share no point, which performs the same operations on each point in the
   same order.
5. **True velocity** (``update_true_vel``): (new position - old position) / dt, used by the next
   substep's collision damping and friction.
6. **Instability** (``is_any_robot_self_colliding``): with the boxes of step 1, count ordered pairs
   of the robot's surface voxels that overlap while not being grid neighbours (including diagonal
   ones); more than the number of surface voxels means unstable, and EvoGym stops the env step there.

The terrain is static: its points are FIXED, so EvoGym never moves them (forces on them are
masked), and they are kept out of the integration here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morphcomp.sim import constants as c
from morphcomp.sim.model import (
    BL,
    BR,
    H_ACT,
    RIGID,
    SIDE_BOT,
    SIDE_LEFT,
    SIDE_RIGHT,
    SIDE_TOP,
    TL,
    TR,
    V_ACT,
    World,
)
from morphcomp.sim.tasks import UNSTABLE_PENALTY

# The two sides of a voxel that meet at each corner, corners in TL, TR, BR, BL order.
_CORNER_SIDES = np.array(
    [[SIDE_TOP, SIDE_LEFT], [SIDE_TOP, SIDE_RIGHT], [SIDE_BOT, SIDE_RIGHT], [SIDE_BOT, SIDE_LEFT]]
)


@dataclass(frozen=True, kw_only=True)
class State:
    """Dynamic state of the robot: everything a substep reads that it does not recompute.

    Attributes:
        pos: (n, 2) point positions.
        vel: (n, 2) point velocities (the RK4 state; observations use these).
        vel_true: (n, 2) finite-difference velocities of the last substep (collisions use these).
    """

    pos: np.ndarray
    vel: np.ndarray
    vel_true: np.ndarray


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _overlap(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> np.ndarray:
    """``BoundingBox::in``: closed boxes overlap on both axes."""
    return ~((lo_a > hi_b) | (hi_a < lo_b)).any(axis=-1)


def rigid_waves(world: World) -> list[np.ndarray]:
    """Splits the rigid voxels' side list (voxel order, sides top, right, bottom, left) into waves.

    Each wave holds entries that share no point with each other; an entry's wave is one more than
    the last wave of any earlier entry sharing a point with it, so running the waves in order and
    each wave at once gives every point the same sequence of updates as EvoGym's sequential loop.
    """
    robot = world.robot
    sides = robot.voxel_edges[robot.voxel_type == RIGID].reshape(-1)
    last_wave = np.full(robot.n_points, -1)
    waves: list[list[int]] = []
    for e in sides:
        a, b = robot.edge_a[e], robot.edge_b[e]
        w = max(last_wave[a], last_wave[b]) + 1
        if w == len(waves):
            waves.append([])
        waves[w].append(int(e))
        last_wave[a] = last_wave[b] = w
    return [np.array(w, dtype=np.int64) for w in waves]


class ReferenceSim:
    """EvoGym's physics for one robot in one world, in NumPy, for checking the batched simulator.

    Args:
        world: the robot and its terrain (see :func:`morphcomp.sim.model.build_world`).
    """

    def __init__(self, world: World) -> None:
        self.world = world
        robot, terrain = world.robot, world.terrain
        self.n = robot.n_points
        n = self.n
        self.edge_a, self.edge_b = robot.edge_a, robot.edge_b
        self.edge_length, self.edge_k = robot.edge_length, robot.edge_k
        self.terrain_pos = terrain.pos
        # Global arrays over robot and terrain, robot first as in EvoSim.
        m = robot.edge_a.shape[0]
        self.all_a = np.concatenate([robot.edge_a, terrain.edge_a + n])
        self.all_b = np.concatenate([robot.edge_b, terrain.edge_b + n])
        self.all_surface = np.concatenate([robot.edge_surface, terrain.edge_surface])
        rs = robot.voxel_surface
        self.r_points = robot.voxel_points[rs]
        self.r_sides = robot.voxel_edges[rs]
        grid_w = robot.grid.shape[1]
        self.r_xy = np.stack([robot.voxel_grid_index[rs] % grid_w, robot.voxel_grid_index[rs] // grid_w], -1)
        ts = terrain.voxel_surface
        self.t_points = terrain.voxel_points[ts] + n
        self.t_sides = terrain.voxel_edges[ts] + m
        t_corners = terrain.pos[terrain.voxel_points[ts]]
        self.t_lo, self.t_hi = t_corners.min(axis=1), t_corners.max(axis=1)
        self.waves = rigid_waves(world)
        # Sides each actuator drives: H_ACT top and bottom, V_ACT left and right.
        act = robot.actuator_voxels
        kinds = robot.voxel_type[act]
        driven = np.where(
            (kinds == H_ACT)[:, None],
            robot.voxel_edges[act][:, [SIDE_TOP, SIDE_BOT]],
            robot.voxel_edges[act][:, [SIDE_LEFT, SIDE_RIGHT]],
        )
        assert np.all((kinds == H_ACT) | (kinds == V_ACT))
        self.driven = driven
        self.drive_count = np.bincount(driven.reshape(-1), minlength=m)

    @property
    def n_actuators(self) -> int:
        """Action size."""
        return int(self.driven.shape[0])

    def initial_state(self) -> State:
        """Rest state at time 0."""
        zeros = np.zeros_like(self.world.robot.pos)
        return State(pos=self.world.robot.pos.copy(), vel=zeros.copy(), vel_true=zeros.copy())

    def goal_lengths(self, action: np.ndarray) -> np.ndarray:
        """``PhysicsEngine::update_actuator_goals`` for a clipped action (one value per actuator)."""
        total = np.zeros_like(self.edge_length)
        for j in range(2):  # each actuator adds its action to both driven sides, in actuator order
            np.add.at(total, self.driven[:, j], action)
        goal = self.edge_length.copy()
        driven = self.drive_count > 0
        goal[driven] = total[driven] * (self.edge_length[driven] / self.drive_count[driven])
        return goal

    # ----------------------------------------------------------------------------------------
    def _resolve(
        self,
        pos: np.ndarray,
        vel: np.ndarray,
        forces: np.ndarray,
        main_points: np.ndarray,
        main_sides: np.ndarray,
        ref_points: np.ndarray,
        ref_sides: np.ndarray,
        weight: float,
    ) -> None:
        """Adds ``resolve_boxel_collisions(main, ref)`` for K voxel pairs, times ``weight``, to forces."""
        if main_points.shape[0] == 0:
            return
        p = pos[main_points]  # (K, 4, 2): the tested points
        shared = (main_points[:, :, None] == ref_points[:, None, :]).any(axis=-1)
        corners = pos[ref_points]  # (K, 4, 2) TL TR BR BL
        tl = corners[:, None, TL] - p
        tr = corners[:, None, TR] - p
        br = corners[:, None, BR] - p
        bl = corners[:, None, BL] - p
        a, b, cc = _cross(tl, tr), _cross(tr, br), _cross(br, tl)
        d, e = _cross(tl, bl), _cross(bl, br)
        inside = ((cc * a >= 0.0) & (cc * b >= 0.0)) | ((cc * d >= 0.0) & (cc * e >= 0.0))
        inside &= ~shared
        if not inside.any():
            return
        k_idx, corner = np.nonzero(inside)  # each colliding (pair, corner)
        pt = main_points[k_idx, corner]
        own = main_sides[k_idx][np.arange(k_idx.size)[:, None], _CORNER_SIDES[corner]]  # (C, 2)
        ref = ref_sides[k_idx]  # (C, 4)
        viable = self.all_surface[ref] & (
            self._intersecting(pos, own[:, :1], ref) | self._intersecting(pos, own[:, 1:], ref)
        )
        score = np.where(viable, self._dist_point_edge(pos, pt[:, None], ref), np.inf)
        has = viable.any(axis=1)
        if not has.any():
            return
        best = np.argmin(score, axis=1)  # first minimum, as EvoGym's strict '<' scan
        pt, edge = pt[has], ref[has, best[has]]
        dist = score[has, best[has]]
        ea, eb = self.all_a[edge], self.all_b[edge]
        slope = pos[eb] - pos[ea]
        normal = np.stack([-slope[:, 1], slope[:, 0]], -1)
        normal = normal / _norm(normal)[:, None]
        normal_force = normal * c.COLLISION_K_OBJECT * (c.COLLISION_BASE_DIST + dist)[:, None]
        unit = normal / _norm(normal)[:, None]

        def along(v: np.ndarray) -> np.ndarray:
            return (unit[:, 0] * v[:, 0] + unit[:, 1] * v[:, 1])[:, None]

        damp_p = unit * (-1) * along(vel[pt]) * c.COLLISION_VEL_DAMPING
        damp_a = unit * along(vel[ea]) * c.COLLISION_VEL_DAMPING
        damp_b = unit * along(vel[eb]) * c.COLLISION_VEL_DAMPING
        tangent = np.stack([-unit[:, 1], unit[:, 0]], -1)
        projected = tangent[:, 0] * vel[pt, 0] + tangent[:, 1] * vel[pt, 1]
        flip = projected < 0
        projected = np.where(flip, -projected, projected)
        tangent = np.where(flip[:, None], -tangent, tangent)
        magnitude = _norm(normal_force)
        scale = c.DYNAMIC_FRICTION * magnitude
        friction = c.FRICTION * tangent * (-1) * c.DYNAMIC_FRICTION * magnitude[:, None]
        friction = friction * np.tanh(projected / scale)[:, None]
        np.add.at(forces, pt, weight * (normal_force + damp_p))
        np.add.at(forces, ea, -weight * (normal_force / 2 + damp_a / 2))
        np.add.at(forces, eb, -weight * (normal_force / 2 + damp_b / 2))
        np.add.at(forces, pt, weight * friction)
        np.add.at(forces, ea, -weight * (friction / 2))
        np.add.at(forces, eb, -weight * (friction / 2))

    def _intersecting(self, pos: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
        """``PhysicsEngine::get_intersecting``: segments cross, end points included; not near-parallel."""
        a1, a2 = pos[self.all_a[e1]], pos[self.all_a[e2]]
        d1 = pos[self.all_b[e1]] - a1
        d2 = pos[self.all_b[e2]] - a2
        det = -d1[..., 0] * d2[..., 1] + d2[..., 0] * d1[..., 1]
        x_diff = a2[..., 0] - a1[..., 0]
        y_diff = a2[..., 1] - a1[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-d2[..., 1] * x_diff + d2[..., 0] * y_diff) / det
            s = (-d1[..., 1] * x_diff + d1[..., 0] * y_diff) / det
        return (np.abs(det) >= c.PARALLEL_TOL) & (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)

    def _dist_point_edge(self, pos: np.ndarray, point: np.ndarray, edge: np.ndarray) -> np.ndarray:
        """``PhysicsEngine::dist_point_edge``: distance from a point to an edge's line."""
        a = pos[self.all_a[edge]]
        base = pos[self.all_b[edge]] - a
        length = _norm(base)
        slant = pos[point] - a
        cross = np.abs(base[..., 0] * slant[..., 1] - slant[..., 0] * base[..., 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(length < c.DEGENERATE_EDGE, c.DEGENERATE_DIST, cross / length)

    def collision_forces(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Contact forces on the robot's points, and the robot's surface-voxel boxes used for them."""
        pos = np.concatenate([state.pos, self.terrain_pos])
        vel = np.concatenate([state.vel_true, np.zeros_like(self.terrain_pos)])
        forces = np.zeros_like(pos)
        corners = pos[self.r_points]
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        # Robot with itself: every ordered pair (main, ref) of distinct overlapping voxels, twice.
        i, j = np.nonzero(_overlap(lo[:, None], hi[:, None], lo[None], hi[None]))
        keep = i != j
        i, j = i[keep], j[keep]
        self._resolve(
            pos, vel, forces, self.r_points[i], self.r_sides[i], self.r_points[j], self.r_sides[j], 2.0
        )
        # Robot with terrain: each overlapping pair once, both ways round.
        i, j = np.nonzero(_overlap(lo[:, None], hi[:, None], self.t_lo[None], self.t_hi[None]))
        self._resolve(
            pos, vel, forces, self.r_points[i], self.r_sides[i], self.t_points[j], self.t_sides[j], 1.0
        )
        self._resolve(
            pos, vel, forces, self.t_points[j], self.t_sides[j], self.r_points[i], self.r_sides[i], 1.0
        )
        return forces[: self.n], (lo, hi)

    def is_unstable(self, boxes: tuple[np.ndarray, np.ndarray]) -> bool:
        """``is_any_robot_self_colliding`` with the boxes from the start of the substep."""
        lo, hi = boxes
        overlap = _overlap(lo[:, None], hi[:, None], lo[None], hi[None])
        gap = np.abs(self.r_xy[:, None, :] - self.r_xy[None, :, :])
        far = ~((gap[..., 0] < 1.001) & (gap[..., 1] < 1.001))
        return int((overlap & far).sum()) > self.r_points.shape[0]

    def _slope(
        self, pos: np.ndarray, vel: np.ndarray, rest: np.ndarray, contact: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``get_pos_vel_slope``: (velocity, acceleration) of every robot point."""
        q = pos[self.edge_a] - pos[self.edge_b]
        dist = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
        spring = q * ((dist - rest) * self.edge_k / dist)[:, None]
        force = np.zeros_like(pos)
        np.subtract.at(force, self.edge_a, spring)
        np.add.at(force, self.edge_b, spring)
        force = force + vel * (-c.VISCOUS_DRAG)
        force[:, 1] += c.POINT_MASS * (-c.GRAVITY)
        force = force + contact
        below = pos[:, 1] < 0
        normal = np.where(below, pos[:, 1], 0.0) * (-c.COLLISION_K_GROUND)
        force[:, 1] += normal
        slide = np.tanh(vel[:, 0] * normal * c.DYNAMIC_FRICTION)
        force[:, 0] += (-10 * c.DYNAMIC_FRICTION) * (normal * np.where(below, slide, 0.0))
        return vel, force / c.POINT_MASS

    def substep(self, state: State, goal: np.ndarray) -> tuple[State, bool]:
        """One ``Environment::step``: returns the new state and EvoGym's instability flag."""
        contact, boxes = self.collision_forces(state)
        q = state.pos[self.edge_a] - state.pos[self.edge_b]
        dist = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
        rest = dist + (goal - dist) * c.ACTUATOR_CONVERGENCE
        dt = c.DT
        x0, v0 = state.pos, state.vel
        k1x, k1v = (s * dt for s in self._slope(x0, v0, rest, contact))
        k2x, k2v = (s * dt for s in self._slope(x0 + k1x * 0.5, v0 + k1v * 0.5, rest, contact))
        k3x, k3v = (s * dt for s in self._slope(x0 + k2x * 0.5, v0 + k2v * 0.5, rest, contact))
        k4x, k4v = (s * dt for s in self._slope(x0 + k3x, v0 + k3v, rest, contact))
        pos = x0 + (k1x + 2 * k2x + 2 * k3x + k4x) / 6
        vel = v0 + (k1v + 2 * k2v + 2 * k3v + k4v) / 6
        pos = self._strain_limits(pos)
        vel_true = (pos - x0) / dt
        return State(pos=pos, vel=vel, vel_true=vel_true), self.is_unstable(boxes)

    def _strain_limits(self, pos: np.ndarray) -> np.ndarray:
        """``resolve_edge_constraints``."""
        a, b, rest = self.edge_a, self.edge_b, self.edge_length
        q = pos[a] - pos[b]
        dist = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
        over = (dist - rest * (1 + c.STRAIN_LIMIT)) / (dist * 2)
        under = (dist - rest * (1 - c.STRAIN_LIMIT)) / (dist * 2)
        stress = dist / rest
        over_fix = np.where((stress > (1 + c.STRAIN_LIMIT))[:, None], q * over[:, None], 0.0)
        under_fix = np.where((stress < (1 - c.STRAIN_LIMIT))[:, None], q * under[:, None], 0.0)
        fix = (over_fix + under_fix) * c.STRAIN_RELAX
        pos = pos.copy()
        np.subtract.at(pos, a, fix)
        np.add.at(pos, b, fix)
        for wave in self.waves:
            wa, wb, wl = a[wave], b[wave], rest[wave]
            q = pos[wa] - pos[wb]
            dist = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
            over = (dist - wl * (1 + c.STRAIN_LIMIT_RIGID)) / (dist * 2)
            under = (dist - wl * (1 - c.STRAIN_LIMIT_RIGID)) / (dist * 2)
            stress = dist / wl
            over_fix = np.where((stress < (1 + c.STRAIN_LIMIT_RIGID))[:, None], 0.0, q * over[:, None])
            under_fix = np.where((stress > (1 - c.STRAIN_LIMIT_RIGID))[:, None], 0.0, q * under[:, None])
            fix = (over_fix + under_fix) * c.STRAIN_RELAX_RIGID
            pos[wa] -= fix
            pos[wb] += fix
        return pos

    def env_step(self, state: State, action: np.ndarray) -> tuple[State, bool]:
        """``EvoGymBase.step`` + ``Sim::step``: clip, set goals, run 30 substeps.

        Returns:
            The state after the step and whether it went unstable. On instability EvoGym stops
            mid-step and keeps its last snapshot; the returned state is then the state before the
            step, which is what EvoGym's observations and rewards see.
        """
        action = np.clip(np.asarray(action, dtype=np.float64), c.ACTION_LOW, c.ACTION_HIGH)
        goal = self.goal_lengths(action)
        current = state
        for _ in range(c.SUBSTEPS):
            current, unstable = self.substep(current, goal)
            if unstable:
                return state, True
        return current, False


def _mean_points(values: np.ndarray) -> np.ndarray:
    """Mean over points of a (n, 2) array, summed in point order as NumPy does for EvoGym's arrays.

    EvoGym hands Python (2, n) Fortran-ordered arrays, for which ``np.mean(axis=1)`` adds the points
    one after another; a cumulative sum reproduces that order bit for bit.
    """
    return np.cumsum(values, axis=0)[-1] / values.shape[0]


def _eigen_rowwise_sum(values: np.ndarray) -> np.ndarray:
    """Eigen 3.4's vectorised ``rowwise().sum()`` of a 2×n matrix, given as (n, 2), in its order.

    ``packetwise_redux_impl``: the first column, then blocks of four columns added pairwise, then
    the remaining columns one by one.
    """
    n = values.shape[0]
    total = values[0].copy()
    i = 1
    size4 = (n - 1) & ~3
    while i < size4:
        total = total + ((values[i] + values[i + 1]) + (values[i + 2] + values[i + 3]))
        i += 4
    for j in range(i, n):
        total = total + values[j]
    return total


def _eigen_sum(values: np.ndarray) -> float:
    """Eigen's vectorised ``sum()`` of a contiguous double array (SSE2: two lanes, two accumulators)."""
    n = values.shape[0]
    if n < 2:
        return float(values[0])
    end2 = (n // 4) * 4
    end = (n // 2) * 2
    acc0 = values[0:2].copy()
    if end > 2:
        acc1 = values[2:4].copy()
        for i in range(4, end2, 4):
            acc0 = acc0 + values[i : i + 2]
            acc1 = acc1 + values[i + 2 : i + 4]
        acc0 = acc0 + acc1
        if end > end2:
            acc0 = acc0 + values[end2 : end2 + 2]
    total = acc0[0] + acc0[1]
    for i in range(end, n):
        total = total + values[i]
    return float(total)


def orientation_parts(pos: np.ndarray, pos0: np.ndarray) -> tuple[float, float]:
    """EvoGym's unsigned mean rotation angle and the cross-product sum that gives it a side.

    A mean of the angles between each point's offset from the centre of mass now and at time 0,
    weighted by its distance at time 0, and the sum of the offsets' cross products. Dot products
    that round above 1 are replaced by 0.99999, so even at rest the angle depends on the last bit of
    every offset: the sums follow Eigen's order to reproduce them.
    """
    new = pos - _eigen_rowwise_sum(pos) / pos.shape[0]
    old = pos0 - _eigen_rowwise_sum(pos0) / pos0.shape[0]
    mag_new, mag_old = _norm(new), _norm(old)
    with np.errstate(divide="ignore", invalid="ignore"):
        new, old = new / mag_new[:, None], old / mag_old[:, None]
        dots = new[:, 0] * old[:, 0] + new[:, 1] * old[:, 1]
    dots = np.where(mag_new * mag_old < 0.0000001, 0.99999, dots)
    dots = np.where(dots > 1.0, 0.99999, dots)
    dots = np.where(dots < -1.0, -0.99999, dots)
    angle = _eigen_sum(np.arccos(dots) * mag_old) / _eigen_sum(mag_old)
    cross = _eigen_sum(new[:, 0] * old[:, 1] - new[:, 1] * old[:, 0])
    return float(angle), float(cross)


def orientation(pos: np.ndarray, pos0: np.ndarray) -> float:
    """``Environment::object_orientation_at_time``: the robot's rotation from time 0, in [0, 2π).

    The angle of :func:`orientation_parts`, replaced by 2π - angle (EvoGym uses pi = 3.1415926)
    when the cross sum is positive. For a body deforming mirror-symmetrically the cross sum is zero
    up to rounding while the angle is not, so there the result flips between θ and 2π - θ with the
    last bits of the positions.
    """
    angle, cross = orientation_parts(pos, pos0)
    return 2 * 3.1415926 - angle if cross > 0 else angle


def floor_obs(
    pos: np.ndarray, terrain_pos: np.ndarray, sight_dist: int = 5, sight_range: float = 5
) -> np.ndarray:
    """``EvoGymBase.get_floor_obs`` then ``* 0.1``: terrain height below the robot per column, metres.

    EvoGym computes it in voxel units (positions / 0.1); so does this.
    """
    robot = pos / c.CELL_SIZE
    terrain = terrain_pos / c.CELL_SIZE
    com = _mean_points(robot)
    t = terrain[(terrain[:, 0] > com[0] - (sight_dist + 0.5)) & (terrain[:, 0] < com[0] + (sight_dist + 0.5))]
    t = t[t[:, 1] < com[1]]
    elevations = np.zeros(sight_dist * 2 + 1) - sight_range + com[1]
    for i in range(-sight_dist, sight_dist + 1):
        column = t[(t[:, 0] > com[0] + (i - 0.5)) & (t[:, 0] < com[0] + (i + 0.5)), 1]
        if column.size:
            elevations[i + sight_dist] = np.max(column)
    return np.clip(com[1] - elevations, 0, sight_range) * c.CELL_SIZE


class ReferenceEnv:
    """One EvoGym task on the reference physics, with EvoGym's observations, rewards and endings.

    Args:
        task: EvoGym id (Walker-v0, BidirectionalWalker-v0, ObstacleTraverser-v1).
        body_grid: robot material codes, row 0 at the top, already validated.
        goals: BidirectionalWalker-v0 only: the goal sequence in voxels (EvoGym draws it with
            Python's ``random``; pass the one to reproduce).
    """

    def __init__(self, task: str, body_grid: np.ndarray, goals: list[int] | None = None) -> None:
        from morphcomp.sim.tasks import task_spec, task_world

        self.spec = task_spec(task)
        self.sim = ReferenceSim(task_world(task, body_grid))
        self.goals = list(goals) if goals is not None else None
        if (task == "BidirectionalWalker-v0") != (self.goals is not None):
            raise ValueError("goals are required for BidirectionalWalker-v0 and only for it")
        self.state = self.sim.initial_state()
        self.current_goal = 0

    def _metres(self, pos: np.ndarray) -> np.ndarray:
        # EvoSim divides by VOXEL_SIZE and BenchmarkBase multiplies back.
        return pos / c.CELL_SIZE * c.CELL_SIZE

    def observation(self) -> np.ndarray:
        """The task's observation of the current state."""
        pos, vel = self.state.pos, self.state.vel
        vel_com = _mean_points(vel / c.CELL_SIZE) * c.CELL_SIZE
        voxels = pos / c.CELL_SIZE
        relative = ((voxels - _mean_points(voxels)).T.reshape(-1)) * c.CELL_SIZE
        name = self.spec.name
        if name == "Walker-v0":
            return np.concatenate([vel_com, relative])
        if name == "BidirectionalWalker-v0":
            goal = self.goals[self.current_goal] * 0.1
            com_x = _mean_points(self._metres(pos))[0]
            return np.concatenate([vel_com, relative, [self.current_goal, goal, goal - com_x]])
        ort = orientation(pos, self.sim.world.robot.pos)
        return np.concatenate([vel_com, [ort], relative, floor_obs(pos, self.sim.terrain_pos)])

    def reset(self) -> np.ndarray:
        """Back to time 0; returns the first observation."""
        self.state = self.sim.initial_state()
        self.current_goal = 0
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """One env step; returns (observation, reward, terminated) as the EvoGym env does."""
        before = _mean_points(self._metres(self.state.pos))
        self.state, unstable = self.sim.env_step(self.state, action)
        after = _mean_points(self._metres(self.state.pos))
        if self.spec.name == "BidirectionalWalker-v0":
            obs = self.observation()  # EvoGym observes the goal before scoring the step
            reward, done = 0.0, False
            reached = True
            while reached and self.current_goal != len(self.goals):
                target = self.goals[self.current_goal] * 0.1
                distance = abs(target - after[0])
                reward = abs(target - before[0]) - distance
                reached = distance < 2 * 0.1
                if reached:
                    self.current_goal += 1
            if unstable:
                reward += UNSTABLE_PENALTY
            if self.current_goal == len(self.goals):
                done = True
                reward += self.spec.success_bonus
            return obs, float(reward), done or unstable
        obs = self.observation()
        reward = after[0] - before[0]
        done = unstable
        if unstable:
            reward += UNSTABLE_PENALTY
        if after[0] > self.spec.success_x:
            done = True
            reward += self.spec.success_bonus
        return obs, float(reward), done
