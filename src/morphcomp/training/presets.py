"""Training presets: the paper's PPO table, a corrected ``sane`` variant, and SAC/TD3/DDPG defaults.

A preset is the algorithm's Stable-Baselines3 hyperparameters plus the run settings
(:class:`RunSettings`): the training budget, the evaluation schedule and whether actions are
rescaled. ``--set key=value`` overrides either.

- ``ppo/paper`` is exactly the paper's table (EvoGym's v2 PPO example): lr 2.5e-4, n_steps 128,
  batch_size 4, n_epochs 4, gamma 0.99, ent_coef 0.01, vf_coef 0.5, clip_range 0.1,
  max_grad_norm 0.5, 1e6 timesteps, 1 env, an evaluation of 1 episode every 1e5 steps.
  gae_lambda is not in the table; it is 0.95, EvoGym's and SB3's default.
- ``ppo/sane`` changes two things. ``batch_size`` 32: in SB3 it is the minibatch *size*, and EvoGym
  v1's ``--num-mini-batch 4`` meant 4 minibatches of a 128-step rollout, i.e. 32 samples (batch 4
  makes 128 Adam steps per 128 env steps and halves throughput). And actions are rescaled from
  [-1, 1] to EvoGym's [0.6, 1.6]: SB3's Gaussian starts around 0 with std 1, which EvoGym's
  [0.6, 1.6] box clips to 0.6 (full contraction) on most early steps.
- ``sac`` and ``td3`` use SB3's defaults with the paper's budget and evaluation schedule; TD3 adds
  Gaussian exploration noise (std 0.1 of the half-range), which SB3 leaves off by default. Both
  squash actions into the box themselves, so ``sane`` only adds the (equivalent) rescaling and keeps
  SB3's batch size of 256. The replay buffer is capped at the run's timesteps.
- ``ddpg`` (the paper's other future-work algorithm) is TD3 without its three additions: one
  critic, no delayed policy updates, no target-policy smoothing. SB3's DDPG is its TD3 class with
  those switched off, so it takes SB3's defaults (the same as TD3's: lr 1e-3, batch 256) and, like
  TD3, Gaussian exploration noise of std 0.1 of the half-range, which SB3 again leaves off.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from morphcomp import limits
from morphcomp.errors import MorphcompError

ALGOS = ("ppo", "sac", "td3", "ddpg")
PRESETS = ("paper", "sane")
HELD_OUT = "held-out"
BEST_EVAL = "best-eval"
FITNESS_PROTOCOLS = (HELD_OUT, BEST_EVAL)
"""How a run's fitness is measured (docs/controllers.md, "Fitness"): ``held-out``, the selected
policy's mean return on evaluation episodes whose seeds did not select it; ``best-eval``, the best
evaluation's own mean return (EvoGym's and the paper's protocol)."""
LEGACY_FITNESS_PROTOCOL = BEST_EVAL
"""The protocol of a run or study recorded before protocols existed."""
GOAL_TASK_EPISODES = 10
"""Selection and held-out episodes by default on a task that draws random goals: one episode is one
goal sequence, which a policy can learn by heart."""
MAX_TIMESTEPS = 1_000_000_000
"""The largest training budget: at EvoGym's few thousand steps per second, 1e9 steps is already
days of training, and a budget such as 1e99 would never end."""


@dataclass(frozen=True, kw_only=True)
class RunSettings:
    """What a preset sets besides the algorithm's own hyperparameters.

    Args:
        timesteps: training budget in env steps.
        eval_interval: evaluate the deterministic policy every this many env steps (and at the end).
        eval_episodes: episodes per evaluation, which selects the best policy; None is the task's
            default (:func:`for_task`).
        heldout_episodes: ``held-out`` protocol: episodes of the selected policy whose mean return is
            the fitness, on seeds no evaluation used; None is the task's default.
        fitness_protocol: ``held-out`` (the default) or ``best-eval`` (:data:`FITNESS_PROTOCOLS`).
        log_interval: SB3's log interval (PPO: rollouts; SAC/TD3: episodes) for progress.csv.
        rescale_actions: the policy acts in [-1, 1], mapped linearly onto EvoGym's [0.6, 1.6].
        action_noise_std: TD3's and DDPG's Gaussian exploration noise, as a fraction of the action
            half-range.
    """

    timesteps: int = 1_000_000
    eval_interval: int = 100_000
    eval_episodes: int | None = None
    heldout_episodes: int | None = None
    fitness_protocol: str = HELD_OUT
    log_interval: int = 50
    rescale_actions: bool = False
    action_noise_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("timesteps", "eval_interval", "eval_episodes", "heldout_episodes", "log_interval"):
            value = getattr(self, name)
            if value is None and name.endswith("_episodes"):
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise MorphcompError(f"{name} must be a whole number of at least 1, got {value!r}")
        for name in ("eval_episodes", "heldout_episodes"):
            if getattr(self, name) is not None:
                limits.EPISODES.check(getattr(self, name), name)
        if self.fitness_protocol not in FITNESS_PROTOCOLS:
            raise MorphcompError(
                f"fitness_protocol must be one of {', '.join(FITNESS_PROTOCOLS)}, got {self.fitness_protocol!r}"
            )
        if self.timesteps > MAX_TIMESTEPS:
            raise MorphcompError(
                f"timesteps must be at most {MAX_TIMESTEPS:,} (1e9), got {limits.shown_count(self.timesteps)}: "
                "a run that long would not finish; give a smaller budget"
            )
        if not math.isfinite(self.action_noise_std) or self.action_noise_std < 0:
            raise MorphcompError(f"action_noise_std must be >= 0, got {self.action_noise_std}")


_PPO_PAPER = {
    "learning_rate": 2.5e-4,
    "n_steps": 128,
    "batch_size": 4,
    "n_epochs": 4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "clip_range": 0.1,
    "max_grad_norm": 0.5,
}
_SAC = {
    "learning_rate": 3e-4,
    "buffer_size": 1_000_000,
    "learning_starts": 100,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "ent_coef": "auto",
}
_TD3 = {
    "learning_rate": 1e-3,
    "buffer_size": 1_000_000,
    "learning_starts": 100,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_delay": 2,
    "target_policy_noise": 0.2,
    "target_noise_clip": 0.5,
}
# TD3's settings less what TD3 adds to DDPG: SB3's DDPG.__init__ has no policy_delay or
# target-policy noise, and fixes them to DDPG's (1, 0, 0).
_TD3_ONLY = ("policy_delay", "target_policy_noise", "target_noise_clip")
_DDPG = {key: value for key, value in _TD3.items() if key not in _TD3_ONLY}

_TABLE: dict[tuple[str, str], tuple[dict[str, Any], RunSettings]] = {
    ("ppo", "paper"): (_PPO_PAPER, RunSettings()),
    ("ppo", "sane"): ({**_PPO_PAPER, "batch_size": 32}, RunSettings(rescale_actions=True)),
    ("sac", "paper"): (_SAC, RunSettings(log_interval=4)),
    ("sac", "sane"): (_SAC, RunSettings(log_interval=4, rescale_actions=True)),
    ("td3", "paper"): (_TD3, RunSettings(log_interval=4, action_noise_std=0.1)),
    ("td3", "sane"): (_TD3, RunSettings(log_interval=4, action_noise_std=0.1, rescale_actions=True)),
    ("ddpg", "paper"): (_DDPG, RunSettings(log_interval=4, action_noise_std=0.1)),
    ("ddpg", "sane"): (_DDPG, RunSettings(log_interval=4, action_noise_std=0.1, rescale_actions=True)),
}

# The range of each numeric hyperparameter that SB3 would accept and then fail on, or silently train
# nonsense with, once the run has started (a batch of 0, a negative learning rate, gamma above 1).
# Each applies where the value is a number; None (e.g. target_kl) and "auto" (SAC's ent_coef) pass.
_POSITIVE = (lambda v: v > 0, "> 0")
_AT_LEAST_ONE = (lambda v: v >= 1, "at least 1")
_NON_NEGATIVE = (lambda v: v >= 0, ">= 0")
_FRACTION = (lambda v: 0 <= v <= 1, "in [0, 1]")
_RANGES: dict[str, tuple[Callable[[float], bool], str]] = {
    "learning_rate": _POSITIVE,
    "clip_range": _POSITIVE,
    "clip_range_vf": _POSITIVE,
    "max_grad_norm": _POSITIVE,
    "target_kl": _POSITIVE,
    "n_steps": _AT_LEAST_ONE,
    "batch_size": _AT_LEAST_ONE,
    "n_epochs": _AT_LEAST_ONE,
    "buffer_size": _AT_LEAST_ONE,
    "train_freq": _AT_LEAST_ONE,
    "policy_delay": _AT_LEAST_ONE,
    "stats_window_size": _AT_LEAST_ONE,
    "target_update_interval": _AT_LEAST_ONE,
    "ent_coef": _NON_NEGATIVE,
    "vf_coef": _NON_NEGATIVE,
    "learning_starts": _NON_NEGATIVE,
    "target_policy_noise": _NON_NEGATIVE,
    "target_noise_clip": _NON_NEGATIVE,
    "gamma": _FRACTION,
    "gae_lambda": _FRACTION,
    "tau": (lambda v: 0 < v <= 1, "in (0, 1]"),
    # SB3 reads -1 as one gradient step per env step collected.
    "gradient_steps": (lambda v: v >= -1, "at least -1"),
}

# The sizes that allocate memory or time in proportion, bounded (morphcomp.limits).
_UPPER_LIMITS = {
    "n_steps": limits.ROLLOUT,
    "batch_size": limits.ROLLOUT,
    "buffer_size": limits.REPLAY,
    "n_epochs": limits.EPOCHS,
    "gradient_steps": limits.EPOCHS,
    "train_freq": limits.ROLLOUT,
    "learning_starts": limits.REPLAY,
    "stats_window_size": limits.REPLAY,
}

# Constructor arguments that morphcomp sets itself and --set must not change.
_RESERVED = {"policy", "env", "seed", "device", "verbose", "policy_kwargs", "tensorboard_log", "action_noise"}


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """A resolved preset: algorithm, hyperparameters and run settings.

    Args:
        algo: ``ppo``, ``sac``, ``td3`` or ``ddpg``.
        preset: ``paper`` or ``sane``.
        hyperparameters: keyword arguments of the SB3 algorithm's constructor.
        settings: budget, evaluation schedule and action handling.
    """

    algo: str
    preset: str
    hyperparameters: dict[str, Any]
    settings: RunSettings


def algo_class(algo: str) -> type:
    """The Stable-Baselines3 class of ``algo``."""
    import stable_baselines3

    return {
        "ppo": stable_baselines3.PPO,
        "sac": stable_baselines3.SAC,
        "td3": stable_baselines3.TD3,
        "ddpg": stable_baselines3.DDPG,
    }[algo]


def _allowed_hyperparameters(algo: str) -> set[str]:
    import inspect

    parameters = inspect.signature(algo_class(algo).__init__).parameters
    return {name for name in parameters if name != "self" and not name.startswith("_")} - _RESERVED


def parse_value(text: str) -> bool | int | float | str | None:
    """Reads a ``--set`` value: true/false, none, an integer, a float, or else the text itself."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Makes ``value`` the type of the preset's ``default`` where that is a number or a bool
    (an episode count, whose default None means the task's, takes an integer or none)."""
    if key.endswith("_episodes") and value is None:
        return None
    if key.endswith("_episodes") and default is None:
        default = 1
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise MorphcompError(f"--set {key} needs true or false, got {value!r}")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            raise MorphcompError(f"--set {key} needs an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise MorphcompError(f"--set {key} needs a number, got {value!r}")
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_hyperparameter(key: str, value: Any) -> None:
    """Raises MorphcompError for a non-finite number in ``value`` (or its items), or one out of range.

    Torch refuses a learning rate of nan only once the model is built, and takes inf, which fails
    mid-training; every run of a study would fail the same way, so both are refused here.
    """
    items = value if isinstance(value, list | tuple) else [value]
    for item in items:
        if isinstance(item, float) and not math.isfinite(item):
            raise MorphcompError(f"--set {key} needs a finite number, got {item!r}")
    if key in _RANGES and _is_number(value):
        check, wanted = _RANGES[key]
        if not check(value):
            raise MorphcompError(f"--set {key} must be {wanted}, got {value!r}")
    if key in _UPPER_LIMITS and _is_number(value):
        _UPPER_LIMITS[key].check(value, f"--set {key}")


def resolve_config(
    algo: str, preset: str, *, timesteps: int | None = None, overrides: dict[str, object] | None = None
) -> TrainConfig:
    """The preset ``algo``/``preset`` with ``overrides`` applied, or MorphcompError on bad input.

    Args:
        algo: ``ppo``, ``sac``, ``td3`` or ``ddpg``.
        preset: ``paper`` or ``sane``.
        timesteps: the training budget, replacing the preset's.
        overrides: ``{key: value}``: SB3 constructor arguments of ``algo`` or :class:`RunSettings`
            fields; string values are parsed with :func:`parse_value`.
    """
    if algo not in ALGOS:
        raise MorphcompError(f"unknown algorithm {algo!r}: use one of {', '.join(ALGOS)}")
    if preset not in PRESETS:
        raise MorphcompError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
    base, settings = _TABLE[(algo, preset)]
    hyperparameters = dict(base)
    setting_values = dataclasses.asdict(settings)
    allowed = _allowed_hyperparameters(algo)
    for key, raw in (overrides or {}).items():
        value = parse_value(raw) if isinstance(raw, str) else raw
        if key in setting_values:
            setting_values[key] = _coerce(key, value, setting_values[key])
        elif key == "use_sde" and value is not False:
            raise MorphcompError(
                f"--set use_sde={raw} (gSDE exploration) is not supported: every run writes its actor as a "
                "portable .npz policy, which has no state-dependent noise layer; leave use_sde unset"
            )
        elif key in allowed:
            hyperparameters[key] = _coerce(key, value, base[key]) if key in base else value
        else:
            raise MorphcompError(
                f"unknown --set key {key!r} for {algo}: use one of "
                f"{', '.join(sorted(allowed | set(setting_values)))}"
            )
    if timesteps is not None:
        if isinstance(timesteps, bool) or not isinstance(timesteps, int):
            raise MorphcompError(f"timesteps must be an integer, got {timesteps!r}")
        setting_values["timesteps"] = timesteps
    for key, value in hyperparameters.items():
        _check_hyperparameter(key, value)
    resolved = RunSettings(**setting_values)
    if "buffer_size" in hyperparameters and "buffer_size" not in (overrides or {}):
        # A buffer longer than the run is never filled; capping it saves memory on short runs.
        hyperparameters["buffer_size"] = min(int(hyperparameters["buffer_size"]), resolved.timesteps)
    return TrainConfig(algo=algo, preset=preset, hyperparameters=hyperparameters, settings=resolved)


def for_task(config: TrainConfig, task: str) -> TrainConfig:
    """``config`` with its episode counts fixed for ``task``, as a run records them.

    A task that draws random goals (BidirectionalWalker-v0) gets :data:`GOAL_TASK_EPISODES` goal
    sequences to select on and as many held out; the others are deterministic, so one episode each
    plays everything there is (a held-out episode then repeats the selection's exactly). The
    ``best-eval`` protocol keeps the paper's one evaluation episode and plays none held out.
    """
    from morphcomp.tasks import has_random_goals

    settings = config.settings
    if settings.fitness_protocol == BEST_EVAL:
        default = 1
    else:
        default = GOAL_TASK_EPISODES if has_random_goals(task) else 1
    fixed = dataclasses.replace(
        settings,
        eval_episodes=default if settings.eval_episodes is None else settings.eval_episodes,
        heldout_episodes=(
            None if settings.fitness_protocol == BEST_EVAL
            else default if settings.heldout_episodes is None else settings.heldout_episodes
        ),
    )  # fmt: skip
    return dataclasses.replace(config, settings=fixed)
