"""morphcomp.sim.reference: the NumPy reference physics and tasks, stepped against EvoGym 2.0.0."""

from __future__ import annotations

import numpy as np
import pytest

from morphcomp.sim.reference import ReferenceEnv, ReferenceSim, rigid_waves
from morphcomp.sim.tasks import task_world
from tests.sim_helpers import (
    action_sequence,
    evogym_goals,
    evogym_robot_pos,
    grid_of,
    make_evogym,
    random_bodies,
)

WALKER_BODIES = {
    "full 5x5": grid_of("33333/33333/33333/33333/33333"),
    "ring with a pinch": grid_of("333/303/330"),
    "hollow rigid": grid_of("11111/13331/12221/14441/11111"),
    **{f"random {i}": grid for i, grid in enumerate(random_bodies(1, seed=11))},
}


def _run_both(task: str, grid: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Steps EvoGym and the reference side by side; returns per-step position errors (m), rewards, obs errors."""
    env, _ = make_evogym(task, grid)
    try:
        ours = ReferenceEnv(task, grid, goals=evogym_goals(env))
        ours.reset()
        n = ours.sim.n
        pos_err, obs_err, rewards, ours_rewards = [], [], [], []
        for action in actions:
            obs, reward, terminated, _, _ = env.step(action.copy())
            our_obs, our_reward, our_done = ours.step(action)
            assert our_done == terminated
            pos_err.append(np.abs(evogym_robot_pos(env, n) - ours.state.pos).max())
            obs_err.append(np.abs(obs - our_obs).max())
            rewards.append(reward)
            ours_rewards.append(our_reward)
    finally:
        env.close()
    return {
        "pos": np.array(pos_err),
        "obs": np.array(obs_err),
        "reward": np.abs(np.array(rewards) - np.array(ours_rewards)),
    }


# Parity over 100 env steps, max over each test's own cases (Intel Xeon with AVX-512, identical over
# reruns). Positions after 1 step: 0 (bit-identical) in both tests; 1e-15 m (a few ulp) rather
# than 0, as NumPy's tanh (its own SIMD code) and EvoGym's libm tanh differ in the last bit for
# about a quarter of random arguments here. The tolerances imply the acceptance bounds
# (1e-8 m after 1 step, 1e-4 m after 100, rewards of the first 10 steps to 1e-8), each at least
# 1e4 times looser.
STEP_1_ATOL = 1e-15
#: test_walker_parity: positions 2.4e-12 m (ring with a pinch, random actions; the others
#: <= 7.1e-14), rewards 9.6e-14, observations 5.1e-11 (its velocities), each -> 13x, 10x, 20x.
WALKER_ATOL = {"pos": 3e-11, "reward": 1e-12, "obs": 1e-9}
#: test_other_tasks_parity: positions 2.1e-13 m, rewards 3.0e-14, observations 9.9e-12
#: (ObstacleTraverser-v1, ring with a pinch, for all three) -> 15x, 17x, 20x.
OTHER_TASKS_ATOL = {"pos": 3e-12, "reward": 5e-13, "obs": 2e-10}


def _assert_within(errors: dict[str, np.ndarray], atol: dict[str, float]) -> None:
    assert errors["pos"][0] <= STEP_1_ATOL
    for name, bound in atol.items():
        assert errors[name].max() <= bound, (name, errors[name].max())


@pytest.mark.parametrize("kind", ["random", "sinusoid"])
@pytest.mark.parametrize("name", list(WALKER_BODIES))
def test_walker_parity(name: str, kind: str) -> None:
    grid = WALKER_BODIES[name]
    n_act = ReferenceSim(task_world("Walker-v0", grid)).n_actuators
    _assert_within(_run_both("Walker-v0", grid, action_sequence(kind, n_act, 100, seed=3)), WALKER_ATOL)


@pytest.mark.parametrize("task", ["BidirectionalWalker-v0", "ObstacleTraverser-v1"])
@pytest.mark.parametrize("name", ["ring with a pinch", "random 0"])
def test_other_tasks_parity(task: str, name: str) -> None:
    grid = WALKER_BODIES[name]
    n_act = ReferenceSim(task_world(task, grid)).n_actuators
    _assert_within(_run_both(task, grid, action_sequence("sinusoid", n_act, 100, seed=5)), OTHER_TASKS_ATOL)


def test_rigid_waves_keep_evogym_order() -> None:
    world = task_world("Walker-v0", grid_of("11111/13331/12221/14441/11111"))
    waves = rigid_waves(world)
    robot = world.robot
    sides = robot.voxel_edges[robot.voxel_type == 1].reshape(-1)
    assert sum(w.size for w in waves) == sides.size
    for wave in waves:  # no two entries of a wave share a point
        ends = np.concatenate([robot.edge_a[wave], robot.edge_b[wave]])
        assert np.unique(ends).size == ends.size
    # Every point sees its updates in the sequential order.
    order = {int(p): [] for p in range(robot.n_points)}
    for w, wave in enumerate(waves):
        for e in wave:
            order[int(robot.edge_a[e])].append(w)
            order[int(robot.edge_b[e])].append(w)
    assert all(seq == sorted(seq) for seq in order.values())


def test_goals_are_required_for_bidirectional_walker_only() -> None:
    with pytest.raises(ValueError, match="goals"):
        ReferenceEnv("BidirectionalWalker-v0", grid_of("3"))
    with pytest.raises(ValueError, match="goals"):
        ReferenceEnv("Walker-v0", grid_of("3"), goals=[30])
