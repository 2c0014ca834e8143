"""Both backends learn: trained weights move, and the trained policy beats the untrained one.

EvoGym's locomotion tasks show no reliable gain in a few thousand steps (measured: on Walker-v0 a
4,096-step SB3 run and a 2,048-step fast run end above or below the untrained policy depending on
the seed), so both tests use a shape task, where the best policy is to expand every actuator and
the gain shows within 2,048 steps: EvoGym's own AreaMaximizer-v0 for SB3, and for the fast backend
its analogue on the batched simulator (Walker-v0's world and physics, rewarded for spreading the
body's points). Each margin is about half the smallest gain measured over several seeds.
"""

from __future__ import annotations

import dataclasses
import shutil

import evogym.envs  # noqa: F401  (registers the EvoGym ids)
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from morphcomp.bodies.body import Body
from morphcomp.evaluation import evaluate_run
from morphcomp.evaluation.replay import load_policy
from morphcomp.sim.env import BatchedTask, EnvState
from morphcomp.training import ControllerSpec, train
from morphcomp.training.ppo_jax import PPOConfig, lane_keys, make_train
from morphcomp.training.run_folder import load_run
from tests.run_folders import replace_sb3_weights

BODY = "33/34"


def test_sb3_ppo_learns_to_grow_a_body_in_evogym(tmp_path) -> None:
    body, hidden, seed = Body.from_text(BODY), (16, 16), 0
    result = train(
        body=body, task="AreaMaximizer-v0", out_dir=tmp_path / "run", preset="sane", hidden=hidden,
        timesteps=2048, seed=seed, overrides={"learning_rate": 3e-3}, progress=False,
    )  # fmt: skip
    # SB3 draws a policy's initial weights from the seed alone (PPO seeds torch right before it
    # builds the policy), so this is the run's policy before its first update (checked: a run with
    # learning_rate 1e-30 ends within 2e-29 of it).
    env = gym.wrappers.RescaleAction(gym.make("AreaMaximizer-v0", body=body.grid.astype(float)), -1.0, 1.0)
    untrained = PPO(
        "MlpPolicy",
        env,
        seed=seed,
        device="cpu",
        policy_kwargs=ControllerSpec(hidden=hidden).policy_kwargs("ppo"),
    )
    env.close()
    trained = load_policy(tmp_path / "run", load_run(tmp_path / "run"), "final")
    for before, after in zip(untrained.policy.parameters(), trained.parameters(), strict=True):
        assert float(torch.max(torch.abs(after.detach() - before.detach()))) > 1e-3
    # The untrained weights in a copy of the run, evaluated as the run's own final evaluation was.
    shutil.copytree(tmp_path / "run", tmp_path / "untrained")
    replace_sb3_weights(tmp_path / "untrained" / "policy_final.zip", untrained.policy.state_dict())
    [untrained_return] = evaluate_run(tmp_path / "untrained", which="final")
    # Measured over seeds 0-4: untrained 0.029 each, trained 0.066-0.086, gains 0.037-0.057 (seed 0:
    # 0.053); expanding every actuator fully from the start returns 0.104.
    assert result.final_return > untrained_return + 0.02


def _spread(state: EnvState) -> jax.Array:
    """The mean squared distance of the body's points from their centroid (m²)."""
    pos, mask = state.phys.pos, state.params.body.point_mask
    n = state.params.n_points.astype(pos.dtype)
    centre = jnp.sum(jnp.where(mask[:, None], pos, 0.0), axis=0) / n
    return jnp.sum(jnp.where(mask, jnp.sum((pos - centre) ** 2, axis=-1), 0.0)) / n


class GrowTask(BatchedTask):
    """Walker-v0's world, physics and observations; each step is rewarded for how much it spread
    the body (as AreaMaximizer-v0 rewards the growth of its area)."""

    def step(self, state: EnvState, action: jax.Array) -> tuple:
        new, obs, _, done, info = super().step(state, action)
        return new, obs, 100.0 * (_spread(new) - _spread(state)), done, info


# The small body pads the large one's arrays, so a padded lane is among those checked.
FAST_BODIES = (BODY, "34")
FAST_CONFIG = PPOConfig(hidden=(16, 16), n_steps=128, batch_size=32, n_epochs=4, learning_rate=1e-2)
FAST_UPDATES = 16  # 2,048 steps per lane
# Lane 2 has a seed of its own, so that a lane reading another lane's key or weights shows.
FAST_LANES = {"body_index": np.array([0, 0, 1]), "seeds": np.array([0, 1, 2])}


def _grow_sim() -> BatchedTask:
    sim = BatchedTask.build("Walker-v0", [Body.from_text(t).grid for t in FAST_BODIES], backend="numba")
    sim = GrowTask(**{field.name: getattr(sim, field.name) for field in dataclasses.fields(sim)})
    return dataclasses.replace(sim, spec=dataclasses.replace(sim.spec, max_steps=128))  # cheap episodes


def _train(sim: BatchedTask, body_index: np.ndarray, seeds: np.ndarray) -> tuple:
    trainer = make_train(FAST_CONFIG, sim, body_index)
    initial = trainer.initial_params(seeds)
    return trainer, initial, trainer.train(trainer.init(initial, lane_keys(seeds)), FAST_UPDATES)


@pytest.fixture(scope="module")
def fast_run() -> tuple:
    sim = _grow_sim()
    return (sim, *_train(sim, **FAST_LANES))


def test_fast_ppo_learns_to_grow_a_body(fast_run) -> None:
    _, trainer, initial, trained = fast_run
    for before, after in zip(jax.tree.leaves(initial), jax.tree.leaves(trained.params), strict=True):
        moved = np.max(np.abs(np.asarray(after) - np.asarray(before)).reshape(len(after), -1), axis=1)
        assert np.all(moved > 1e-3)
    keys = jnp.stack([jax.random.key(0)[None]] * len(FAST_LANES["seeds"]))
    untrained_return = np.asarray(trainer.evaluate(initial, keys))[:, 0]
    trained_return = np.asarray(trainer.evaluate(trained.params, keys))[:, 0]
    # Measured over seeds 0-5 of each body: untrained 0.089-0.092 (33/34) and 0.062-0.063 (34),
    # gains 0.106-0.216 (these lanes: 0.164, 0.216, 0.147); expanding every actuator fully from
    # the start returns 0.34 and 0.25.
    assert np.all(trained_return > untrained_return + 0.05), (untrained_return, trained_return)


def test_a_lane_trains_bit_for_bit_as_it_would_without_the_other_lanes(fast_run) -> None:
    sim, _, _, batch = fast_run
    lane = 2
    body, seed = FAST_LANES["body_index"][lane], FAST_LANES["seeds"][lane]
    # "Alone" is the lane twice. A batch of one lane compiles to other code, whose last bits differ
    # (measured in float64: 2e-16 after one update), and this learning amplifies them (2e-8 after
    # two updates, 2e-3 after three); batches of two or more lanes measured bit-identical per lane,
    # whatever the other lanes and the lane's place. The same simulator keeps the padding.
    _, _, alone = _train(sim, np.array([body, body]), np.array([seed, seed]))
    for ours, theirs in zip(
        jax.tree.leaves((batch.params, batch.opt_state)),
        jax.tree.leaves((alone.params, alone.opt_state)),
        strict=True,
    ):
        for copy in (0, 1):
            np.testing.assert_array_equal(np.asarray(ours)[lane], np.asarray(theirs)[copy])
