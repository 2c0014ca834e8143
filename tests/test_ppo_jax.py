"""The JAX PPO against Stable-Baselines3's, padding equivalence, and a jitted end-to-end run.

The SB3 comparison feeds one rollout buffer to both implementations, from the same weights and
with the same minibatch orders, in float32 as SB3 trains (its policy casts observations to float32),
and compares the weights after ``n_epochs`` of minibatch updates. It checks the GAE, the flattening order, the advantage
normalisation, the three loss terms, the gradient clip and Adam in one go.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.sim.env import BatchedTask
from morphcomp.sim.gym import FastEnv
from morphcomp.training.ppo_jax import (
    Layer,
    Params,
    PPOConfig,
    Rollout,
    lane_keys,
    make_lane_functions,
    make_optimiser,
    make_train,
)
from morphcomp.training.presets import resolve_config

SMALL = "3/3"  # 2 actuators
# SB3 trains in float32: weights agree to its rounding (~3e-8 measured), updates are ~1e-3.
ATOL_FLOAT32 = 1e-6
LARGE = "333/343/333"


def _sim(texts: list[str], task: str = "Walker-v0") -> BatchedTask:
    return BatchedTask.build(task, [Body.from_text(t).grid for t in texts], backend="numba")


def _sb3_params(model: PPO) -> Params:
    policy = model.policy

    def layers(modules: list[torch.nn.Linear]) -> tuple[Layer, ...]:
        return tuple(
            Layer(jnp.asarray(m.weight.detach().numpy().T), jnp.asarray(m.bias.detach().numpy()))
            for m in modules
        )

    pi = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)] + [policy.action_net]
    vf = [m for m in policy.mlp_extractor.value_net if isinstance(m, torch.nn.Linear)] + [policy.value_net]
    return Params(actor=layers(pi), critic=layers(vf), log_std=jnp.asarray(policy.log_std.detach().numpy()))


@pytest.mark.parametrize("n_envs", [1, 2])
def test_learn_equals_sb3_ppo_train_on_the_same_rollout(n_envs: int) -> None:
    # A small clip range, so that the clipped branch of the surrogate is taken (asserted below).
    config = PPOConfig(hidden=(16, 16), n_envs=n_envs, n_steps=16, batch_size=8, n_epochs=3, clip_range=0.01)
    env = DummyVecEnv(
        [lambda: gym.wrappers.RescaleAction(FastEnv("Walker-v0", Body.from_text(SMALL)), -1.0, 1.0)] * n_envs
    )
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        policy_kwargs={"net_arch": {"pi": [16, 16], "vf": [16, 16]}, "activation_fn": torch.nn.Tanh},
        seed=0,
        device="cpu",
    )
    model.set_logger(configure(None, []))
    params = _sb3_params(model)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    # A rollout with episode ends, a noticeably changed log-std and actions beyond the box.
    rng = np.random.default_rng(7)
    with torch.no_grad():
        model.policy.log_std.add_(0.3)
    params = params._replace(log_std=jnp.asarray(model.policy.log_std.detach().numpy()))
    steps, envs = config.n_steps, n_envs
    obs = rng.normal(size=(steps, envs, obs_dim)).astype(np.float32)
    action = rng.normal(scale=1.5, size=(steps, envs, act_dim)).astype(np.float32)
    reward = rng.normal(size=(steps, envs)).astype(np.float32)
    done = rng.random((steps, envs)) < 0.15
    with torch.no_grad():
        value, log_prob, _ = model.policy.evaluate_actions(
            torch.as_tensor(obs.reshape(-1, obs_dim)), torch.as_tensor(action.reshape(-1, act_dim))
        )
    value = value.numpy().reshape(steps, envs)
    log_prob = log_prob.numpy().reshape(steps, envs)
    last_value = rng.normal(size=envs).astype(np.float32)

    buffer = model.rollout_buffer
    buffer.reset()
    episode_start = np.concatenate([np.zeros((1, envs), bool), done[:-1]])
    for t in range(steps):
        buffer.add(
            obs[t],
            action[t],
            reward[t],
            episode_start[t],
            torch.as_tensor(value[t]),
            torch.as_tensor(log_prob[t]),
        )
    buffer.compute_returns_and_advantage(last_values=torch.as_tensor(last_value), dones=done[-1])

    np.random.seed(11)
    orders = np.stack([np.random.permutation(steps * envs) for _ in range(config.n_epochs)])
    np.random.seed(11)  # SB3's buffer draws one permutation per epoch from NumPy's global state
    model.train()
    assert model.logger.name_to_value["train/clip_fraction"] > 0

    sim = _sim([SMALL])
    functions = make_lane_functions(config, sim)
    lane = make_train(config, sim, np.array([0])).lanes
    lane = jax.tree.map(lambda x: x[0], lane)
    optimiser = make_optimiser(config)
    data = Rollout(
        obs=jnp.asarray(obs),
        action=jnp.asarray(action),
        log_prob=jnp.asarray(log_prob),
        value=jnp.asarray(value),
        reward=jnp.asarray(reward),
        done=jnp.asarray(done, jnp.float32),
        last_value=jnp.asarray(last_value),
    )
    new, _, log = jax.jit(functions.learn)(lane, params, optimiser.init(params), data, jnp.asarray(orders))
    # The training log holds what SB3's logger records for the same update (float32 sums).
    for name, value in log._asdict().items():
        np.testing.assert_allclose(
            float(value), model.logger.name_to_value[f"train/{name}"], rtol=1e-4, atol=1e-6
        )
    expected = _sb3_params(model)
    moved = max(
        float(jnp.max(jnp.abs(a - b)))
        for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(params), strict=True)
    )
    assert moved > 1e-4  # the update did something measurable
    for ours, theirs in zip(jax.tree.leaves(new), jax.tree.leaves(expected), strict=True):
        # float32 as in SB3; torch's clip also adds 1e-6 to the norm, optax does not
        np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=0, atol=ATOL_FLOAT32)
    if n_envs == 1:
        return
    # The comparison sees a wrong value-loss weight or a missing gradient clip, which Adam's scale
    # invariance could hide (the critic is a network of its own): the clip engages here and couples
    # them (gaps measured: 4e-4 and 6e-4; one case only, each costs a compilation).
    for changed in (dataclasses.replace(config, vf_coef=1.0), dataclasses.replace(config, max_grad_norm=1e9)):
        learn = jax.jit(make_lane_functions(changed, sim).learn)
        other, _, _ = learn(lane, params, optimiser.init(params), data, jnp.asarray(orders))
        gap = max(
            float(jnp.max(jnp.abs(a - b)))
            for a, b in zip(jax.tree.leaves(other), jax.tree.leaves(expected), strict=True)
        )
        assert gap > 50 * ATOL_FLOAT32, changed


def _one_update(texts: list[str], lane_body: int, seed: int) -> tuple:
    config = PPOConfig(hidden=(8, 8), n_envs=2, n_steps=8, batch_size=4, n_epochs=2, dtype=jnp.float64)
    trainer = make_train(config, _sim(texts), np.array([lane_body]))
    seeds = np.array([seed])
    states = trainer.init(trainer.initial_params(seeds), lane_keys(seeds))
    states, stats, _ = trainer.update(states)
    return trainer, states, stats


def test_a_padded_lane_gives_the_same_update_as_the_body_alone() -> None:
    alone, state_alone, stats_alone = _one_update([SMALL], 0, seed=3)
    padded, state_padded, stats_padded = _one_update([LARGE, SMALL], 1, seed=3)
    obs_dim, act_dim = int(alone.sim.obs_dims[0]), int(alone.sim.act_dims[0])
    assert padded.sim.obs_size > obs_dim and padded.sim.padding.actuators > act_dim
    # Every weight and Adam moment: the body's own entries equal the unpadded run's, and every
    # padded entry (inputs beyond obs_dim, actions beyond act_dim) is exactly zero.
    pairs = zip(
        jax.tree.leaves((state_alone.params, state_alone.opt_state)),
        jax.tree.leaves((state_padded.params, state_padded.opt_state)),
        strict=True,
    )
    for ours, padded_leaf in pairs:
        ours, padded_leaf = np.asarray(ours), np.array(padded_leaf)
        own = tuple(slice(0, n) for n in ours.shape)
        np.testing.assert_allclose(padded_leaf[own], ours, rtol=0, atol=1e-13)
        padded_leaf[own] = 0
        assert not np.any(padded_leaf)
    # the environments saw the same actions: the same returns so far, the same observations
    np.testing.assert_allclose(stats_padded.episode_return, stats_alone.episode_return, rtol=0, atol=1e-13)
    np.testing.assert_allclose(state_padded.obs[0][:, :obs_dim], state_alone.obs[0], rtol=0, atol=1e-13)
    assert not np.any(state_padded.obs[0][:, obs_dim:])


def _numpy_mlp(layers: tuple[Layer, ...], x: np.ndarray) -> np.ndarray:
    for layer in layers[:-1]:
        x = np.tanh(x @ np.asarray(layer.kernel) + np.asarray(layer.bias))
    return x @ np.asarray(layers[-1].kernel) + np.asarray(layers[-1].bias)


def test_episode_ends_reset_the_env_and_truncations_bootstrap_the_value() -> None:
    config = PPOConfig(hidden=(4,), n_envs=2, n_steps=8, batch_size=4, n_epochs=1, dtype=jnp.float64)
    sim = _sim([SMALL])
    sim = dataclasses.replace(sim, spec=dataclasses.replace(sim.spec, max_steps=3))  # episodes of 3 steps
    trainer = make_train(config, sim, np.array([0]))
    functions = make_lane_functions(config, sim)
    seeds = np.array([0])
    state = jax.tree.map(lambda x: x[0], trainer.init(trainer.initial_params(seeds), lane_keys(seeds)))
    lane = jax.tree.map(lambda x: x[0], trainer.lanes)
    _, rollout, stats = jax.jit(functions.rollout)(lane, state)
    done = np.asarray(rollout.done).astype(bool)
    assert done[:, 0].tolist() == [False, False, True, False, False, True, False, False]
    assert np.asarray(stats.episode_length)[done].tolist() == [3, 3, 3, 3]
    # Replay: SB3 adds gamma * V(final observation) to a truncated step's reward, and the next
    # observation is the reset one.
    env, obs = state.env, state.obs
    for t in range(config.n_steps):
        # (last bits differ: XLA compiles the step alone differently than inside the rollout's scan)
        np.testing.assert_allclose(rollout.obs[t], obs, rtol=0, atol=1e-12)
        # The oracle maps actions and evaluates the critic in NumPy, not with the module's helpers.
        env_action = 0.6 + 0.5 * (np.clip(np.asarray(rollout.action[t]), -1.0, 1.0) + 1.0)
        env, obs_after, reward, finished, info = jax.vmap(sim.step)(env, jnp.asarray(env_action))
        bootstrap = config.gamma * _numpy_mlp(state.params.critic, np.asarray(obs_after))[:, 0]
        expected = np.asarray(reward) + np.where(np.asarray(info["truncated"]), bootstrap, 0.0)
        np.testing.assert_allclose(rollout.reward[t], expected, rtol=0, atol=1e-12)
        if t + 1 < config.n_steps:
            fresh, fresh_obs = jax.vmap(sim.reset)(jax.random.split(jax.random.key(0), 2), lane.env_params)
            env = jax.tree.map(
                lambda a, b, done=finished: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b),
                fresh,
                env,
            )
            obs = np.where(np.asarray(finished)[:, None], np.asarray(fresh_obs), np.asarray(obs_after))


def test_a_diverging_lane_leaves_the_other_lanes_untouched() -> None:
    config = PPOConfig(hidden=(4,), n_steps=8, batch_size=4, n_epochs=1)
    trainer = make_train(config, _sim([SMALL, "33/34"]), np.array([0, 1]))
    seeds = np.array([0, 1])
    start = trainer.init(trainer.initial_params(seeds), lane_keys(seeds))
    healthy, _, _ = trainer.update(start)
    poisoned = start._replace(params=start.params._replace(log_std=start.params.log_std.at[1].set(jnp.nan)))
    after, stats, _ = trainer.update(poisoned)
    for x, y in zip(jax.tree.leaves(healthy.params), jax.tree.leaves(after.params), strict=True):
        np.testing.assert_array_equal(x[0], y[0])
    assert not np.asarray(stats.finite[1]).any() and np.asarray(stats.finite[0]).all()


def test_jitted_training_is_deterministic_and_equals_step_by_step_updates() -> None:
    config = PPOConfig(hidden=(8, 8), n_envs=2, n_steps=16, batch_size=8, n_epochs=2)
    trainer = make_train(config, _sim([LARGE, SMALL], "BidirectionalWalker-v0"), np.array([0, 1, 1]))
    seeds = np.array([0, 0, 1])
    start = trainer.init(trainer.initial_params(seeds), lane_keys(seeds))
    scanned = trainer.train(start, 3)
    again = trainer.train(start, 3)
    looped = start
    for _ in range(3):
        looped = trainer.update(looped)[0]
    for x, y, z in zip(
        jax.tree.leaves(scanned.params),
        jax.tree.leaves(again.params),
        jax.tree.leaves(looped.params),
        strict=True,
    ):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_allclose(x, z, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(scanned.timesteps) == 3 * config.rollout_size)
    leaves = jax.tree.leaves(scanned.params)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    # lanes 1 and 2 train the same body from different seeds: different weights
    assert not np.array_equal(scanned.params.actor[0].kernel[1], scanned.params.actor[0].kernel[2])
    returns = trainer.evaluate(scanned.params, jnp.stack([jax.random.key(9)[None]] * 3))
    assert returns.shape == (3, 1) and bool(jnp.all(jnp.isfinite(returns)))
    # the same body, params and goal key evaluate the same way
    same = trainer.evaluate(scanned.params, jnp.stack([jax.random.key(9)[None]] * 3))
    np.testing.assert_array_equal(returns, same)


def test_from_train_config_reads_the_ppo_presets_and_refuses_what_it_lacks() -> None:
    sane = PPOConfig.from_train_config(resolve_config("ppo", "sane"), hidden=(64, 64))
    assert (sane.batch_size, sane.n_steps, sane.n_epochs, sane.clip_range) == (32, 128, 4, 0.1)
    assert (
        sane.rescale_actions
        and not PPOConfig.from_train_config(resolve_config("ppo", "paper"), hidden=()).rescale_actions
    )
    with pytest.raises(MorphcompError, match="PPO only"):
        PPOConfig.from_train_config(resolve_config("sac", "sane"), hidden=(8,))
    with pytest.raises(MorphcompError, match="target_kl"):
        PPOConfig.from_train_config(resolve_config("ppo", "sane", overrides={"target_kl": 0.02}), hidden=(8,))
    with pytest.raises(MorphcompError, match="multiple of batch_size"):
        PPOConfig(hidden=(8,), n_steps=10, batch_size=4)


def _trainer(learn_chunk: int | None, lanes: np.ndarray, seeds: np.ndarray) -> tuple[Callable, Any]:
    config = PPOConfig(hidden=(8, 8), n_envs=2, n_steps=16, batch_size=8, n_epochs=2)
    trainer = make_train(config, _sim([LARGE, SMALL]), lanes, learn_chunk=learn_chunk)
    start = trainer.init(trainer.initial_params(seeds), lane_keys(seeds))
    return (lambda: trainer.train(start, 2).params), start


# A lane updated in a chunk of another size runs other XLA kernels, so its float32 weights move in
# the last bits: measured 6.0e-8 between chunks of two and every lane at once, 4.7e-10 between a
# lane in a chunk and the lane alone, after two updates of these five lanes (float64: 4.3e-19 and
# 5.6e-17). The bound leaves room for other machines' kernels, far below an update's size (~1e-3).
CHUNK_ATOL = 1e-6


def test_the_update_in_chunks_of_lanes_is_the_update_of_every_lane_at_once() -> None:
    # Five lanes in chunks of two: two full chunks and a remainder of one.
    lanes, seeds = np.array([0, 1, 1, 0, 1]), np.array([0, 1, 2, 3, 4])
    train_chunked, _ = _trainer(2, lanes, seeds)
    chunked = train_chunked()
    for x, y in zip(jax.tree.leaves(chunked), jax.tree.leaves(train_chunked()), strict=True):
        np.testing.assert_array_equal(x, y)  # the same chunk, the same bits
    at_once = _trainer(None, lanes, seeds)[0]()
    alone = _trainer(None, lanes[2:3], seeds[2:3])[0]()
    gap = max(
        float(jnp.max(jnp.abs(x - y)))
        for x, y in zip(jax.tree.leaves(chunked), jax.tree.leaves(at_once), strict=True)
    )
    lane_gap = max(
        float(jnp.max(jnp.abs(x[2] - y[0])))
        for x, y in zip(jax.tree.leaves(chunked), jax.tree.leaves(alone), strict=True)
    )
    assert gap <= CHUNK_ATOL and lane_gap <= CHUNK_ATOL, (gap, lane_gap)
    # A batch no larger than the chunk is the unchunked program: the same bits.
    for x, y in zip(jax.tree.leaves(_trainer(5, lanes, seeds)[0]()), jax.tree.leaves(at_once), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("chunk", [0, -3, True, 2.5])
def test_a_bad_learn_chunk_is_refused_in_one_line(chunk: object) -> None:
    config = PPOConfig(hidden=(4,), n_steps=8, batch_size=4, n_epochs=1)
    with pytest.raises(MorphcompError, match="learn_chunk must be a positive integer"):
        make_train(config, _sim([SMALL]), np.array([0]), learn_chunk=chunk)  # type: ignore[arg-type]
