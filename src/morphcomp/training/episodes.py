"""Playing deterministic episodes of a policy, and reading an SB3 policy without unpickling.

These are the pieces every backend shares and that know nothing of backends:
:class:`FiniteCheck` and :func:`wrap_env` (the wrappers every policy's environment gets),
:func:`run_episode` and :func:`evaluate_policy` (the evaluation protocol: full deterministic
episodes, every reward summed, episode ``k`` reset with ``eval_seed + k``), and
:func:`load_sb3_policy`, which rebuilds a Stable-Baselines3 policy from its architecture and the
weights in its zip. :mod:`morphcomp.evaluation.replay` puts them together for a saved run.
"""

from __future__ import annotations

import io
import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from morphcomp.errors import MorphcompError, first_line
from morphcomp.sim.constants import ACTION_HIGH, ACTION_LOW

SB3_WEIGHTS_ENTRY = "policy.pth"
"""The entry of an SB3 zip that holds the policy's ``state_dict``, the only one morphcomp reads."""
# A 256x256 actor and critic pair is about 1 MB; 256 MiB leaves room for any controller train allows.
_MAX_WEIGHTS_BYTES = 256 << 20


class NonFiniteObservation(Exception):
    """The simulator produced a NaN or infinite observation or reward: the simulation diverged."""


class FiniteCheck(gym.Wrapper):
    """Raises :class:`NonFiniteObservation` as soon as an observation or a reward is not finite."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        if not np.all(np.isfinite(obs)):
            raise NonFiniteObservation("non-finite observation after reset")
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not (np.all(np.isfinite(obs)) and math.isfinite(float(reward))):
            raise NonFiniteObservation("non-finite observation or reward: the simulation diverged")
        return obs, reward, terminated, truncated, info


def wrap_env(inner: gym.Env, *, rescale_actions: bool) -> gym.Env:
    """A simulator's environment as a policy acts in it: stopped at the first non-finite value
    (:class:`FiniteCheck`), and with actions in [-1, 1] mapped linearly onto [0.6, 1.6] if
    ``rescale_actions``."""
    env = FiniteCheck(inner)
    if rescale_actions:
        env = gym.wrappers.RescaleAction(env, min_action=-1.0, max_action=1.0)
    return env


@dataclass(frozen=True)
class Episode:
    """One evaluation episode: its return (every step's reward summed), length and instability."""

    total_return: float
    length: int
    unstable: bool


def run_episode(model: Any, env: gym.Env, *, seed: int, on_frame: Any = None) -> Episode:
    """Runs one full episode of ``model``'s deterministic policy in ``env``.

    Args:
        model: a Stable-Baselines3 model.
        env: from :func:`wrap_env`.
        seed: the reset seed.
        on_frame: called after the reset and after every step (e.g. to render), or None.
    """
    obs, _ = env.reset(seed=seed)
    if on_frame is not None:
        on_frame()
    total, length, unstable = 0.0, 0, False
    while True:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        length += 1
        unstable = unstable or bool(info.get("unstable", False))
        if on_frame is not None:
            on_frame()
        if terminated or truncated:
            return Episode(total_return=total, length=length, unstable=unstable)


def evaluate_policy(model: Any, env: gym.Env, *, episodes: int, eval_seed: int) -> list[Episode]:
    """Runs ``episodes`` deterministic episodes, episode ``k`` reset with ``eval_seed + k``."""
    return [run_episode(model, env, seed=eval_seed + k) for k in range(episodes)]


def policy_spaces(
    *, obs_dim: int, act_dim: int, rescale_actions: bool
) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The observation and action spaces of every task's environment, as :func:`wrap_env` makes it.

    Every EvoGym task (and the fast simulator's copy) observes in a float64 box of [-100, 100] and
    acts in [0.6, 1.6], or in [-1, 1] with rescaled actions. An SB3 policy clips (PPO) or unscales
    (SAC, TD3, DDPG) its actions to this box, so it is the one the policy was trained with.
    """
    observation_space = gym.spaces.Box(-100.0, 100.0, (obs_dim,), np.float64)
    low, high = (-1.0, 1.0) if rescale_actions else (ACTION_LOW, ACTION_HIGH)
    return observation_space, gym.spaces.Box(low, high, (act_dim,), np.float64)


def load_sb3_policy(
    path: Path,
    *,
    algo: str,
    hidden: tuple[int, ...],
    observation_space: gym.spaces.Box,
    action_space: gym.spaces.Box,
) -> Any:
    """Rebuilds an SB3 policy from its architecture and the weights in an SB3 zip's ``policy.pth``.

    Stable-Baselines3's own ``load`` unpickles the zip's ``data`` entry with cloudpickle, so a
    tampered run folder could run code. Here the policy is built from ``algo``, ``hidden`` and the
    spaces, and only ``policy.pth`` is read, with ``torch.load(weights_only=True)``, which accepts
    tensors and plain containers and refuses every other pickled object.

    Args:
        path: an SB3 ``.zip`` written by ``model.save``.
        algo: ``ppo``, ``sac``, ``td3`` or ``ddpg``.
        hidden: the hidden sizes the run was trained with.
        observation_space: the environment's observation space.
        action_space: the environment's action space.

    Raises:
        MorphcompError: the zip is unreadable, holds no ``policy.pth``, holds anything but
            tensors there, its weights do not fit the architecture, or are not finite.
    """
    import pickle

    import torch

    from morphcomp.training.presets import algo_class
    from morphcomp.training.spec import ControllerSpec

    path = Path(path)
    raw = _read_weights_entry(path)
    # torch.save has written zip archives since torch 1.6; the legacy format is refused unread.
    if not zipfile.is_zipfile(io.BytesIO(raw)):
        raise MorphcompError(f"{path}: {SB3_WEIGHTS_ENTRY} is not a torch archive; train the run again")
    try:
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise MorphcompError(
            f"{path}: {SB3_WEIGHTS_ENTRY} holds more than weights ({first_line(err)}); it was not written "
            "by morphcomp train and is not loaded"
        ) from None
    except Exception as err:
        # A damaged archive fails anywhere in torch's reader (IndexError, struct.error, ...); the
        # weights-only unpickler has refused to build any object by then, so this is only a bad file.
        raise MorphcompError(
            f"{path}: not a readable policy file ({type(err).__name__}: {first_line(err)}); train the run again"
        ) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise MorphcompError(f"{path}: {SB3_WEIGHTS_ENTRY} holds no table of weights; train the run again")
    policy_class = algo_class(algo).policy_aliases["MlpPolicy"]
    policy = policy_class(
        observation_space,
        action_space,
        lambda _progress: 0.0,  # the optimizer's learning rate: never used, nothing is trained
        **ControllerSpec(hidden=hidden).policy_kwargs(algo),
    )
    try:
        policy.load_state_dict(state)
    except RuntimeError as err:
        raise MorphcompError(
            f"{path}: its weights do not fit a {algo} policy with hidden sizes {list(hidden)} for this body "
            f"and task ({first_line(err)}); the folder mixes two runs: train the run again"
        ) from None
    policy.set_training_mode(False)
    # SB3 raises a ValueError deep inside predict() on NaN weights.
    if not all(bool(torch.isfinite(p).all()) for p in policy.parameters()):
        raise MorphcompError(f"{path}: the policy has non-finite weights (its training diverged)")
    return policy


def _read_weights_entry(path: Path) -> bytes:
    try:
        with zipfile.ZipFile(path) as archive:
            try:
                info = archive.getinfo(SB3_WEIGHTS_ENTRY)
            except KeyError:
                raise MorphcompError(
                    f"{path}: no {SB3_WEIGHTS_ENTRY} in the zip: not a Stable-Baselines3 policy; "
                    "train the run again"
                ) from None
            if info.file_size > _MAX_WEIGHTS_BYTES:
                raise MorphcompError(
                    f"{path}: {SB3_WEIGHTS_ENTRY} is over {_MAX_WEIGHTS_BYTES >> 20} MiB, more than any "
                    "morphcomp controller; train the run again"
                )
            raw = archive.read(info)
        # torch.save's archive is a zip too, whose entries torch inflates whole: their sizes count.
        if zipfile.is_zipfile(io.BytesIO(raw)):
            with zipfile.ZipFile(io.BytesIO(raw)) as inner:
                inflated = sum(entry.file_size for entry in inner.infolist())
            if inflated > _MAX_WEIGHTS_BYTES:
                raise MorphcompError(
                    f"{path}: {SB3_WEIGHTS_ENTRY} inflates to {inflated:,} bytes, over "
                    f"{_MAX_WEIGHTS_BYTES >> 20} MiB, more than any morphcomp controller; train the run again"
                )
        return raw
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as err:
        raise MorphcompError(f"{path}: not a readable zip ({first_line(err)}); train the run again") from None
