"""PPO in JAX on the batched simulator: many independent training runs ("lanes") in one program.

A lane is one body, one seed and ``n_envs`` copies of its environment, with its own actor, critic
and Adam state. Every function here is pure and works on one lane; :func:`make_train` vmaps them
over lanes, so one compiled program trains every body of a task (PureJaxRL's pattern: rollouts and
updates built from ``jax.lax.scan``).

The semantics are Stable-Baselines3's ``PPO`` with ``MlpPolicy``, lane by lane:

- separate actor and critic MLPs with the given hidden sizes and tanh; orthogonal initialisation
  with gains sqrt(2) (hidden layers), 0.01 (action mean) and 1 (value), zero biases; a
  state-independent log-std initialised to 0;
- rollouts of ``n_steps`` per env; actions sampled from the Gaussian, clipped to the policy's box
  before the env sees them (the unclipped sample is what is stored and scored); the env resets as
  soon as an episode ends, and a time-limit truncation adds ``gamma * V(final observation)`` to
  the last reward, as SB3 does with ``TimeLimit.truncated``;
- GAE(λ); ``n_epochs`` passes over a fresh permutation of the rollout in minibatches of
  ``batch_size``; per-minibatch advantage normalisation (unbiased std, +1e-8); loss = clipped
  surrogate + ``vf_coef`` · MSE(returns, V) − ``ent_coef`` · entropy; Adam (eps 1e-5) after
  clipping the gradient's global norm to ``max_grad_norm`` (optax; torch adds 1e-6 to the norm
  in its clip coefficient, optax does not).

Bodies of different sizes share one program through padding: observations are zero beyond the
body's own size (the simulator does that), the first layers' rows for padded inputs start at zero,
and padded action dimensions are masked out of the log-probability, the entropy and the
environment. Their gradients are then exactly zero, and so are Adam's updates, so a padded lane
computes the same update as an unpadded run of the same body and seed (``tests``). Random draws
do not depend on the padding: each action dimension's noise comes from its own folded key.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from morphcomp.errors import MorphcompError
from morphcomp.sim import constants as c
from morphcomp.sim.env import BatchedTask, EnvParams, EnvState
from morphcomp.training.ppo_config import LEARN_CHUNK, PPOConfig

_ADAM_EPS = 1e-5  # SB3's ActorCriticPolicy sets Adam's eps to 1e-5
_LOG_2PI = math.log(2 * math.pi)


class Layer(NamedTuple):
    kernel: jax.Array  # (in, out)
    bias: jax.Array  # (out,)


class Params(NamedTuple):
    """One lane's networks, padded to the batch's observation and action sizes."""

    actor: tuple[Layer, ...]
    critic: tuple[Layer, ...]
    log_std: jax.Array  # (act_pad,)


class LaneState(NamedTuple):
    """Everything one lane carries from one update to the next."""

    params: Params
    opt_state: Any
    env: EnvState  # (n_envs,) batched
    obs: jax.Array  # (n_envs, obs_pad)
    episode_return: jax.Array  # (n_envs,) running sums of the current training episodes
    episode_length: jax.Array
    key: jax.Array
    timesteps: jax.Array


class Lane(NamedTuple):
    """What stays fixed for a lane: its body's simulator parameters and true sizes."""

    env_params: EnvParams  # (n_envs,) batched copies of the body's
    act_mask: jax.Array  # (act_pad,) bool
    obs_dim: jax.Array
    act_dim: jax.Array


class RolloutStats(NamedTuple):
    """Per-step facts a driver logs: finished episodes and instabilities, shape (n_steps, n_envs)."""

    episode_done: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    unstable: jax.Array
    finite: jax.Array  # every observation and reward of the step is finite
    overflow: jax.Array  # the JAX physics' contact slots or terrain window overflowed: not exact


class UpdateLog(NamedTuple):
    """What one update logs, as SB3 names it in ``progress.csv`` (``train/<field>``)."""

    policy_gradient_loss: jax.Array
    value_loss: jax.Array
    entropy_loss: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array
    explained_variance: jax.Array


class Rollout(NamedTuple):
    """One rollout of a lane, time-major (n_steps, n_envs, ...), as SB3's RolloutBuffer holds it.

    ``reward`` already includes the time-limit bootstrap; ``done[t]`` says the episode ended at
    step t (SB3's ``episode_starts[t + 1]``); ``last_value`` is V of the observation after the
    rollout.
    """

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    last_value: jax.Array


class LaneFunctions(NamedTuple):
    """The pure functions of one lane (vmap them over lanes).

    Attributes:
        init: ``init(lane, params, key) -> LaneState`` (envs reset, Adam state zero).
        rollout: ``rollout(lane, state) -> (state, Rollout, RolloutStats)``: ``n_steps`` env steps.
        learn: ``learn(lane, params, opt_state, rollout, orders) -> (params, opt_state, UpdateLog)``.
        sample_orders: ``sample_orders(key) -> (key, orders)``: the next key, and the epochs'
            sample orders for ``learn`` drawn from the other half of it.
        evaluate: ``evaluate(lane, params, keys) -> returns``, one deterministic episode per key.
    """

    init: Callable
    rollout: Callable
    learn: Callable
    sample_orders: Callable
    evaluate: Callable


# ---- networks ---------------------------------------------------------------------------------


def mlp(layers: tuple[Layer, ...], x: jax.Array) -> jax.Array:
    """The forward pass of an actor or critic: tanh hidden layers, a linear output."""
    for layer in layers[:-1]:
        x = jnp.tanh(x @ layer.kernel + layer.bias)
    return x @ layers[-1].kernel + layers[-1].bias


def init_params(
    key: jax.Array,
    *,
    obs_dim: int,
    act_dim: int,
    obs_pad: int,
    act_pad: int,
    hidden: tuple[int, ...],
    dtype: Any,
) -> Params:
    """SB3's initialisation at the body's true sizes, then zero-padded to ``obs_pad``/``act_pad``.

    Drawn at the true sizes so that the padding changes no weight (an orthogonal matrix of another
    shape would be another draw).
    """
    orthogonal = jax.nn.initializers.orthogonal
    actor_key, critic_key = jax.random.split(key)

    def network(key: jax.Array, out_dim: int, out_pad: int, out_gain: float) -> tuple[Layer, ...]:
        widths = [obs_dim, *hidden, out_dim]
        pads = [obs_pad, *hidden, out_pad]
        keys = jax.random.split(key, len(widths) - 1)
        layers = []
        for i in range(len(widths) - 1):
            gain = out_gain if i == len(widths) - 2 else math.sqrt(2)
            kernel = orthogonal(gain)(keys[i], (widths[i], widths[i + 1]), jnp.float64)
            padded = jnp.zeros((pads[i], pads[i + 1]), dtype)
            padded = padded.at[: widths[i], : widths[i + 1]].set(kernel.astype(dtype))
            layers.append(Layer(padded, jnp.zeros(pads[i + 1], dtype)))
        return tuple(layers)

    return Params(
        actor=network(actor_key, act_dim, act_pad, 0.01),
        critic=network(critic_key, 1, 1, 1.0),
        log_std=jnp.zeros(act_pad, dtype),
    )


def _log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array, mask: jax.Array) -> jax.Array:
    z = (action - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * z * z - log_std - 0.5 * _LOG_2PI
    return jnp.sum(jnp.where(mask, per_dim, 0.0), axis=-1)


def _entropy(log_std: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(mask, 0.5 + 0.5 * _LOG_2PI + log_std, 0.0))


def policy_bounds(config: PPOConfig) -> tuple[float, float]:
    """The box the policy acts in (SB3 clips its actions to it)."""
    return (-1.0, 1.0) if config.rescale_actions else (c.ACTION_LOW, c.ACTION_HIGH)


def to_env_action(config: PPOConfig, action: jax.Array) -> jax.Array:
    """Clip to the policy's box, then map onto EvoGym's [0.6, 1.6] (gymnasium's RescaleAction)."""
    low, high = policy_bounds(config)
    action = jnp.clip(action, low, high)
    if config.rescale_actions:
        action = c.ACTION_LOW + (c.ACTION_HIGH - c.ACTION_LOW) * ((action + 1.0) / 2.0)
    return action.astype(jnp.float64)


def make_optimiser(config: PPOConfig) -> optax.GradientTransformation:
    """Adam after a global-norm gradient clip, as SB3's PPO."""
    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate, eps=_ADAM_EPS)
    )


# ---- one lane ---------------------------------------------------------------------------------


def _env_step(
    config: PPOConfig, sim: BatchedTask, lane: Lane, env: EnvState, action: jax.Array, key: jax.Array
) -> tuple:
    """Steps every env of the lane; finished ones reset at once (SB3's VecEnv) and report the
    value-bootstrapping observation of a truncation."""
    stepped, obs, reward, done, info = jax.vmap(sim.step)(env, to_env_action(config, action))
    fresh, fresh_obs = jax.vmap(sim.reset)(jax.random.split(key, config.n_envs), lane.env_params)
    env = jax.tree.map(
        lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), fresh, stepped
    )
    next_obs = jnp.where(done[:, None], fresh_obs, obs)
    return env, next_obs, obs, reward, done, info


def _sample_orders(config: PPOConfig, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The lane's next key, and the sample orders of an update's epochs (see ``learn``)."""
    key, learn_key = jax.random.split(key)
    orders = jax.vmap(lambda k: jax.random.permutation(k, config.rollout_size))(
        jax.random.split(learn_key, config.n_epochs)
    )
    return key, orders


def _gae(
    config: PPOConfig, values: jax.Array, rewards: jax.Array, dones: jax.Array, last_value: jax.Array
) -> tuple:
    """Generalised advantage estimates and the returns they give, as SB3's rollout buffer computes them."""

    def backward(carry: tuple, step: tuple) -> tuple:
        advantage, next_value = carry
        value, reward, done = step
        not_done = 1.0 - done
        delta = reward + config.gamma * next_value * not_done - value
        advantage = delta + config.gamma * config.gae_lambda * not_done * advantage
        return (advantage, value), advantage

    _, advantages = jax.lax.scan(
        backward, (jnp.zeros_like(last_value), last_value), (values, rewards, dones), reverse=True
    )
    return advantages, advantages + values


def _ppo_loss(
    config: PPOConfig, params: Params, act_mask: jax.Array, batch: tuple
) -> tuple[jax.Array, jax.Array]:
    """SB3's PPO loss of one minibatch, and its diagnostics (the training log's losses, KL, clipping)."""
    dtype = jnp.dtype(config.dtype)
    obs, action, old_log_prob, advantage, returns = batch
    if config.batch_size > 1:  # SB3 skips the normalisation of a single sample
        advantage = (advantage - advantage.mean()) / (jnp.std(advantage, ddof=1) + 1e-8)
    mean = mlp(params.actor, obs)
    value = mlp(params.critic, obs)[:, 0]
    log_ratio = _log_prob(mean, params.log_std, action, act_mask) - old_log_prob
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1 - config.clip_range, 1 + config.clip_range)
    policy_loss = -jnp.mean(jnp.minimum(advantage * ratio, advantage * clipped))
    value_loss = jnp.mean((returns - value) ** 2)
    entropy_loss = -_entropy(params.log_std, act_mask)
    loss = policy_loss + config.ent_coef * entropy_loss + config.vf_coef * value_loss
    # SB3's diagnostics, for the training log only: no gradient flows through them.
    approx_kl = jax.lax.stop_gradient(jnp.mean((ratio - 1) - log_ratio))
    clip_fraction = jax.lax.stop_gradient(jnp.mean(jnp.abs(ratio - 1) > config.clip_range))
    return loss, jnp.stack([policy_loss, value_loss, entropy_loss, approx_kl, clip_fraction.astype(dtype)])


def _lane_evaluate(config: PPOConfig, sim: BatchedTask) -> Callable:
    """A lane's ``evaluate(lane, params, keys)`` (see :class:`LaneFunctions`)."""
    dtype = jnp.dtype(config.dtype)

    def evaluate(lane: Lane, params: Params, keys: jax.Array) -> jax.Array:
        """Returns of deterministic full episodes (every reward, the last one included), in the
        networks' dtype, all lanes vectorised: a quick look at learning. A run's fitness is made by
        :mod:`morphcomp.training.fast` instead (the saved policy's float64 forward pass,
        one lane at a time), which ``morphcomp evaluate`` reproduces bit for bit."""
        env_params = jax.tree.map(lambda x: x[0], lane.env_params)

        def episode(key: jax.Array) -> jax.Array:
            env, obs = sim.reset(key, env_params)

            def step(carry: tuple, _: None) -> tuple:
                env, obs, total, done = carry
                action = to_env_action(config, mlp(params.actor, obs.astype(dtype)))
                env, obs, reward, finished, _ = sim.step(env, action)
                return (env, obs, total + jnp.where(done, 0.0, reward), done | finished), None

            start = (env, obs, jnp.zeros((), jnp.float64), jnp.zeros((), bool))
            (_, _, total, _), _ = jax.lax.scan(step, start, None, sim.spec.max_steps)
            return total

        return jax.vmap(episode)(keys)

    return evaluate


def _lane_init(config: PPOConfig, sim: BatchedTask, optimiser: Any) -> Callable:
    """A lane's ``init(lane, params, key)``: its first state (see :class:`LaneFunctions`)."""
    n_envs = config.n_envs

    def init(lane: Lane, params: Params, key: jax.Array) -> LaneState:
        env_key, key = jax.random.split(key)
        env, obs = jax.vmap(sim.reset)(jax.random.split(env_key, n_envs), lane.env_params)
        zeros = jnp.zeros(n_envs, jnp.float64)
        return LaneState(
            params=params,
            opt_state=optimiser.init(params),
            env=env,
            obs=obs,
            episode_return=zeros,
            episode_length=jnp.zeros(n_envs, jnp.int32),
            key=key,
            timesteps=jnp.zeros((), jnp.int64),
        )

    return init


def make_lane_functions(config: PPOConfig, sim: BatchedTask) -> LaneFunctions:
    """The pure per-lane functions (see :class:`LaneFunctions`)."""
    optimiser = make_optimiser(config)
    n_envs, n_steps = config.n_envs, config.n_steps
    n_minibatches = config.rollout_size // config.batch_size
    dtype = jnp.dtype(config.dtype)

    def rollout_step(lane: Lane, carry: LaneState, _: None) -> tuple[LaneState, tuple]:
        params = carry.params
        key, noise_key, reset_key = jax.random.split(carry.key, 3)
        obs = carry.obs.astype(dtype)
        mean = mlp(params.actor, obs)
        value = mlp(params.critic, obs)[:, 0]
        dims = jnp.arange(mean.shape[-1])
        noise = jax.vmap(lambda d: jax.random.normal(jax.random.fold_in(noise_key, d), (n_envs,), dtype))(
            dims
        ).T
        action = mean + jnp.exp(params.log_std) * noise
        log_prob = _log_prob(mean, params.log_std, action, lane.act_mask)
        env, next_obs, final_obs, reward, done, info = _env_step(
            config, sim, lane, carry.env, action, reset_key
        )
        truncated = info["truncated"]
        final_value = mlp(params.critic, final_obs.astype(dtype))[:, 0]
        train_reward = reward.astype(dtype) + jnp.where(truncated, config.gamma * final_value, 0.0)
        finite = jnp.all(jnp.isfinite(final_obs), axis=-1) & jnp.isfinite(reward)
        episode_return = carry.episode_return + reward
        episode_length = carry.episode_length + 1
        stats = RolloutStats(done, episode_return, episode_length, info["unstable"], finite, info["overflow"])
        new = carry._replace(
            env=env,
            obs=next_obs,
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_length=jnp.where(done, 0, episode_length),
            key=key,
            timesteps=carry.timesteps + n_envs,
        )
        sample = (obs, action, log_prob, value, train_reward, done.astype(dtype))
        return new, (sample, stats)

    grad_fn = jax.grad(functools.partial(_ppo_loss, config), has_aux=True)

    def rollout(lane: Lane, state: LaneState) -> tuple[LaneState, Rollout, RolloutStats]:
        state, (samples, stats) = jax.lax.scan(lambda s, x: rollout_step(lane, s, x), state, None, n_steps)
        last_value = mlp(state.params.critic, state.obs.astype(dtype))[:, 0]
        return state, Rollout(*samples, last_value=last_value), stats

    def learn(lane: Lane, params: Params, opt_state: Any, data: Rollout, orders: jax.Array) -> tuple:
        """SB3's ``PPO.train`` on one rollout: ``(params, opt_state, UpdateLog)``.

        ``orders`` (n_epochs, n_steps * n_envs) are the sample orders of the epochs, over samples
        flattened env-major as SB3's buffer does (``swap_and_flatten``); consecutive
        ``batch_size`` entries form a minibatch.
        """
        advantages, returns = _gae(config, data.value, data.reward, data.done, data.last_value)
        flat = jax.tree.map(
            lambda x: x.swapaxes(0, 1).reshape(config.rollout_size, *x.shape[2:]),
            (data.obs, data.action, data.log_prob, advantages, returns),
        )

        def epoch(carry: tuple, order: jax.Array) -> tuple:
            order = order.reshape(n_minibatches, config.batch_size)

            def minibatch(carry: tuple, indices: jax.Array) -> tuple:
                params, opt_state = carry
                grads, losses = grad_fn(params, lane.act_mask, jax.tree.map(lambda x: x[indices], flat))
                updates, opt_state = optimiser.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), losses

            return jax.lax.scan(minibatch, carry, order)

        (params, opt_state), losses = jax.lax.scan(epoch, (params, opt_state), orders)
        # As SB3 logs them: the means over every minibatch of every epoch (approx-KL: of the last
        # epoch, as SB3 starts its list anew each epoch), and how much of the returns' variance
        # the rollout's values explain (NaN for returns without variance).
        policy_loss, value_loss, entropy_loss, _, clip_fraction = losses.mean(axis=(0, 1))
        explained = 1 - jnp.var(returns - data.value) / jnp.var(returns)
        log = UpdateLog(
            policy_gradient_loss=policy_loss,
            value_loss=value_loss,
            entropy_loss=entropy_loss,
            approx_kl=losses[-1, :, 3].mean(),
            clip_fraction=clip_fraction,
            explained_variance=jnp.where(jnp.var(returns) == 0, jnp.nan, explained),
        )
        return params, opt_state, log

    return LaneFunctions(
        init=_lane_init(config, sim, optimiser),
        rollout=rollout,
        learn=learn,
        sample_orders=functools.partial(_sample_orders, config),
        evaluate=_lane_evaluate(config, sim),
    )


@dataclass(frozen=True)
class Trainer:
    """The vmapped, jitted programs for a batch of lanes (see :func:`make_train`).

    Attributes:
        lanes: the fixed per-lane inputs, stacked.
        init: ``init(params, keys) -> states``.
        update: one rollout and update of every lane: ``update(states) -> (states, stats, log)``.
        train: ``train(states, n_updates) -> states``: ``n_updates`` updates in one ``lax.scan``.
        evaluate: ``evaluate(params, keys) -> returns`` of shape (lanes, episodes).
    """

    config: PPOConfig
    sim: BatchedTask
    lanes: Lane
    init: Callable
    update: Callable
    train: Callable
    evaluate: Callable

    def initial_params(self, seeds: np.ndarray) -> Params:
        """Each lane's networks, drawn from its own seed at its body's true sizes, stacked."""
        obs_pad, act_pad = self.sim.obs_size, self.sim.padding.actuators
        per_lane = [
            init_params(
                _init_key(int(seed)),
                obs_dim=int(obs_dim),
                act_dim=int(act_dim),
                obs_pad=obs_pad,
                act_pad=act_pad,
                hidden=self.config.hidden,
                dtype=jnp.dtype(self.config.dtype),
            )
            for seed, obs_dim, act_dim in zip(seeds, self.lanes.obs_dim, self.lanes.act_dim, strict=True)
        ]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *per_lane)


def _init_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), 0)


def lane_keys(seeds: np.ndarray) -> jax.Array:
    """Each lane's stream for rollouts and minibatches (independent of its initialisation key)."""
    return jnp.stack([jax.random.fold_in(jax.random.key(int(seed)), 1) for seed in seeds])


def over_lanes(fn: Callable, chunk: int | None) -> Callable:
    """``fn`` of one lane, over the leading lane axis of all its arguments: every lane at once
    (``jax.vmap``) when ``chunk`` is None or at least the number of lanes, else ``chunk`` lanes at
    a time, one chunk after another (``jax.lax.map`` with ``batch_size``; a last, smaller chunk
    takes the rest). A batch of at most ``chunk`` lanes is thus the very program it was before
    chunking existed, to the last bit."""
    vmapped = jax.vmap(fn)
    if chunk is None:
        return vmapped

    def chunked(*args: Any) -> Any:
        if jax.tree.leaves(args)[0].shape[0] <= chunk:
            return vmapped(*args)
        return jax.lax.map(lambda lane_args: fn(*lane_args), args, batch_size=chunk)

    return chunked


def make_train(
    config: PPOConfig, sim: BatchedTask, body_index: np.ndarray, *, learn_chunk: int | None = LEARN_CHUNK
) -> Trainer:
    """Vmapped PPO over lanes; lane i trains body ``body_index[i]`` of ``sim``.

    Every lane's rollout runs at once, so that each env step reaches the simulator as one batch;
    the update (``learn``) runs over ``learn_chunk`` lanes at a time.

    Args:
        config: the hyperparameters shared by every lane.
        sim: the task and the batch's bodies.
        body_index: which body each lane trains (lanes may share a body, e.g. several seeds).
        learn_chunk: lanes whose update runs at once (None: all). A lane's Adam steps move its
            parameters, gradients and moments at every minibatch; with every lane at once that is
            far more than the cache holds, a chunk's fits (see ``ppo_config.LEARN_CHUNK``). The chunk
            changes the last bits of the weights (XLA compiles other kernels for another batch
            size), never what is computed; the same chunk gives the same bits.
    """
    if learn_chunk is not None and (
        isinstance(learn_chunk, bool) or not isinstance(learn_chunk, int) or learn_chunk < 1
    ):
        raise MorphcompError(
            f"learn_chunk must be a positive integer, or None for every lane at once, got {learn_chunk!r}"
        )
    body_index = np.asarray(body_index, dtype=np.int64)
    env_params = jax.tree.map(lambda x: jnp.repeat(x[body_index][:, None], config.n_envs, axis=1), sim.params)
    act_dims = np.asarray(sim.act_dims)[body_index]
    act_pad = sim.padding.actuators
    lanes = Lane(
        env_params=env_params,
        act_mask=jnp.asarray(np.arange(act_pad)[None, :] < act_dims[:, None]),
        obs_dim=jnp.asarray(np.asarray(sim.obs_dims)[body_index]),
        act_dim=jnp.asarray(act_dims),
    )
    functions = make_lane_functions(config, sim)
    rollout = jax.vmap(functions.rollout)
    learn = over_lanes(functions.learn, learn_chunk)
    sample_orders = jax.vmap(functions.sample_orders)
    evaluate = jax.vmap(functions.evaluate)

    def update(lanes: Lane, states: LaneState) -> tuple[LaneState, RolloutStats, UpdateLog]:
        states, data, stats = rollout(lanes, states)
        key, orders = sample_orders(states.key)
        params, opt_state, log = learn(lanes, states.params, states.opt_state, data, orders)
        return states._replace(params=params, opt_state=opt_state, key=key), stats, log

    def train(states: LaneState, n_updates: int) -> LaneState:
        def body(states: LaneState, _: None) -> tuple[LaneState, None]:
            return update(lanes, states)[0], None

        return jax.lax.scan(body, states, None, n_updates)[0]

    return Trainer(
        config=config,
        sim=sim,
        lanes=lanes,
        init=jax.jit(lambda params, keys: jax.vmap(functions.init)(lanes, params, keys)),
        update=jax.jit(lambda states: update(lanes, states)),
        train=jax.jit(train, static_argnums=1),
        evaluate=jax.jit(lambda params, keys: evaluate(lanes, params, keys)),
    )
