"""The hyperparameters the fast backend's PPO honours, checked without importing JAX.

:class:`PPOConfig` is read from a resolved ``ppo`` preset (:meth:`PPOConfig.from_train_config`);
a study validates its spec with it, and :mod:`morphcomp.training.ppo_jax` trains with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from morphcomp import limits
from morphcomp.errors import MorphcompError
from morphcomp.training.presets import TrainConfig

#: Lanes of a batch whose PPO update runs at once, by default (``ppo_jax.make_train``'s
#: ``learn_chunk``): the fastest of the measured sweep ``benchmarks/ppo_bound.py --learn-chunks``
#: (benchmarks/RESULTS.md, issue 27). It fixes the weights' last bits, so it is not tuned per machine.
LEARN_CHUNK = 3


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """The hyperparameters of SB3's PPO that this implementation honours.

    Args:
        hidden: hidden sizes of the actor and of the critic.
        n_envs: environments per lane (SB3's ``n_envs``).
        n_steps: steps per environment per rollout.
        batch_size: minibatch size; ``n_steps * n_envs`` must be a multiple of it.
        n_epochs: passes over each rollout.
        learning_rate: Adam's step size (constant).
        gamma: discount.
        gae_lambda: GAE's λ.
        clip_range: PPO's ratio clip.
        ent_coef: entropy coefficient.
        vf_coef: value loss coefficient.
        max_grad_norm: global gradient-norm clip.
        rescale_actions: the policy acts in [-1, 1], mapped linearly onto EvoGym's [0.6, 1.6];
            else it acts in [0.6, 1.6] directly.
        dtype: the networks' floating-point type, a NumPy dtype or its name (SB3 uses float32).
    """

    hidden: tuple[int, ...]
    n_envs: int = 1
    n_steps: int = 128
    batch_size: int = 32
    n_epochs: int = 4
    learning_rate: float = 2.5e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.1
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    rescale_actions: bool = True
    dtype: Any = "float32"

    def __post_init__(self) -> None:
        for name in ("n_envs", "n_steps", "batch_size", "n_epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise MorphcompError(f"{name} must be a positive integer, got {value!r}")
        limits.ENVS.check(self.n_envs, "n_envs")
        limits.ROLLOUT.check(self.rollout_size, "n_steps × n_envs")
        if self.rollout_size % self.batch_size:
            raise MorphcompError(
                f"n_steps * n_envs = {self.rollout_size} is not a multiple of batch_size "
                f"{self.batch_size}: the fast backend needs whole minibatches; change batch_size"
            )

    @property
    def rollout_size(self) -> int:
        """Samples per rollout and lane."""
        return self.n_steps * self.n_envs

    @classmethod
    def from_train_config(cls, config: TrainConfig, *, hidden: tuple[int, ...], n_envs: int = 1) -> PPOConfig:
        """The fast backend's equivalent of a resolved ``ppo`` preset.

        Raises:
            MorphcompError: the preset is not PPO, or sets an SB3 option the fast backend lacks.
        """
        if config.algo != "ppo":
            raise MorphcompError(f"the fast backend trains PPO only, got {config.algo!r}: use --algo ppo")
        known = {
            "n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "gae_lambda",
            "clip_range", "ent_coef", "vf_coef", "max_grad_norm",
        }  # fmt: skip
        unknown = sorted(set(config.hyperparameters) - known)
        if unknown:
            raise MorphcompError(
                f"the fast backend does not implement PPO option(s) {', '.join(unknown)}; "
                "drop them or use --backend evogym"
            )
        values = {key: config.hyperparameters[key] for key in known if key in config.hyperparameters}
        for key in ("learning_rate", "clip_range"):
            if not isinstance(values.get(key, 0.0), int | float):
                raise MorphcompError(f"the fast backend needs a constant {key}, got {values[key]!r}")
        return cls(
            hidden=tuple(hidden), n_envs=n_envs, rescale_actions=config.settings.rescale_actions, **values
        )
