"""Shared helpers for the simulator parity tests: seeded bodies and EvoGym runs."""

from __future__ import annotations

import random

import evogym.envs  # noqa: F401  (registers the EvoGym ids)
import evogym.simulator_cpp as evogym_cpp
import gymnasium as gym
import numpy as np

from morphcomp.body import Body, InvalidBodyError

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
