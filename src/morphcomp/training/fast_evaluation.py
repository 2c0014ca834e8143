"""How the fast backend measures a lane's policy: the portable float64 policy of a lane's parameters
(:func:`portable_policy`), played one lane at a time by :class:`LaneEvaluator`, bit-identical to
:class:`~morphcomp.sim.gym.FastEnv`, so that ``morphcomp evaluate`` reproduces the fitness."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from morphcomp.training.episodes import Episode
from morphcomp.training.portable import PortablePolicy

if TYPE_CHECKING:
    pass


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

        from morphcomp.sim.gym import next_reset_key

        self._sim = sim
        self._params = [jax.tree.map(lambda x, b=b: x[b : b + 1], sim.params) for b in body_index]
        self._reset = jax.jit(jax.vmap(sim.reset))
        self._step = jax.jit(jax.vmap(sim.step))
        self._next_reset_key = next_reset_key

    def run(self, lane: int, policy: PortablePolicy, seed: int) -> Episode | None:
        """One episode of lane ``lane`` reset with ``seed``; None if its simulation diverged."""
        import jax
        import jax.numpy as jnp
        from gymnasium.spaces import Box
        from gymnasium.wrappers.utils import rescale_box

        from morphcomp.sim import constants as c

        to_env = None
        if policy.rescale_actions:
            box = Box(c.ACTION_LOW, c.ACTION_HIGH, shape=(policy.act_dim,), dtype=np.float64)
            to_env = rescale_box(box, -1.0, 1.0)[2]  # the function gymnasium's RescaleAction applies
        key = self._next_reset_key(jax.random.key(seed))[1]
        state, obs = self._reset(key[None], self._params[lane])
        actions = np.zeros((1, self._sim.padding.actuators))
        total, length, unstable = 0.0, 0, False
        obs = np.asarray(obs)
        while True:
            action, _ = policy.predict(obs[0, : policy.obs_dim], deterministic=True)
            actions[0, : policy.act_dim] = action if to_env is None else to_env(action)
            state, obs, reward, _, info = self._step(state, jnp.asarray(actions))
            # One transfer to NumPy per step rather than indexing the JAX arrays, which dispatches an op
            # for each value read (measured: 1.01-1.06x on a whole episode; the step itself dominates).
            obs, reward, flags = jax.device_get(
                (obs, reward, (info["unstable"], info["terminated"], info["truncated"]))
            )
            reward = float(reward[0])
            if not (np.all(np.isfinite(obs[0, : policy.obs_dim])) and math.isfinite(reward)):
                return None
            total += reward
            length += 1
            unstable = unstable or bool(flags[0][0])
            if bool(flags[1][0]) or bool(flags[2][0]):
                return Episode(total_return=total, length=length, unstable=unstable)
