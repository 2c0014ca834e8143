"""Gymnasium front ends for the JAX simulator: one env, and a vector env of one body.

``gym.make("morphcomp/Walker-v0", body=grid)`` (also ``morphcomp/BidirectionalWalker-v0`` and
``morphcomp/ObstacleTraverser-v1``) behaves like EvoGym's env of the same name: same observation,
action space, reward, termination and time limit. :class:`FastVectorEnv` steps ``num_envs`` copies
of one body in one jitted call and resets finished copies on the next step (Gymnasium's default
"next step" autoreset).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from morphcomp.bodies.body import Body
from morphcomp.sim import constants as c
from morphcomp.sim.env import BatchedTask
from morphcomp.sim.padding import Padding


def _spaces(sim: BatchedTask) -> tuple[spaces.Box, spaces.Box]:
    obs_dim, act_dim = int(sim.obs_dims[0]), int(sim.act_dims[0])
    observation = spaces.Box(low=-100.0, high=100.0, shape=(obs_dim,), dtype=np.float64)
    action = spaces.Box(low=c.ACTION_LOW, high=c.ACTION_HIGH, shape=(act_dim,), dtype=np.float64)
    return observation, action


def _padded(sim: BatchedTask, action: np.ndarray) -> jax.Array:
    action = np.asarray(action, dtype=np.float64)
    out = np.zeros((*action.shape[:-1], sim.padding.actuators))
    out[..., : action.shape[-1]] = action
    return jnp.asarray(out)


def next_reset_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(next key, key of this reset)``; ``reset(seed=s)`` starts from ``jax.random.key(s)``.

    The fast backend's evaluations draw their goals the same way, so that a re-evaluation in
    :class:`FastEnv` sees the goals the evaluation during training saw.
    """
    following, this = jax.random.split(key)
    return following, this


class FastEnv(gym.Env):
    """One EvoGym task for one body on the JAX simulator.

    Args:
        task: EvoGym id (Walker-v0, BidirectionalWalker-v0, ObstacleTraverser-v1).
        body: the robot (a :class:`~morphcomp.bodies.body.Body` or anything ``Body.from_grid`` accepts).
        padding: the simulator's array sizes (see :meth:`BatchedTask.build`); None fits the body.
    """

    metadata = {"render_modes": ()}  # noqa: RUF012  (gymnasium reads a plain class attribute)

    def __init__(self, task: str, body: Any, padding: Padding | None = None) -> None:
        grid = body.grid if isinstance(body, Body) else Body.from_grid(np.asarray(body)).grid
        self._sim = BatchedTask.build(task, [grid], padding=padding)
        self._params = self._sim.body(0)
        self.observation_space, self.action_space = _spaces(self._sim)
        self._obs_dim = int(self._sim.obs_dims[0])
        self._reset = jax.jit(self._sim.reset)
        self._step = jax.jit(self._sim.step)
        self._state = None
        self._key = jax.random.key(0)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Back to time 0; ``seed`` seeds BidirectionalWalker's goal draws."""
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, key = next_reset_key(self._key)
        self._state, obs = self._reset(key, self._params)
        return np.asarray(obs[: self._obs_dim]), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One env step, as EvoGym's env."""
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        self._state, obs, reward, _, info = self._step(self._state, _padded(self._sim, action))
        info = {k: bool(v) for k, v in info.items()}
        return np.asarray(obs[: self._obs_dim]), float(reward), info["terminated"], info["truncated"], info


class FastVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of one body stepped together in one jitted, vmapped call.

    Args:
        task: EvoGym id.
        body: the robot.
        num_envs: number of copies.
        seed: seeds the goal draws of BidirectionalWalker-v0.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(self, task: str, body: Any, num_envs: int, seed: int = 0) -> None:
        grid = body.grid if isinstance(body, Body) else Body.from_grid(np.asarray(body)).grid
        self._sim = BatchedTask.build(task, [grid])
        self.num_envs = int(num_envs)
        self.single_observation_space, self.single_action_space = _spaces(self._sim)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs_dim = int(self._sim.obs_dims[0])
        self._params = jax.tree.map(lambda x: jnp.repeat(x, self.num_envs, axis=0), self._sim.params)
        self._key = jax.random.key(seed)
        sim = self._sim

        def step_or_reset(state: Any, action: jax.Array, key: jax.Array, params: Any) -> tuple:
            new, obs, reward, _, info = sim.step(state, action)
            fresh, fresh_obs = sim.reset(key, params)
            # An env that finished on the previous step restarts now and reports a zero reward.
            again = state.done
            new = jax.tree.map(lambda a, b: jnp.where(again, a, b), fresh, new)
            obs = jnp.where(again, fresh_obs, obs)
            reward = jnp.where(again, 0.0, reward)
            info = {k: jnp.where(again, False, v) for k, v in info.items()}
            return new, obs, reward, info

        self._step = jax.jit(jax.vmap(step_or_reset))
        self._reset = jax.jit(jax.vmap(sim.reset))
        self._state = None

    def _keys(self) -> jax.Array:
        self._key, key = jax.random.split(self._key)
        return jax.random.split(key, self.num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Resets every copy."""
        if seed is not None:
            self._key = jax.random.key(seed)
        self._state, obs = self._reset(self._keys(), self._params)
        return np.asarray(obs[:, : self._obs_dim]), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Steps every copy; copies that finished on the previous call are reset instead."""
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        self._state, obs, reward, info = self._step(
            self._state, _padded(self._sim, actions), self._keys(), self._params
        )
        info = {k: np.asarray(v) for k, v in info.items()}
        return (
            np.asarray(obs[:, : self._obs_dim]),
            np.asarray(reward),
            info["terminated"],
            info["truncated"],
            info,
        )
