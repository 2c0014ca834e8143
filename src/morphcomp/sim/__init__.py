"""A batched re-implementation of EvoGym 2.0.0's physics and three of its tasks.

Layers, each checked against real EvoGym in ``tests/test_sim_*.py`` (see ``docs/simulator.md``):

- :mod:`morphcomp.sim.model`: voxel bodies and terrains to point masses and springs, placed as
  EvoGym places them.
- :mod:`morphcomp.sim.tasks`: the worlds and constants of Walker-v0, BidirectionalWalker-v0 and
  ObstacleTraverser-v1.
- :mod:`morphcomp.sim.reference`: a plain NumPy reference of one substep, one env step and the
  three tasks' observations and rewards, for one robot: the oracle for the batched code.
- :mod:`morphcomp.sim.batched` and :mod:`morphcomp.sim.env`: the batched env step and tasks in
  JAX; :mod:`morphcomp.sim.kernel_numba` (with :mod:`~morphcomp.sim.springs_numba` and
  :mod:`~morphcomp.sim.neighbours_numba`) the same physics as a compiled CPU kernel, and
  :mod:`morphcomp.sim.orientation_numba` ObstacleTraverser-v1's orientation, bit for bit the
  reference's.
"""

import gymnasium as _gym

from morphcomp.sim.tasks import TASKS as _TASKS


def _register() -> None:
    """Registers ``morphcomp/<EvoGym id>`` (entry point :class:`morphcomp.sim.gym.FastEnv`)."""
    for name, spec in _TASKS.items():
        env_id = f"morphcomp/{name}"
        if env_id not in _gym.registry:
            _gym.register(
                id=env_id,
                entry_point="morphcomp.sim.gym:FastEnv",
                kwargs={"task": name},
                max_episode_steps=spec.max_steps,
            )


_register()
