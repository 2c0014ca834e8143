"""EvoGym 2.0.0, as built by scripts/build_evogym.py, runs all three tasks under NumPy 2."""

from __future__ import annotations

import evogym.envs  # noqa: F401  (registers the EvoGym ids)
import gymnasium as gym
import numpy as np
import pytest

from morphcomp.bodies.body import Body

# Observation = constant + 2n, n the robot's point masses (walk.py, multi_goal.py, traverse.py).
OBS_CONSTANT = {"Walker-v0": 2, "BidirectionalWalker-v0": 5, "ObstacleTraverser-v1": 14}

BODIES = {
    # A solid w x h rectangle has (w+1)(h+1) corner points.
    "full 5x5": ("33333/33333/33333/33333/33333", 36),
    "solid 4x2": ("3434/1243", 15),
    # Irregular bodies: one point per distinct voxel corner ...
    "L of three": ("30/34", 8),
    "T": ("333/040", 10),
    # ... plus one for each pinch corner: (1,2) and (2,1) touch only at a corner whose other two
    # cells are empty, while the ring joins them, so that corner is two points: 15 + 1.
    "ring with a pinch": ("333/303/330", 16),
}


def test_numpy_is_2() -> None:
    assert int(np.__version__.split(".")[0]) >= 2


@pytest.mark.parametrize("task", OBS_CONSTANT)
@pytest.mark.parametrize("body_name", BODIES)
def test_task_builds_steps_and_has_the_documented_sizes(task: str, body_name: str) -> None:
    text, n_points = BODIES[body_name]
    body = Body.from_text(text)
    env = gym.make(task, body=body.grid.astype(float))
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (OBS_CONSTANT[task] + 2 * n_points,)
        assert env.action_space.shape == (body.n_actuators,)
        total = 0.0
        for _ in range(5):
            obs, reward, terminated, truncated, _ = env.step(np.full(body.n_actuators, 1.1))
            total += float(reward)
            assert np.all(np.isfinite(obs))
            assert not terminated and not truncated
        assert np.isfinite(total)
    finally:
        env.close()
