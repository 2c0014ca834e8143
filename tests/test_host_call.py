"""``morphcomp.sim.host_call``: jax.pure_callback's contract, on NumPy arrays, at a fraction of its
cost per operand; and the fast backend's evaluator, which steps through it, still playing the
episodes the full batched step plays, bit for bit."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from morphcomp.sim.host_call import host_call
from tests.sim_helpers import GAIT_BODIES, TASK_IDS


def _affine(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return x * 3.0 + y, (x > y)


def _affine_on_numpy(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    assert type(x) is np.ndarray and type(y) is np.ndarray  # XLA's buffers, not jax.Array copies
    return _affine(x, y)


def _shapes(x: jax.Array) -> list[jax.ShapeDtypeStruct]:
    return [jax.ShapeDtypeStruct(x.shape, x.dtype), jax.ShapeDtypeStruct(x.shape, np.bool_)]


def _through_host(x: jax.Array, y: jax.Array, vmap_method: str) -> list[jax.Array]:
    return host_call(_affine_on_numpy, _shapes(x), x, y, vmap_method=vmap_method)


def _through_pure_callback(x: jax.Array, y: jax.Array, vmap_method: str) -> list[jax.Array]:
    return list(jax.pure_callback(_affine, tuple(_shapes(x)), x, y, vmap_method=vmap_method))


@settings(max_examples=20, deadline=None)
@given(
    rows=st.integers(1, 5),
    cols=st.integers(1, 4),
    seed=st.integers(0, 2**16),
    vmap_method=st.sampled_from(["broadcast_all", "expand_dims"]),
)
def test_host_call_agrees_with_pure_callback_eagerly_jitted_and_vmapped(
    rows: int, cols: int, seed: int, vmap_method: str
) -> None:
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(rows, cols)).astype(np.float32))
    y = jnp.asarray(rng.normal(size=(cols,)).astype(np.float32))  # unbatched under vmap
    for transform in (
        lambda f: f,
        jax.jit,
        lambda f: jax.jit(jax.vmap(f, in_axes=(0, None))),
    ):
        ours = transform(functools.partial(_through_host, vmap_method=vmap_method))(x, y)
        theirs = transform(functools.partial(_through_pure_callback, vmap_method=vmap_method))(x, y)
        for a, b in zip(ours, theirs, strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    expected = np.asarray(x) * 3.0 + np.asarray(y)
    np.testing.assert_array_equal(np.asarray(_through_host(x, y, vmap_method)[0]), expected)


def test_host_call_refuses_what_it_cannot_batch_or_unpack() -> None:
    x = jnp.ones(3)
    with pytest.raises(ValueError, match="broadcast_all or expand_dims"):
        host_call(_affine, _shapes(x), x, x, vmap_method="sequential")

    def lone(v: jax.Array) -> list[jax.Array]:
        return host_call(lambda a: a * 2.0, _shapes(v)[:1], v, vmap_method="broadcast_all")

    with pytest.raises(Exception, match="not a tuple of arrays"):
        jax.block_until_ready(jax.jit(lone)(x))
    with pytest.raises(TypeError, match="not a tuple of arrays"):
        lone(x)  # eagerly too


def _full_step_episode(sim, lane: int, policy, seed: int) -> tuple[float, int, bool]:
    """An episode through the plain jitted batched step, the whole state in and out: what the
    evaluator's leaner step must reproduce."""
    from gymnasium.spaces import Box
    from gymnasium.wrappers.utils import rescale_box

    from morphcomp.sim import constants as c
    from morphcomp.sim.gym import next_reset_key

    box = Box(c.ACTION_LOW, c.ACTION_HIGH, shape=(policy.act_dim,), dtype=np.float64)
    to_env = rescale_box(box, -1.0, 1.0)[2]
    params = jax.tree.map(lambda x: x[lane : lane + 1], sim.params)
    state, obs = jax.jit(jax.vmap(sim.reset))(next_reset_key(jax.random.key(seed))[1][None], params)
    step = jax.jit(jax.vmap(sim.step))
    actions = np.zeros((1, sim.padding.actuators))
    total, length, unstable = 0.0, 0, False
    while True:
        action, _ = policy.predict(np.asarray(obs)[0, : policy.obs_dim], deterministic=True)
        actions[0, : policy.act_dim] = to_env(action)
        state, obs, reward, done, info = step(state, jnp.asarray(actions))
        total += float(reward[0])
        length += 1
        unstable = unstable or bool(info["unstable"][0])
        assert math.isfinite(total)
        if bool(done[0]):
            return total, length, unstable


@pytest.mark.parametrize("task", TASK_IDS)
def test_the_evaluator_plays_the_episodes_of_the_full_step(task: str) -> None:
    from morphcomp.sim.env import BatchedTask
    from morphcomp.training.fast_evaluation import LaneEvaluator
    from morphcomp.training.portable import PortablePolicy

    bodies = list(GAIT_BODIES.values())[:2]  # two paddings: each lane is cut from the batch's arrays
    sim = BatchedTask.build(task, bodies, backend="numba")
    evaluator = LaneEvaluator(sim, np.arange(len(bodies)))
    rng = np.random.default_rng(11)
    for lane in range(len(bodies)):
        obs_dim, act_dim, hidden = int(sim.obs_dims[lane]), int(sim.act_dims[lane]), 16
        policy = PortablePolicy(
            kernels=tuple(rng.normal(0, 0.3, shape) for shape in ((obs_dim, hidden), (hidden, act_dim))),
            biases=(np.zeros(hidden), rng.normal(0, 0.3, act_dim)),
            log_std=np.zeros(act_dim),
            rescale_actions=True,
        )
        episode = evaluator.run(lane, policy, seed=lane + 1)
        assert episode is not None
        expected = _full_step_episode(sim, lane, policy, seed=lane + 1)
        assert (episode.total_return, episode.length, episode.unstable) == expected


def test_the_evaluator_ends_an_unstable_episode_as_the_full_step_does() -> None:
    """NaN actions make the kernel keep its last state and flag the step unstable: the episode ends
    there with EvoGym's penalty, in the evaluator's loop as in the plain step's."""
    from morphcomp.sim.env import BatchedTask
    from morphcomp.sim.tasks import UNSTABLE_PENALTY
    from morphcomp.training.fast_evaluation import LaneEvaluator
    from morphcomp.training.portable import PortablePolicy

    sim = BatchedTask.build("Walker-v0", list(GAIT_BODIES.values())[:1], backend="numba")
    obs_dim, act_dim = int(sim.obs_dims[0]), int(sim.act_dims[0])
    nan_policy = PortablePolicy(
        kernels=(np.full((obs_dim, act_dim), np.nan),),
        biases=(np.zeros(act_dim),),
        log_std=np.zeros(act_dim),
        rescale_actions=True,
    )
    episode = LaneEvaluator(sim, np.arange(1)).run(0, nan_policy, seed=1)
    assert episode is not None and (episode.length, episode.unstable) == (1, True)
    assert episode.total_return == UNSTABLE_PENALTY
    assert (episode.total_return, episode.length, episode.unstable) == _full_step_episode(
        sim, 0, nan_policy, seed=1
    )
