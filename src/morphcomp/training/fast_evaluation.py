"""How the fast backend measures a lane's policy: the portable float64 policy of a lane's parameters
(:func:`portable_policy`), played one lane at a time by :class:`LaneEvaluator`, bit-identical to
:class:`~morphcomp.sim.gym.FastEnv`, so that ``morphcomp evaluate`` reproduces the fitness."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from morphcomp.training.episodes import Episode
from morphcomp.training.portable import PortablePolicy


def portable_policy(params: Any, lane: int, *, obs_dim: int, act_dim: int, rescale: bool) -> PortablePolicy:
    """Lane ``lane``'s actor cut to its body's true sizes, as float64 arrays."""
    layers = params.actor
    kernels = [np.asarray(layer.kernel[lane], dtype=np.float64) for layer in layers]
    biases = [np.asarray(layer.bias[lane], dtype=np.float64) for layer in layers]
    kernels[0] = kernels[0][:obs_dim]
    kernels[-1] = kernels[-1][:, :act_dim]
    biases[-1] = biases[-1][:act_dim]
    log_std = np.asarray(params.log_std[lane], dtype=np.float64)[:act_dim]
    return PortablePolicy(
        kernels=tuple(kernels), biases=tuple(biases), log_std=log_std, rescale_actions=rescale
    )


class LaneEvaluator:
    """Deterministic episodes of a lane's policy: its NumPy forward pass, the batched simulator.

    Each lane is stepped on its own (a batch of one): XLA vectorises the observation and reward
    code across a batch, which moves their last bits, and a chaotic gait amplifies last bits into
    a different return. A batch of one is bit-identical to :class:`~morphcomp.sim.gym.FastEnv`,
    whatever the padding, so a re-evaluation reproduces the fitness exactly.
    """

    def __init__(self, sim: Any, body_index: np.ndarray) -> None:
        import jax
        import jax.numpy as jnp

        from morphcomp.sim.env import EnvState
        from morphcomp.sim.gym import next_reset_key

        self._sim = sim
        self._params = [jax.tree.map(lambda x, b=b: x[b : b + 1], sim.params) for b in body_index]
        self._reset = jax.jit(jax.vmap(sim.reset))

        def step(params: Any, dynamic: tuple, actions: jax.Array) -> tuple:
            # The body's parameters go in but not out: returned, each of its 20 tables would be
            # copied every step. The flags come back as one array, since each array read back to
            # NumPy is a transfer of its own. Neither changes a bit of the step (tested).
            state, obs, reward, _, info = jax.vmap(sim.step)(EnvState(params, *dynamic), actions)
            flags = jnp.stack([info["unstable"], info["terminated"] | info["truncated"]])
            return tuple(state)[1:], obs, reward, flags

        self._step = jax.jit(step)
        self._next_reset_key = next_reset_key

    def run(self, lane: int, policy: PortablePolicy, seed: int) -> Episode | None:
        """One episode of lane ``lane`` reset with ``seed``; None if its simulation diverged."""
        import jax
        from gymnasium.spaces import Box
        from gymnasium.wrappers.utils import rescale_box

        from morphcomp.sim import constants as c

        to_env = None
        if policy.rescale_actions:
            box = Box(c.ACTION_LOW, c.ACTION_HIGH, shape=(policy.act_dim,), dtype=np.float64)
            to_env = rescale_box(box, -1.0, 1.0)[2]  # the function gymnasium's RescaleAction applies
        key = self._next_reset_key(jax.random.key(seed))[1]
        params = self._params[lane]
        state, obs = self._reset(key[None], params)
        dynamic = tuple(state)[1:]
        actions = np.zeros((1, self._sim.padding.actuators))
        total, length, unstable = 0.0, 0, False
        obs = np.asarray(obs)
        while True:
            action, _ = policy.predict(obs[0, : policy.obs_dim], deterministic=True)
            actions[0, : policy.act_dim] = action if to_env is None else to_env(action)
            dynamic, obs, reward, flags = self._step(params, dynamic, actions)
            obs, reward, flags = np.asarray(obs), float(np.asarray(reward)[0]), np.asarray(flags)
            if not (np.all(np.isfinite(obs[0, : policy.obs_dim])) and math.isfinite(reward)):
                return None
            total += reward
            length += 1
            unstable = unstable or bool(flags[0, 0])
            if flags[1, 0]:
                return Episode(total_return=total, length=length, unstable=unstable)
