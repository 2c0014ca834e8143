"""EvoGym tasks: a registry of the paper's three tasks, and environments built only for valid bodies.

:func:`make_env` is the one way the rest of morphcomp builds an EvoGym environment. It

- takes a :class:`~morphcomp.bodies.body.Body`, which is validated on construction (connected, with an
  actuator), so a body that would segfault EvoGym never reaches the simulator;
- turns EvoGym's own placement errors (a robot overlapping the terrain) into a one-line
  :class:`~morphcomp.errors.MorphcompError`;
- makes BidirectionalWalker-v0's goal sequence reproducible: EvoGym draws it from Python's global
  ``random`` in every ``reset()``; here it comes from a private generator seeded by ``seed`` and by
  ``reset(seed=...)``, or, with ``goals_for_seed``, is the one another simulator draws for that
  seed (so that a transfer check replays the episodes a run was evaluated on);
- marks the step on which EvoGym's simulator reports an unstable state with ``info["unstable"]``
  (EvoGym's own -3 reward and termination stand);
- sends EvoGym's console output (its start-up banner, "SIMULATION UNSTABLE") to stderr, so that
  stdout stays machine-readable.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError


@dataclass(frozen=True, kw_only=True)
class Task:
    """An EvoGym task as the paper uses it.

    Args:
        task_id: the gymnasium id EvoGym registers.
        episode_steps: EvoGym's ``max_episode_steps`` for it.
        description: one line on what the robot must do (shown when a task id is unknown).
    """

    task_id: str
    episode_steps: int
    description: str


TASKS: dict[str, Task] = {
    task.task_id: task
    for task in (
        Task(task_id="Walker-v0", episode_steps=500, description="walk right on flat ground"),
        Task(
            task_id="BidirectionalWalker-v0",
            episode_steps=1000,
            description="walk to a sequence of goals to the left and right",
        ),
        Task(
            task_id="ObstacleTraverser-v1",
            episode_steps=1000,
            description="walk right over bumpy terrain",
        ),
    )
}
"""The three tasks of the paper. :func:`resolve_task` also accepts every other EvoGym id."""

_GOAL_TASKS = {"BidirectionalWalker-v0"}


def has_random_goals(task_id: str) -> bool:
    """Whether the task draws a random goal sequence at each reset (so its episodes differ by seed)."""
    return task_id in _GOAL_TASKS


def _evogym_ids() -> list[str]:
    """The gymnasium ids registered by ``evogym.envs``."""
    import evogym.envs  # noqa: F401  (registers the ids)

    return sorted(
        env_id for env_id, spec in gym.registry.items() if str(spec.entry_point).startswith("evogym.envs")
    )


def resolve_task(task_id: str) -> Task:
    """Returns the task for an EvoGym id, or raises MorphcompError listing the known ids.

    Args:
        task_id: one of :data:`TASKS` or any other id registered by ``evogym.envs``.
    """
    if task_id in TASKS:
        return TASKS[task_id]
    known = _evogym_ids()
    if task_id not in known:
        others = [name for name in known if name not in TASKS]
        described = "; ".join(f"{task.task_id}: {task.description}" for task in TASKS.values())
        raise MorphcompError(
            f"unknown task {task_id!r}: use one of the paper's tasks {', '.join(TASKS)} ({described}), "
            f"or another EvoGym id ({', '.join(others)})"
        )
    spec = gym.spec(task_id)
    return Task(task_id=task_id, episode_steps=int(spec.max_episode_steps or 0), description="EvoGym task")


@contextlib.contextmanager
def native_stdout_to_stderr() -> Iterator[None]:
    """Sends what C/C++ code writes to file descriptor 1 to stderr while the block runs.

    EvoGym's simulator prints a banner from C++ when the first simulator is built; it would land in
    the middle of a command's JSON output.
    """
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


GoalsForSeed = Callable[[int], Sequence[int]]
"""A simulator's goal sequence (voxel columns, in order) for a reset with a seed."""


class EvoGymTaskWrapper(gym.Wrapper):
    """Seeds goal sequences, flags simulator instability and keeps EvoGym's prints off stdout.

    Args:
        env: an EvoGym environment as ``gym.make`` returns it.
        seed: seeds the private generator of goal sequences (used by tasks with random goals).
        goals_for_seed: where given, a task with random goals plays ``goals_for_seed(s)`` after
            ``reset(seed=s)`` (the first reset may omit the seed: it is ``seed``), instead of
            EvoGym's draw.
    """

    def __init__(self, env: gym.Env, *, seed: int, goals_for_seed: GoalsForSeed | None = None) -> None:
        super().__init__(env)
        self._goal_rng = random.Random(seed)
        self._replay_seed: int | None = seed
        self._unstable = False
        base = env.unwrapped
        sim_step = base.sim.step

        def step_and_record() -> bool:
            # EvoSim.step returns True when the simulation became unstable; the env then adds -3.
            unstable = bool(sim_step())
            self._unstable = self._unstable or unstable
            return unstable

        # The simulator is shared by reference, so the env's own step() calls this instead.
        base.sim.step = step_and_record
        if env.spec is not None and env.spec.id in _GOAL_TASKS:
            if goals_for_seed is None:
                base.set_random_goals = self._with_private_random(base.set_random_goals)
            else:
                base.set_random_goals = self._replaying(base, goals_for_seed)

    def _replaying(self, base: Any, goals_for_seed: GoalsForSeed) -> Callable[..., None]:
        """Replaces EvoGym's draw: the goals of the seed of this reset, from ``goals_for_seed``."""
        from evogym.envs.multi_goal import WalkToX

        def replay(*_draw_bounds: Any) -> None:
            if self._replay_seed is None:
                raise MorphcompError(
                    "an environment that replays another simulator's goals needs reset(seed=...) "
                    "for every episode after the first"
                )
            base.init_reward_goals([WalkToX(int(goal)) for goal in goals_for_seed(self._replay_seed)])
            self._replay_seed = None

        return replay

    def _with_private_random(self, draw: Callable[..., Any]) -> Callable[..., Any]:
        """Runs EvoGym's own ``draw`` with the global ``random`` swapped for the private generator."""

        def seeded(*args: Any, **kwargs: Any) -> Any:
            outer = random.getstate()
            random.setstate(self._goal_rng.getstate())
            try:
                return draw(*args, **kwargs)
            finally:
                self._goal_rng.setstate(random.getstate())
                random.setstate(outer)

        return seeded

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._goal_rng.seed(seed)
            self._replay_seed = seed
        with contextlib.redirect_stdout(sys.stderr):
            return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self._unstable = False
        with contextlib.redirect_stdout(sys.stderr):
            obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["unstable"] = self._unstable
        return obs, reward, terminated, truncated, info


def make_env(
    task_id: str,
    body: Body,
    *,
    seed: int,
    render_mode: str | None = None,
    goals_for_seed: GoalsForSeed | None = None,
) -> gym.Env:
    """Builds the EvoGym environment of ``task_id`` for ``body``.

    The body is checked before anything is built; EvoGym's placement errors (the robot overlapping
    the terrain) become a MorphcompError.

    Args:
        task_id: a task of :data:`TASKS` or another EvoGym id.
        body: a validated body.
        seed: seeds the environment's own randomness (BidirectionalWalker's goal sequence) and its
            action space; ``reset(seed=...)`` reseeds it.
        render_mode: EvoGym's render mode (``"rgb_array"`` for images), or None.
        goals_for_seed: BidirectionalWalker's goals for each reset seed, where they must be
            another simulator's (see :class:`EvoGymTaskWrapper`); None draws EvoGym's own.

    Returns:
        The environment, wrapped in :class:`EvoGymTaskWrapper`.
    """
    if not isinstance(body, Body):
        raise MorphcompError(f"make_env needs a morphcomp Body, got {type(body).__name__}: use Body.parse")
    task = resolve_task(task_id)
    import evogym.envs  # noqa: F401  (registers the ids)

    # BidirectionalWalker draws its first goals from the global random in its constructor, before
    # the wrapper can take over; those goals are replaced at the first reset, so the global state is
    # simply put back.
    outer = random.getstate()
    try:
        with native_stdout_to_stderr():
            env = gym.make(task.task_id, body=body.grid.astype(np.float64), render_mode=render_mode)
    except ValueError as err:
        raise MorphcompError(f"body {body.text} cannot be placed in {task.task_id}: {err}") from None
    finally:
        random.setstate(outer)
    wrapped = EvoGymTaskWrapper(env, seed=seed, goals_for_seed=goals_for_seed)
    wrapped.action_space.seed(seed)
    return wrapped
