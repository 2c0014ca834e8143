"""How the fast backend measures a lane's policy: the portable float64 policy of a lane's parameters
(:func:`portable_policy`), played one lane at a time by :class:`LaneEvaluator`, bit-identical to
:class:`~morphcomp.sim.gym.FastEnv`, so that ``morphcomp evaluate`` reproduces the fitness."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any, NamedTuple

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


class _Playing(NamedTuple):
    """An episode's loop carry: the state without the body's parameters, and the running tallies."""

    dynamic: tuple
    obs: Any
    total: Any
    length: Any
    unstable: Any
    done: Any
    finite: Any


class LaneEvaluator:
    """Deterministic episodes of a lane's policy: its NumPy forward pass, the batched simulator.

    Each lane is stepped on its own (a batch of one): XLA vectorises the observation and reward
    code across a batch, which moves their last bits, and a chaotic gait amplifies last bits into
    a different return. A batch of one is bit-identical to :class:`~morphcomp.sim.gym.FastEnv`,
    whatever the padding, so a re-evaluation reproduces the fitness exactly.

    An episode is one XLA call, a ``while_loop`` of env steps whose policy is the same NumPy
    forward pass, called back on the host (:func:`~morphcomp.sim.host_call.host_call`): a loop in
    Python paid a jitted call and three transfers each step, about 40 % of a step once the kernel's
    callback had become cheap. The episodes are the same, bit for bit (``tests/test_host_call.py``).
    """

    def __init__(self, sim: Any, body_index: np.ndarray) -> None:
        import jax

        from morphcomp.sim.gym import next_reset_key

        self._sim = sim
        self._params = [jax.tree.map(lambda x, b=b: x[b : b + 1], sim.params) for b in body_index]
        # The policies being played, by call: one compiled episode serves every policy and
        # every thread, each call naming its own policy by a token.
        self._playing: dict[int, tuple[PortablePolicy, Callable | None]] = {}
        self._tokens = itertools.count()
        self._episode = jax.jit(self._episode_function())
        self._next_reset_key = next_reset_key

    def _act(self, token: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray]:
        """The host side of a step: the policy's padded action for the observation."""
        policy, to_env = self._playing[int(token)]
        actions = np.zeros((1, self._sim.padding.actuators))
        action, _ = policy.predict(obs[0, : policy.obs_dim], deterministic=True)
        actions[0, : policy.act_dim] = action if to_env is None else to_env(action)
        return (actions,)

    def _episode_function(self) -> Callable:
        import jax
        import jax.numpy as jnp

        from morphcomp.sim.env import EnvState
        from morphcomp.sim.host_call import host_call

        sim = self._sim
        action_shape = [jax.ShapeDtypeStruct((1, sim.padding.actuators), np.float64)]

        def episode(params: Any, key: jax.Array, token: jax.Array, obs_dim: jax.Array) -> _Playing:
            state, obs = jax.vmap(sim.reset)(key[None], params)
            true_obs = jnp.arange(obs.shape[1]) < obs_dim

            def step(playing: _Playing) -> _Playing:
                (actions,) = host_call(
                    self._act, action_shape, token, playing.obs, vmap_method="broadcast_all"
                )
                state, obs, reward, _, info = jax.vmap(sim.step)(EnvState(params, *playing.dynamic), actions)
                return _Playing(
                    dynamic=tuple(state)[1:],
                    obs=obs,
                    total=playing.total + reward[0],
                    length=playing.length + 1,
                    unstable=playing.unstable | info["unstable"][0],
                    done=(info["terminated"] | info["truncated"])[0],
                    finite=jnp.all(jnp.isfinite(obs[0]) | ~true_obs) & jnp.isfinite(reward[0]),
                )

            start = _Playing(
                dynamic=tuple(state)[1:],
                obs=obs,
                total=jnp.zeros((), jnp.float64),
                length=jnp.zeros((), jnp.int32),
                unstable=jnp.zeros((), bool),
                done=jnp.zeros((), bool),
                finite=jnp.ones((), bool),
            )
            return jax.lax.while_loop(lambda playing: ~playing.done & playing.finite, step, start)

        return episode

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
        token = next(self._tokens)
        self._playing[token] = (policy, to_env)
        try:
            played = jax.device_get(
                self._episode(self._params[lane], key, np.int64(token), np.int64(policy.obs_dim))
            )
        finally:
            del self._playing[token]
        if not played.finite:
            return None
        return Episode(
            total_return=float(played.total), length=int(played.length), unstable=bool(played.unstable)
        )
