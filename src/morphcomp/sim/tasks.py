"""The three EvoGym tasks this simulator reproduces: worlds, robot placement, episode lengths.

Figures come from EvoGym 2.0.0's ``envs/walk.py``, ``envs/multi_goal.py``, ``envs/traverse.py`` and
``envs/__init__.py`` (see ``docs/simulator.md``).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from morphcomp.errors import MorphcompError
from morphcomp.sim.model import Terrain, World, build_world, load_terrain


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """A task's world and episode constants.

    Attributes:
        name: EvoGym id.
        world_file: file name in EvoGym's ``envs/sim_files``.
        robot_cell: world cell (x, y) of the body grid's bottom-left cell.
        max_steps: gymnasium TimeLimit.
        success_x: the robot's centre of mass x (m) beyond which the episode ends with a bonus
            (None where the task has no such rule).
        success_bonus: the bonus added then.
    """

    name: str
    world_file: str
    robot_cell: tuple[int, int]
    max_steps: int
    success_x: float | None
    success_bonus: float


#: Reward added when EvoGym reports an unstable simulation (every task).
UNSTABLE_PENALTY = -3.0

TASKS = {
    "Walker-v0": TaskSpec(
        name="Walker-v0",
        world_file="Walker-v0.json",
        robot_cell=(1, 1),
        max_steps=500,
        success_x=99 * 0.1,
        success_bonus=1.0,
    ),
    "BidirectionalWalker-v0": TaskSpec(
        name="BidirectionalWalker-v0",
        world_file="BidirectionalWalker-v0.json",
        robot_cell=(33, 1),
        max_steps=1000,
        success_x=None,
        success_bonus=1.0,
    ),
    "ObstacleTraverser-v1": TaskSpec(
        name="ObstacleTraverser-v1",
        world_file="ObstacleTraverser-v1.json",
        robot_cell=(2, 4),
        max_steps=1000,
        success_x=59 * 0.1,
        success_bonus=2.0,
    ),
}


def task_spec(name: str) -> TaskSpec:
    """Looks a task up by its EvoGym id.

    Raises:
        MorphcompError: for an unknown id, listing the known ones.
    """
    try:
        return TASKS[name]
    except KeyError:
        raise MorphcompError(f"unknown task {name!r}: choose one of {', '.join(TASKS)}") from None


def sim_files_dir() -> Path:
    """EvoGym's ``envs/sim_files`` folder, found without importing EvoGym."""
    spec = importlib.util.find_spec("evogym")
    if spec is None or not spec.submodule_search_locations:
        raise MorphcompError("EvoGym is not installed: its world files are needed; run scripts/setup.sh")
    return Path(next(iter(spec.submodule_search_locations))) / "envs" / "sim_files"


@cache
def task_terrain(name: str) -> Terrain:
    """The task's terrain, read from EvoGym's own world file."""
    return load_terrain(sim_files_dir() / task_spec(name).world_file)


def task_world(name: str, body_grid: np.ndarray) -> World:
    """The robot placed in the task's world as the EvoGym env places it."""
    spec = task_spec(name)
    return build_world(body_grid, task_terrain(name), spec.robot_cell)


def finish_line_return(name: str, body_grid: np.ndarray) -> float | None:
    """The return of an episode of ``body_grid`` that ends as its centre of mass reaches the task's
    finish line, or None where the task has none.

    The reward of these tasks is the centre of mass's advance plus the finish bonus, so a return
    telescopes to ``x_end - x_start + bonus``. An episode that finishes scores this plus its last
    step's overshoot, however fast it got there; one that does not scores at least the bonus less.
    Where most elites finish, their fitness is therefore this ceiling, set by where the body's mass
    starts, and not by how well they walk.
    """
    spec = task_spec(name)
    if spec.success_x is None:
        return None
    start_x = float(task_world(name, np.asarray(body_grid)).robot.pos[:, 0].mean())
    return spec.success_x + spec.success_bonus - start_x
