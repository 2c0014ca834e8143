"""Synthetic batch checkpoints, saved and loaded as a two-lane batch of 8-wide controllers would be:
the checkpoint tests' and the hostile-folder and fuzz tests' shared fixture."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from morphcomp.training.batch_checkpoint import (
    Checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import EvalPoint, RunRecord

# The identity and update count of the synthetic two-lane batch.
UPDATES = 5
IDENTITY = {"task": "Walker-v0", "lanes": [["abc", 0], ["abc", 1]]}


def save_synthetic(path: Path, states: dict, lanes: list, identity: dict = IDENTITY) -> None:
    checkpoint = Checkpoint(
        update=2, next_eval=128, states=states, lanes=lanes,
        clocks={"wall_s": 1.5, "learn_s": 1.0, "eval_s": 0.25}, started_at="2025-01-01T00:00:00+00:00",
    )  # fmt: skip
    save_checkpoint(path, checkpoint, identity=identity, n_updates=UPDATES)


def load_synthetic(path: Path, template: dict) -> Checkpoint | None:
    return load_checkpoint(
        path, identity=IDENTITY, n_updates=UPDATES, template=template, policy_sizes=[(4, 2), (4, 2)],
        hidden=(8,), rescale_actions=True,
    )  # fmt: skip


def synthetic_batch() -> tuple[dict, list[SimpleNamespace]]:
    """Two lanes' states as a small pytree (an RNG key among them) and their bookkeeping: an
    evaluation, episodes, training-log rows with integers, floats, empty cells and a NaN, a best
    policy for one lane, a failure for the other."""
    import jax
    import jax.numpy as jnp

    states = {
        "w": jnp.arange(12, dtype=jnp.float32).reshape(2, 3, 2),
        "key": jax.random.split(jax.random.key(3), 2),
        "t": jnp.array([64, 64]),
    }
    row = {"time/total_timesteps": 32, "rollout/ep_rew_mean": "", "train/explained_variance": float("nan")}
    healthy = RunRecord(episodes=[(32, 0.25, 32, False)], progress=[row, {**row, "rollout/ep_rew_mean": 0.1}])
    healthy.add_evaluation(EvalPoint(timestep=64, returns=(0.5,), lengths=(500,), unstable=0))
    policy = PortablePolicy(
        kernels=(np.ones((4, 8)), np.full((8, 2), 0.5)), biases=(np.zeros(8), np.ones(2)),
        log_std=np.array([-0.1, 0.2]), rescale_actions=True,
    )  # fmt: skip
    lanes = [
        SimpleNamespace(record=healthy, best_policy=policy, error=None, failed_at=None),
        SimpleNamespace(record=RunRecord(progress=[row]), best_policy=None, error="diverged", failed_at=40),
    ]
    return states, lanes
