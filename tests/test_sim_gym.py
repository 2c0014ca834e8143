"""morphcomp.sim.gym: the Gymnasium env and vector env on the JAX simulator, against EvoGym."""

from __future__ import annotations

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest

import morphcomp.sim  # noqa: F401  (registers morphcomp/<task>)
from morphcomp.bodies.body import Body, InvalidBodyError
from morphcomp.sim.gym import FastEnv, FastVectorEnv
from tests.sim_helpers import action_sequence, grid_of, make_evogym

BODY = grid_of("30403/34343/31113")


def test_registered_env_matches_evogym() -> None:
    ours = gym.make("morphcomp/Walker-v0", body=BODY)
    theirs, their_obs = make_evogym("Walker-v0", BODY)
    try:
        obs, _ = ours.reset(seed=0)
        assert ours.observation_space.shape == theirs.observation_space.shape
        assert ours.action_space.shape == theirs.action_space.shape
        assert ours.spec.max_episode_steps == 500
        np.testing.assert_allclose(obs, their_obs, rtol=0, atol=1e-12)
        for action in action_sequence("random", ours.action_space.shape[0], 5, seed=1):
            obs, reward, terminated, truncated, _ = ours.step(action)
            their_obs, their_reward, their_terminated, their_truncated, _ = theirs.step(action.copy())
            np.testing.assert_allclose(obs, their_obs, rtol=0, atol=1e-10)
            assert reward == pytest.approx(their_reward, abs=1e-10)
            assert (terminated, truncated) == (their_terminated, their_truncated)
    finally:
        theirs.close()


def test_invalid_body_is_rejected_before_simulation() -> None:
    with pytest.raises(InvalidBodyError, match="disconnected"):
        gym.make("morphcomp/Walker-v0", body=np.array([[3, 0, 3]]))


def test_vector_env_steps_copies_and_autoresets() -> None:
    envs = FastVectorEnv("Walker-v0", BODY, num_envs=3)
    single = gym.make("morphcomp/Walker-v0", body=BODY)
    obs, _ = envs.reset(seed=0)
    single_obs, _ = single.reset(seed=0)
    assert obs.shape == (3, *single.observation_space.shape)
    np.testing.assert_allclose(obs[0], single_obs, rtol=0, atol=1e-12)
    action = np.full((3, single.action_space.shape[0]), 1.2)
    obs, reward, terminated, truncated, _ = envs.step(action)
    single_obs, single_reward, *_ = single.step(action[0])
    np.testing.assert_allclose(obs, np.broadcast_to(single_obs, obs.shape), rtol=0, atol=1e-12)
    np.testing.assert_allclose(reward, single_reward, rtol=0, atol=1e-12)
    # Mark copy 1 as finished: the next step resets it (reward 0, first observation) and steps the rest.
    first, _ = single.reset(seed=0)
    envs._state = envs._state._replace(done=envs._state.done.at[1].set(True))
    obs, reward, terminated, truncated, _ = envs.step(action)
    np.testing.assert_allclose(obs[1], first, rtol=0, atol=1e-12)
    assert reward[1] == 0.0 and not terminated[1] and not truncated[1]
    assert int(envs._state.t[1]) == 0 and int(envs._state.t[0]) == 2
    assert not np.allclose(obs[0], first)
    assert jnp.all(envs._state.done == jnp.array([False, False, False]))


def test_the_fast_env_passes_gymnasiums_check_env() -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make("morphcomp/Walker-v0", body=BODY)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.parametrize("task", ["Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1"])
def test_fast_env_passes_gymnasiums_env_checker(task: str) -> None:
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(FastEnv(task, Body.from_text("33333/30303/30303")), skip_render_check=True)
    # The one remark is about EvoGym's own action space, [0.6, 1.6], which FastEnv keeps on purpose.
    assert [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)] == []
