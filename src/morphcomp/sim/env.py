"""The three tasks on the batched physics: a pure functional API, batched over bodies and environments.

The physics of ``step`` is :mod:`morphcomp.sim.batched` (JAX, any device) or
:mod:`morphcomp.sim.kernel_numba` (a compiled CPU kernel behind :func:`~morphcomp.sim.host_call.host_call`); see
:class:`BatchedTask`'s ``backend``.

``reset(key, params) -> (state, obs)`` and ``step(state, action) -> (state, obs, reward, done, info)``
are pure and jittable; ``vmap`` them over bodies and environments (or use :class:`BatchedTask`,
which does). Observations follow EvoGym's layout exactly for the body's own size
``obs_dim = const + 2n`` and are zero-padded to the batch's largest; actions are padded likewise
(extra entries are ignored).

EvoGym's Python sums over points in point order (its arrays are Fortran-ordered); so do these.
The orientation (ObstacleTraverser-v1) runs on the host, compiled: at rest it depends on the last
bit of products that XLA would fuse (see ``orientation_obs``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from morphcomp.errors import MorphcompError
from morphcomp.sim import batched as bt
from morphcomp.sim import constants as c
from morphcomp.sim import kernel_numba
from morphcomp.sim.host_call import host_call
from morphcomp.sim.orientation_numba import orientations
from morphcomp.sim.padding import Padding, padding_for
from morphcomp.sim.tasks import UNSTABLE_PENALTY, TaskSpec, task_spec, task_world

#: Goal draws kept for BidirectionalWalker-v0; EvoGym draws until the path reaches 100 voxels,
#: about 11 goals on average. 64 draws fall short only if their mean step is under 1.6 voxels.
MAX_GOALS = 64
_OBS_CONST = {"Walker-v0": 2, "BidirectionalWalker-v0": 5, "ObstacleTraverser-v1": 14}


class EnvParams(NamedTuple):
    """A body's physics parameters plus its true sizes."""

    body: bt.BodyParams
    n_points: jax.Array  # ()
    n_actuators: jax.Array  # ()


class EnvState(NamedTuple):
    """Everything ``step`` needs: parameters, physics state, time, goals, termination."""

    params: EnvParams
    phys: bt.State
    t: jax.Array
    goals: jax.Array  # (MAX_GOALS,) voxels; BidirectionalWalker only
    n_goals: jax.Array
    current_goal: jax.Array
    done: jax.Array


def _seq_sum(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Sum over the leading (point) axis, one point after another, as NumPy does for EvoGym."""
    total = jnp.zeros(values.shape[1:], values.dtype)
    for i in range(values.shape[0]):
        total = total + jnp.where(mask[i], values[i], 0.0)
    return total


def _seq_mean(values: jax.Array, mask: jax.Array, n: jax.Array) -> jax.Array:
    return _div(_seq_sum(values, mask), n.astype(values.dtype))


def _div(a: jax.Array, b: jax.Array) -> jax.Array:
    """IEEE a / b. XLA rewrites division by a broadcast scalar as multiplication by its reciprocal,
    which changes last bits; hiding the broadcast behind a barrier keeps the true division."""
    return a / jax.lax.optimization_barrier(jnp.broadcast_to(b, a.shape))


def _orientation_host(pos: np.ndarray, pos0: np.ndarray, n: np.ndarray) -> tuple[np.ndarray]:
    """``reference.orientation`` for a batch of padded bodies: (..., P, 2), (..., P, 2), (...) -> (...).

    Runs on the host (compiled: :mod:`morphcomp.sim.orientation_numba`) because XLA contracts
    multiply-adds into fused multiply-adds, and EvoGym's orientation at rest depends on the last bit
    of its dot and cross products (a product that rounds above 1 becomes 0.99999, and the sign of a
    cross sum of exact zeros picks 0 or 2*pi).
    """
    pos, pos0 = np.asarray(pos), np.asarray(pos0)  # JAX may hand over its own arrays
    batch = pos.shape[:-2]
    pos = pos.reshape(-1, *pos.shape[-2:])
    pos0 = pos0.reshape(-1, *pos0.shape[-2:])
    n = np.asarray(n).reshape(-1)
    return (orientations(pos, pos0, n).reshape(batch).astype(pos.dtype),)


def orientation_obs(pos: jax.Array, pos0: jax.Array, n: jax.Array) -> jax.Array:
    """EvoGym's orientation observation, computed bit-exactly on the host (see ``_orientation_host``)."""
    shape = jax.ShapeDtypeStruct(n.shape, pos.dtype)
    return host_call(_orientation_host, [shape], pos, pos0, n, vmap_method="expand_dims")[0]


def floor_obs(
    pos: jax.Array,
    mask: jax.Array,
    n: jax.Array,
    terrain_pos: jax.Array,
    sight_dist: int = 5,
    sight_range: float = 5,
) -> jax.Array:
    """``reference.floor_obs`` on padded points."""
    robot = _div(pos, c.CELL_SIZE)
    terrain = _div(terrain_pos, c.CELL_SIZE)
    com = _seq_mean(robot, mask, n)
    tx, ty = terrain[:, 0], terrain[:, 1]
    near = (tx > com[0] - (sight_dist + 0.5)) & (tx < com[0] + (sight_dist + 0.5)) & (ty < com[1])
    offsets = jnp.arange(-sight_dist, sight_dist + 1)
    column = (
        near[None]
        & (tx[None] > com[0] + (offsets[:, None] - 0.5))
        & (tx[None] < com[0] + (offsets[:, None] + 0.5))
    )
    highest = jnp.max(jnp.where(column, ty[None], -jnp.inf), axis=1)
    elevations = jnp.where(
        column.any(axis=1), highest, jnp.zeros(2 * sight_dist + 1, pos.dtype) - sight_range + com[1]
    )
    return jnp.clip(com[1] - elevations, 0, sight_range) * c.CELL_SIZE


def draw_goals(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """BidirectionalWalker-v0's ``set_random_goals(20, 50, 100)`` from a JAX key: (goals, count).

    Start at 35; draw uniformly from 20..49 until the summed |steps| reaches 100 voxels.
    """
    draws = jax.random.randint(key, (MAX_GOALS,), 20, 50)
    steps = jnp.abs(jnp.diff(jnp.concatenate([jnp.array([35]), draws])))
    reached = jnp.cumsum(steps) >= 100
    count = jnp.where(reached.any(), jnp.argmax(reached) + 1, MAX_GOALS)
    return draws, count


@dataclass(frozen=True)
class BatchedTask:
    """One task for a fixed list of bodies, as pure jittable functions.

    Args:
        task: EvoGym id.
        grids: the bodies (validated H×W codes, row 0 at the top).
        max_contacts: contact slots per robot and substep (overflow is reported in ``info``).
        window: world columns searched for terrain contacts per substep.
        backend: the physics of ``step``: ``"jax"`` (:mod:`morphcomp.sim.batched`, any device) or
            ``"numba"`` (:mod:`morphcomp.sim.kernel_numba`, a compiled CPU kernel called through
            :func:`~morphcomp.sim.host_call.host_call`; float64 only, no contact slots so never an overflow). Both pass
            the same parity tests against EvoGym.
    """

    spec: TaskSpec
    padding: Padding
    terrain: bt.TerrainParams
    params: EnvParams  # stacked over bodies
    obs_dims: np.ndarray
    act_dims: np.ndarray
    max_contacts: int
    backend: str = "jax"
    host_terrain: tuple | None = None  # the numba backend's copy of the terrain

    @classmethod
    def build(
        cls,
        task: str,
        grids: list[np.ndarray],
        *,
        max_contacts: int = 64,
        window: int = 10,
        dtype: type = np.float64,
        backend: str = "auto",
        padding: Padding | None = None,
    ) -> BatchedTask:
        """Builds the padded parameters of every body in the task's world.

        ``dtype=np.float32`` trades parity for speed; float64 (the default) turns on
        ``jax_enable_x64`` process-wide, as JAX has no narrower switch. ``backend="auto"`` picks
        ``"numba"`` for float64 when JAX runs on the CPU, else ``"jax"``.

        ``padding`` fixes the array sizes instead of the batch's smallest. XLA's CPU code fuses
        multiply-adds differently for different shapes, so the last bits of observations and
        rewards depend on the padding; a body re-simulated with the padding it was trained with
        runs the same arithmetic (the fast backend's exact re-evaluation relies on it).
        """
        float64 = np.dtype(dtype) == np.float64
        if backend == "auto":
            backend = "numba" if float64 and jax.default_backend() == "cpu" else "jax"
        if backend not in ("jax", "numba"):
            raise MorphcompError(f"unknown simulator backend {backend!r}; use 'jax', 'numba' or 'auto'")
        if backend == "numba" and not float64:
            raise MorphcompError(
                "the numba simulator backend runs in float64 only; use backend='jax' for float32"
            )
        if float64:
            bt.enable_x64()
        spec = task_spec(task)
        worlds = [task_world(task, np.asarray(g)) for g in grids]
        pad = padding_for(worlds)
        if padding is not None:
            padding = Padding(*(int(size) for size in padding))
            small = [f for f, need, have in zip(pad._fields, pad, padding, strict=True) if have < need]
            if small:
                raise MorphcompError(
                    f"padding {padding._asdict()} is too small for these bodies ({', '.join(small)}: "
                    f"need {pad._asdict()}); pass a larger padding or none"
                )
            pad = padding
        body = bt.stack([bt.body_params(w, pad, dtype) for w in worlds])
        n_points = np.array([w.robot.n_points for w in worlds])
        n_act = np.array([w.robot.actuator_voxels.size for w in worlds])
        params = EnvParams(body=body, n_points=jnp.asarray(n_points), n_actuators=jnp.asarray(n_act))
        terrain = bt.terrain_params(worlds[0], window=window, dtype=dtype)
        host_terrain = None
        if backend == "numba":
            host_terrain = kernel_numba.host_terrain(terrain)
        return cls(
            spec=spec,
            padding=pad,
            terrain=terrain,
            params=params,
            obs_dims=_OBS_CONST[task] + 2 * n_points,
            act_dims=n_act,
            max_contacts=max_contacts,
            backend=backend,
            host_terrain=host_terrain,
        )

    @property
    def obs_size(self) -> int:
        """Padded observation length."""
        return int(_OBS_CONST[self.spec.name] + 2 * self.padding.points)

    def body(self, i: int) -> EnvParams:
        """Parameters of body i (a slice of :attr:`params`)."""
        return jax.tree.map(lambda x: x[i], self.params)

    # ---- pure per-env functions (vmap them) --------------------------------------------------
    def observe(self, state: EnvState) -> jax.Array:
        """The task's observation, EvoGym's layout, zero-padded to :attr:`obs_size`."""
        p = state.params
        mask = p.body.point_mask
        n = p.n_points
        pos, vel = state.phys.pos, state.phys.vel
        vel_com = _seq_mean(_div(vel, c.CELL_SIZE), mask, n) * c.CELL_SIZE
        voxels = _div(pos, c.CELL_SIZE)
        relative = (voxels - _seq_mean(voxels, mask, n)) * c.CELL_SIZE  # (P, 2)
        name = self.spec.name
        if name == "ObstacleTraverser-v1":
            head = jnp.concatenate([vel_com, orientation_obs(pos, p.body.pos0, n)[None]])
            tail = floor_obs(pos, mask, n, self.terrain.pos)
        else:
            head = vel_com
            tail = jnp.zeros(0, pos.dtype)
        if name == "BidirectionalWalker-v0":
            goal_index = jnp.minimum(state.current_goal, state.n_goals - 1)
            goal = (state.goals[goal_index] * 0.1).astype(pos.dtype)
            com_x = _seq_mean(_div(pos, c.CELL_SIZE) * c.CELL_SIZE, mask, n)[0]
            tail = jnp.stack([state.current_goal.astype(pos.dtype), goal, goal - com_x])
        h = head.shape[0]
        size = self.obs_size
        idx = jnp.arange(self.padding.points)
        obs = jnp.zeros(size, pos.dtype).at[:h].set(head)
        drop = jnp.where(mask, 0, size)  # padded points are dropped
        obs = obs.at[h + idx + drop].set(relative[:, 0], mode="drop")
        obs = obs.at[h + n + idx + drop].set(relative[:, 1], mode="drop")
        if tail.shape[0]:
            obs = obs.at[h + 2 * n + jnp.arange(tail.shape[0])].set(tail, mode="drop")
        return obs

    def reset_with_goals(
        self, params: EnvParams, goals: jax.Array, n_goals: jax.Array
    ) -> tuple[EnvState, jax.Array]:
        """Reset with an explicit goal sequence (BidirectionalWalker parity with a seeded EvoGym)."""
        state = EnvState(
            params=params,
            phys=bt.initial_state(params.body),
            t=jnp.zeros((), jnp.int32),
            goals=goals,
            n_goals=n_goals,
            current_goal=jnp.zeros((), jnp.int32),
            done=jnp.zeros((), bool),
        )
        return state, self.observe(state)

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[EnvState, jax.Array]:
        """Pure reset: state at time 0 and the first observation; the key draws BidirectionalWalker's goals."""
        goals, n_goals = draw_goals(key)
        return self.reset_with_goals(params, goals, n_goals)

    def step(
        self, state: EnvState, action: jax.Array
    ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array, dict]:
        """Pure env step: (state, obs, reward, done, info), EvoGym's rules.

        ``done`` is terminated or truncated (the TimeLimit); ``info`` holds ``terminated``,
        ``truncated``, ``unstable`` and ``overflow`` (a contact buffer or the terrain window was
        too small: the step is then not exact; raise ``max_contacts`` or ``window``).
        """
        p = state.params
        mask, n = p.body.point_mask, p.n_points
        before = _seq_mean(_div(state.phys.pos, c.CELL_SIZE) * c.CELL_SIZE, mask, n)
        if self.backend == "numba":
            phys, unstable, overflow = kernel_numba.env_step_callback(
                self.host_terrain, p.body, state.phys, action
            )
        else:
            phys, unstable, overflow = bt.env_step(
                p.body, self.terrain, state.phys, action, self.max_contacts
            )
        after = _seq_mean(_div(phys.pos, c.CELL_SIZE) * c.CELL_SIZE, mask, n)
        moved = state._replace(phys=phys, t=state.t + 1)
        name = self.spec.name
        if name == "BidirectionalWalker-v0":
            obs = self.observe(moved)  # EvoGym observes the goal before scoring the step

            def advance(i: int, carry: tuple) -> tuple:
                goal, reward, reached = carry
                active = reached & (goal < state.n_goals)
                target = state.goals[jnp.minimum(goal, MAX_GOALS - 1)] * 0.1
                distance = jnp.abs(target - after[0])
                new_reward = jnp.abs(target - before[0]) - distance
                now = distance < 2 * 0.1
                reward = jnp.where(active, new_reward, reward)
                goal = jnp.where(active & now, goal + 1, goal)
                return goal, reward, active & now

            zero = jnp.zeros((), after.dtype)
            goal, reward, _ = jax.lax.fori_loop(
                0, MAX_GOALS, advance, (state.current_goal, zero, jnp.ones((), bool))
            )
            finished = goal == state.n_goals
            reward = (
                reward
                + jnp.where(unstable, UNSTABLE_PENALTY, 0.0)
                + jnp.where(finished, self.spec.success_bonus, 0.0)
            )
            terminated = unstable | finished
            moved = moved._replace(current_goal=goal)
        else:
            obs = self.observe(moved)
            reward = after[0] - before[0] + jnp.where(unstable, UNSTABLE_PENALTY, 0.0)
            success = after[0] > self.spec.success_x
            reward = reward + jnp.where(success, self.spec.success_bonus, 0.0)
            terminated = unstable | success
        truncated = moved.t >= self.spec.max_steps
        done = terminated | truncated
        moved = moved._replace(done=done)
        info = {
            "terminated": terminated,
            "truncated": truncated & ~terminated,
            "unstable": unstable,
            "overflow": overflow,
        }
        return moved, obs, reward, done, info
