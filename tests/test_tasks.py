"""The task registry and make_env on real EvoGym: validation, placement errors, seeded
BidirectionalWalker goals, instability flags and a clean stdout."""

from __future__ import annotations

import random
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.tasks import TASKS, make_env, resolve_task


def test_registry_holds_the_papers_three_tasks_with_evogyms_episode_lengths() -> None:
    assert list(TASKS) == ["Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1"]
    import evogym.envs  # noqa: F401

    for task_id, task in TASKS.items():
        assert task.episode_steps == gym.spec(task_id).max_episode_steps
    assert [TASKS[t].episode_steps for t in TASKS] == [500, 1000, 1000]


def test_other_evogym_ids_are_accepted() -> None:
    task = resolve_task("UpStepper-v0")
    assert (task.task_id, task.episode_steps) == ("UpStepper-v0", 600)
    env = make_env("UpStepper-v0", Body.from_text("44/44"), seed=0)
    obs, _ = env.reset(seed=0)
    assert np.all(np.isfinite(obs))
    env.close()


def test_unknown_task_lists_the_known_ones() -> None:
    with pytest.raises(MorphcompError) as err:
        resolve_task("Walker-v9")
    message = str(err.value)
    assert "unknown task 'Walker-v9'" in message
    assert "Walker-v0, BidirectionalWalker-v0, ObstacleTraverser-v1" in message
    assert "Climber-v0" in message
    # What each of the paper's tasks asks of the robot.
    assert "Walker-v0: walk right on flat ground; BidirectionalWalker-v0: walk to a sequence" in message
    assert "ObstacleTraverser-v1: walk right over bumpy terrain" in message
    with pytest.raises(MorphcompError, match="unknown task"):
        make_env("CartPole-v1", Body.from_text("33"), seed=0)


def test_make_env_takes_only_validated_bodies() -> None:
    # A disconnected grid would segfault EvoGym: make_env refuses anything but a Body.
    with pytest.raises(MorphcompError, match="needs a morphcomp Body"):
        make_env("Walker-v0", np.array([[3.0, 0.0, 3.0]]), seed=0)  # type: ignore[arg-type]


def test_a_body_overlapping_the_terrain_is_a_one_line_error() -> None:
    # ObstacleTraverser-v1 places the robot's bottom-left voxel at (2, 4); the terrain has a bump
    # at (44, 4), so a 43-wide body would overlap it.
    with pytest.raises(MorphcompError, match=r"cannot be placed in ObstacleTraverser-v1.*overlaps"):
        make_env("ObstacleTraverser-v1", Body.from_text("3" * 43), seed=0)
    env = make_env("ObstacleTraverser-v1", Body.from_text("3" * 42), seed=0)
    env.close()


def _goals(env: gym.Env) -> list[int]:
    return [goal.x_goal for goal in env.unwrapped.goals]


def test_bidirectional_walker_goals_are_seeded_and_leave_global_random_alone() -> None:
    body = Body.from_text("33333/30303")
    random.seed(1)
    expected_global = [random.random() for _ in range(3)]
    random.seed(1)
    # EvoGym's constructor draws goals too: building the env must not consume global draws either.
    first = make_env("BidirectionalWalker-v0", body, seed=7)
    first.reset(seed=11)
    goals_a = _goals(first)
    first.reset()
    goals_b = _goals(first)
    # EvoGym draws goals from the global random module; here it is untouched.
    assert [random.random() for _ in range(3)] == expected_global

    random.seed(999)  # the global state does not matter either
    second = make_env("BidirectionalWalker-v0", body, seed=7)
    second.reset(seed=11)
    assert _goals(second) == goals_a
    second.reset()
    assert _goals(second) == goals_b
    assert goals_a != goals_b

    # Goals stay in EvoGym's range: positions 20..49, total travel from 35 of at least 100 voxels.
    assert all(20 <= g < 50 for g in goals_a)
    assert sum(abs(b - a) for a, b in zip([35, *goals_a[:-1]], goals_a, strict=True)) >= 100

    # The constructor seed seeds the first reset without a seed.
    third = make_env("BidirectionalWalker-v0", body, seed=11)
    third.reset()
    assert _goals(third) == goals_a
    for env in (first, second, third):
        env.close()


def _rollout(task: str, body: Body, seed: int, steps: int) -> list[float]:
    env = make_env(task, body, seed=seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(0)
    rewards = []
    for _ in range(steps):
        _, reward, terminated, truncated, _ = env.step(rng.uniform(0.6, 1.6, size=body.n_actuators))
        rewards.append(float(reward))
        if terminated or truncated:
            break
    env.close()
    return rewards


def test_same_seed_same_actions_same_rewards() -> None:
    body = Body.from_text("33333/30303")
    assert _rollout("BidirectionalWalker-v0", body, 3, 60) == _rollout("BidirectionalWalker-v0", body, 3, 60)


def test_simulator_instability_is_flagged_and_evogyms_penalty_stands() -> None:
    # A column of five vertical actuators driven by a square wave (two steps fully contracted, two
    # fully expanded) makes EvoGym's simulator report an unstable state at step 449 on Walker-v0.
    body = Body.from_text("4/4/4/4/4")
    env = make_env("Walker-v0", body, seed=0)
    env.reset(seed=0)
    flags = []
    for i in range(500):
        action = np.full(body.n_actuators, 1.6 if (i // 2) % 2 else 0.6)
        _, reward, terminated, truncated, info = env.step(action)
        flags.append(info["unstable"])
        if terminated or truncated:
            break
    env.close()
    assert flags.count(True) == 1 and flags[-1] and len(flags) == 450
    assert terminated and not truncated
    # EvoGym's -3 plus the step's (tiny) forward progress.
    assert reward == pytest.approx(-3.0, abs=0.01)


def test_evogyms_console_output_stays_off_stdout() -> None:
    code = (
        "from morphcomp.bodies.body import Body\n"
        "from morphcomp.tasks import make_env\n"
        "env = make_env('Walker-v0', Body.from_text('33'), seed=0)\n"
        "env.reset(seed=0)\n"
        "print('only this')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert result.stdout == "only this\n"
    assert "Using Evolution Gym Simulator" in result.stderr
