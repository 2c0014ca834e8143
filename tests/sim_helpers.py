"""Shared helpers for the simulator parity tests: seeded bodies and EvoGym runs."""

from __future__ import annotations

import random

import evogym.envs  # noqa: F401  (registers the EvoGym ids)
import evogym.simulator_cpp as evogym_cpp
import gymnasium as gym
import numpy as np

from morphcomp.bodies.body import Body, InvalidBodyError

TASK_IDS = ("Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1")

EDGE_CASES = {
    "1x1": "3",
    "row": "34121",
    "column": "3/4/1/2",
    # voxels touching only at a corner whose two other cells are empty, joined by another path
    "ring with a pinch": "333/303/330",
    "two pinches": "33333/30303/33033/33333",
    "L": "30/34",
    "full 5x5": "33333/33333/33333/33333/33333",
    "hollow rigid": "11111/13331/12221/14441/11111",
    "padded": "00000/03400/00000/00000/00000",
}


def random_bodies(count: int, seed: int, shape: tuple[int, int] = (5, 5)) -> list[np.ndarray]:
    """`count` distinct valid bodies: each voxel empty with probability 0.3, else a uniform material."""
    rng = np.random.default_rng(seed)
    bodies: list[np.ndarray] = []
    seen: set[bytes] = set()
    while len(bodies) < count:
        grid = np.where(rng.random(shape) < 0.3, 0, rng.integers(1, 5, shape))
        try:
            Body.from_grid(grid)
        except InvalidBodyError:
            continue
        if grid.tobytes() not in seen:
            seen.add(grid.tobytes())
            bodies.append(grid.astype(np.int64))
    return bodies


def grid_of(text: str) -> np.ndarray:
    """Body grid from 'row/row/...' text."""
    return Body.from_text(text).grid.astype(np.int64)


def make_evogym(task: str, grid: np.ndarray, goal_seed: int = 0):
    """The real EvoGym env, reset; BidirectionalWalker's goals drawn after seeding Python's random."""
    random.seed(goal_seed)
    env = gym.make(task, body=grid.astype(float))
    obs, _ = env.reset()
    return env, obs


def evogym_goals(env) -> list[int] | None:
    """The goal sequence of a BidirectionalWalker env, in voxels (None for other tasks)."""
    goals = getattr(env.unwrapped, "goals", None)
    return None if goals is None else [int(goal.x_goal) for goal in goals]


def evogym_robot_pos(env, n_robot: int) -> np.ndarray:
    """(n, 2) robot point positions of the last snapshot, straight from C++ (metres)."""
    sim = env.unwrapped.sim
    return np.asarray(evogym_cpp.Sim.pos_at_time(sim, sim.get_time()))[:, :n_robot].T


def evogym_all_pos(env) -> np.ndarray:
    """(N, 2) positions of every point (robot first, then terrain) at time 0, from C++ (metres)."""
    return np.asarray(evogym_cpp.Sim.pos_at_time(env.unwrapped.sim, 0)).T


def action_sequence(kind: str, n_actuators: int, steps: int, seed: int) -> np.ndarray:
    """(steps, n_actuators) seeded random actions, or a sinusoidal gait with per-actuator phases."""
    rng = np.random.default_rng(seed)
    if kind == "random":
        return rng.uniform(0.6, 1.6, (steps, n_actuators))
    phase = rng.uniform(0, 2 * np.pi, n_actuators)
    t = np.arange(steps)[:, None]
    return 1.1 + 0.5 * np.sin(2 * np.pi * t / 25 + phase)


#: The full-episode parity bodies (tests/test_sim_episodes.py, benchmarks/sim_divergence.py).
GAIT_BODIES = {
    "full 5x5": grid_of("33333/33333/33333/33333/33333"),
    "random 0": random_bodies(1, seed=11)[0],
    "hollow rigid": grid_of("11111/13331/12221/14441/11111"),
    "ring with a pinch": grid_of("333/303/330"),
}
GAIT_SEED = 3  # the sinusoidal gait of tests/test_sim_env.py and of docs/simulator.md's tables


def evogym_gait_episode(task: str, grid: np.ndarray, shift: float = 0.0) -> tuple[np.ndarray, float]:
    """One real-EvoGym episode of the sinusoidal gait, its first action shifted by ``shift``:
    robot point positions after each env step (steps, n, 2), in metres, and the return."""
    from morphcomp.sim.tasks import task_spec, task_world

    steps = task_spec(task).max_steps
    n = task_world(task, grid).robot.n_points
    env, _ = make_evogym(task, grid)
    actions = action_sequence("sinusoid", env.action_space.shape[0], steps, seed=GAIT_SEED)
    actions[0, 0] += shift
    positions, total = [], 0.0
    try:
        for t in range(steps):
            _, reward, terminated, truncated, _ = env.step(actions[t].copy())
            total += reward
            positions.append(evogym_robot_pos(env, n))
            if terminated or truncated:
                break
    finally:
        env.close()
    return np.array(positions), total


def fast_gait_episodes(
    task: str, grids: list[np.ndarray], backend: str = "numba", window: int = 10
) -> list[tuple[np.ndarray, float]]:
    """The same episodes on the fast simulator's ``backend`` ("numba" or "jax", which searches
    ``window`` world columns for terrain contacts), all bodies in one batch, BidirectionalWalker's
    goals taken from the seeded EvoGym; per body as :func:`evogym_gait_episode`."""
    import jax
    import jax.numpy as jnp

    from morphcomp.sim.env import MAX_GOALS, BatchedTask

    sim = BatchedTask.build(task, grids, backend=backend, window=window)
    count = len(grids)
    goals = np.zeros((count, MAX_GOALS), np.int64)
    n_goals = np.ones(count, np.int64)
    for i, grid in enumerate(grids):
        env, _ = make_evogym(task, grid)
        drawn = evogym_goals(env)
        env.close()
        if drawn:
            goals[i, : len(drawn)], n_goals[i] = drawn, len(drawn)
    state, _ = jax.jit(jax.vmap(sim.reset_with_goals))(sim.params, jnp.asarray(goals), jnp.asarray(n_goals))
    step = jax.jit(jax.vmap(sim.step))
    steps = sim.spec.max_steps
    actions = np.zeros((steps, count, sim.padding.actuators))
    for i, k in enumerate(sim.act_dims):
        actions[:, i, :k] = action_sequence("sinusoid", int(k), steps, seed=GAIT_SEED)
    n_points = np.asarray(sim.params.n_points)
    positions: list[list[np.ndarray]] = [[] for _ in grids]
    totals = np.zeros(count)
    alive = np.ones(count, bool)
    for t in range(steps):
        state, _, reward, done, info = step(state, jnp.asarray(actions[t]))
        if np.asarray(info["overflow"]).any():
            raise AssertionError(f"contact overflow at step {t}: the episode is not exact")
        pos, reward, done = np.asarray(state.phys.pos), np.asarray(reward), np.asarray(done)
        for i in np.flatnonzero(alive):
            totals[i] += reward[i]
            positions[i].append(pos[i, : n_points[i]].copy())
        alive &= ~done
        if not alive.any():
            break
    return [(np.array(p), float(r)) for p, r in zip(positions, totals, strict=True)]
