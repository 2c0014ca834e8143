"""Deterministic evaluation of a policy, and re-evaluation of a saved run.

An evaluation runs full episodes with the deterministic policy (the Gaussian's mean for PPO) and
sums every step's reward, the last one included: EvoGym's own example zeroes the reward of the step
on which an episode ends, so its fitness misses the goal bonus and the -3 instability penalty.

Episode ``k`` of every evaluation starts with ``reset(seed=eval_seed + k)``. The physics is
deterministic, so for most tasks this only matters for BidirectionalWalker-v0, whose goal sequence
it fixes: every evaluation of a run sees the same goals, and a re-evaluation of a saved policy
reproduces the evaluation made during training exactly.

A run is trained on one of two backends, named by run.json's ``backend`` (``evogym`` when absent,
as in runs written before the field existed): ``evogym`` (Stable-Baselines3 on real EvoGym, policies
``policy_best.zip`` / ``policy_final.zip``) or ``fast`` (JAX PPO on :mod:`morphcomp.sim`, policies
``policy_best.npz`` / ``policy_final.npz``, :class:`~morphcomp.control.portable.PortablePolicy`
files). Either can be evaluated in either simulator; in the other one it is a transfer check.

On BidirectionalWalker-v0 the two simulators draw the goal sequence from different generators
(Python's ``random`` in EvoGym, a JAX key in :mod:`morphcomp.sim`), so the same reset seed gives
different goals there.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from morphcomp.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.sim.constants import ACTION_HIGH, ACTION_LOW

RUN_JSON = "run.json"
POLICY_FILES = {"best": "policy_best.zip", "final": "policy_final.zip"}
"""The SB3 policy files of an ``evogym`` run."""
SB3_WEIGHTS_ENTRY = "policy.pth"
"""The entry of an SB3 zip that holds the policy's ``state_dict``, the only one morphcomp reads."""
# A 256x256 actor and critic pair is about 1 MB; 256 MiB leaves room for any controller train allows.
_MAX_WEIGHTS_BYTES = 256 << 20
PORTABLE_POLICY_FILES = {"best": "policy_best.npz", "final": "policy_final.npz"}
"""The :class:`~morphcomp.control.portable.PortablePolicy` files of a ``fast`` run."""
BACKENDS = ("evogym", "fast")
"""Where a run is trained, and the simulators a policy can be evaluated in."""
EVAL_SEED_OFFSET = 1_000_000
# What replaying a run's policy reads from its run.json.
_REPLAY_KEYS = ("task", "algo", "body", "eval_seed", "settings", "hidden", "obs_dim", "act_dim")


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


def build_env(
    task: str,
    body: Body,
    *,
    seed: int,
    rescale_actions: bool,
    render_mode: str | None = None,
    simulator: str = "evogym",
    sim_padding: dict[str, int] | None = None,
) -> gym.Env:
    """The environment a policy of this run acts in: the task, optionally with actions in [-1, 1].

    Args:
        task: an EvoGym task id.
        body: the robot.
        seed: passed to :func:`morphcomp.tasks.make_env` (``evogym``); seeds the action space.
        rescale_actions: map the policy's [-1, 1] linearly onto EvoGym's [0.6, 1.6].
        render_mode: EvoGym's render mode, or None (the fast simulator does not render).
        simulator: ``evogym`` (real EvoGym) or ``fast`` (``morphcomp/<task>``, the
            :class:`~morphcomp.sim.gym.FastEnv` of :mod:`morphcomp.sim`).
        sim_padding: the fast simulator's array sizes (a fast run's ``sim_padding``), so that it
            runs the arithmetic the run was evaluated with; None fits the body.
    """
    if simulator == "evogym":
        from morphcomp.tasks import make_env

        inner = make_env(task, body, seed=seed, render_mode=render_mode)
    elif simulator == "fast":
        inner = _make_fast_env(task, body, seed=seed, render_mode=render_mode, sim_padding=sim_padding)
    else:
        raise MorphcompError(f"unknown simulator {simulator!r}: use one of {', '.join(BACKENDS)}")
    env = FiniteCheck(inner)
    if rescale_actions:
        env = gym.wrappers.RescaleAction(env, min_action=-1.0, max_action=1.0)
    return env


def _make_fast_env(
    task: str, body: Body, *, seed: int, render_mode: str | None, sim_padding: dict[str, int] | None
) -> gym.Env:
    from morphcomp.sim.tasks import TASKS as FAST_TASKS

    if render_mode is not None:
        raise MorphcompError("the fast simulator cannot render: render in EvoGym (simulator evogym)")
    if task not in FAST_TASKS:
        raise MorphcompError(
            f"the fast simulator has no task {task!r} (it has {', '.join(FAST_TASKS)}): use simulator evogym"
        )
    if not isinstance(body, Body):
        raise MorphcompError(f"the fast simulator needs a morphcomp Body, got {type(body).__name__}")
    import morphcomp.sim  # noqa: F401  (registers the morphcomp/<task> ids)
    from morphcomp.sim.batched import Padding

    padding = None
    if sim_padding is not None:
        try:
            padding = Padding(**{name: int(sim_padding[name]) for name in Padding._fields})
        except (KeyError, TypeError, ValueError):
            raise MorphcompError(
                f"sim_padding {sim_padding!r} is not a padding (it needs {', '.join(Padding._fields)})"
            ) from None
    env = gym.make(f"morphcomp/{task}", body=body.grid, padding=padding)
    env.action_space.seed(seed)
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
        env: from :func:`build_env`.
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


def load_run(run_dir: Path) -> dict[str, Any]:
    """Reads ``run_dir/run.json``, or raises MorphcompError naming what is missing or malformed.

    Every field a replay reads is checked here (types and ranges), so that a hand-edited or
    corrupt run.json is one clear line, not an error deep inside the simulator or SB3.
    """
    path = Path(run_dir) / RUN_JSON
    if not path.is_file():
        raise MorphcompError(
            f"{run_dir}: not a run directory (no {RUN_JSON}); train one with morphcomp train"
        )
    try:
        run = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        reason = "nested too deeply" if isinstance(err, RecursionError) else _first_line(err)
        raise MorphcompError(f"{path}: unreadable run.json ({reason}); train the run again") from None
    if not isinstance(run, dict):
        raise MorphcompError(f"{path}: run.json holds no JSON object; train the run again")
    missing = [key for key in _REPLAY_KEYS if key not in run]
    if "settings" in run and not (isinstance(run["settings"], dict) and "rescale_actions" in run["settings"]):
        missing.append("settings.rescale_actions")
    if missing:
        raise MorphcompError(
            f"{path}: run.json lacks {', '.join(missing)}, needed to replay the policy; "
            "it was not written by morphcomp train (train the run again)"
        )
    if run.get("backend", "evogym") not in BACKENDS:
        raise MorphcompError(
            f"{path}: unknown backend {run['backend']!r} in run.json (expected one of {', '.join(BACKENDS)}); "
            "it was written by another morphcomp version"
        )
    _check_replay_fields(path, run)
    return run


def _check_replay_fields(path: Path, run: dict[str, Any]) -> None:
    from morphcomp.control.presets import ALGOS
    from morphcomp.control.spec import validate_hidden

    def refuse(what: str) -> MorphcompError:
        return MorphcompError(
            f"{path}: run.json's {what}: the file was edited or is corrupt; train the run again"
        )

    def is_int(value: Any) -> bool:
        return isinstance(value, int) and not isinstance(value, bool)

    if not isinstance(run["task"], str):
        raise refuse(f"task {run['task']!r} is not a task id")
    if run["algo"] not in ALGOS:
        raise refuse(f"algo {run['algo']!r} is none of {', '.join(ALGOS)}")
    if not (is_int(run["eval_seed"]) and 0 <= run["eval_seed"] < 2**32):
        raise refuse(f"eval_seed {run['eval_seed']!r} is not an integer in [0, 2**32)")
    for key in ("obs_dim", "act_dim"):
        if not (is_int(run[key]) and run[key] >= 1):
            raise refuse(f"{key} {run[key]!r} is not a positive integer")
    if not isinstance(run["settings"]["rescale_actions"], bool):
        raise refuse(f"settings.rescale_actions {run['settings']['rescale_actions']!r} is not true or false")
    hidden = run["hidden"]
    if not (isinstance(hidden, list) and all(is_int(h) for h in hidden)):
        raise refuse(f"hidden {hidden!r} is not a list of layer sizes")
    try:
        validate_hidden(hidden)
        Body.from_json(run["body"])
    except MorphcompError as err:
        raise refuse(str(err)) from None


def run_backend(run: dict[str, Any]) -> str:
    """The backend a run read by :func:`load_run` was trained on (``evogym`` for runs that predate it)."""
    return run.get("backend", "evogym")


def run_env(run: dict[str, Any], *, render_mode: str | None = None, simulator: str = "evogym") -> gym.Env:
    """The evaluation environment of a run read by :func:`load_run` (its task, body and eval seed).

    Args:
        run: from :func:`load_run`.
        render_mode: EvoGym's render mode, or None.
        simulator: ``evogym`` or ``fast``, whichever backend the run was trained on.
    """
    env = build_env(
        run["task"],
        Body.from_json(run["body"]),
        seed=run["eval_seed"],
        rescale_actions=run["settings"]["rescale_actions"],
        render_mode=render_mode,
        simulator=simulator,
        sim_padding=run.get("sim_padding") if simulator == "fast" else None,
    )
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    if obs_shape != (run["obs_dim"],) or act_shape != (run["act_dim"],):
        env.close()
        raise MorphcompError(
            f"run.json's body and task give observations {obs_shape} and actions {act_shape}, its "
            f"obs_dim and act_dim say ({run['obs_dim']},) and ({run['act_dim']},): the run folder was "
            "edited; train the run again"
        )
    return env


def load_policy(run_dir: Path, run: dict[str, Any], which: str) -> Any:
    """Loads the policy saved at the best evaluation (``best``) or at the end (``final``).

    Returns the SB3 policy of an ``evogym`` run, rebuilt by :func:`load_sb3_policy` without
    unpickling anything, or a :class:`~morphcomp.control.portable.PortablePolicy` for a ``fast``
    one; both have SB3's ``predict(obs, deterministic=True)``.

    Args:
        run_dir: the run folder.
        run: its run.json, from :func:`load_run`.
        which: ``best`` or ``final``.
    """
    if which not in POLICY_FILES:
        raise MorphcompError(f"unknown policy {which!r}: use one of {', '.join(POLICY_FILES)}")
    if run_backend(run) == "fast":
        return _load_portable(Path(run_dir), run, which)
    path = Path(run_dir) / POLICY_FILES[which]
    if not path.is_file():
        raise MorphcompError(f"{run_dir}: no {which} policy ({POLICY_FILES[which]}); the run saved none")
    observation_space, action_space = policy_spaces(
        obs_dim=run["obs_dim"], act_dim=run["act_dim"], rescale_actions=run["settings"]["rescale_actions"]
    )
    return load_sb3_policy(
        path,
        algo=run["algo"],
        hidden=tuple(run["hidden"]),
        observation_space=observation_space,
        action_space=action_space,
    )


def policy_spaces(
    *, obs_dim: int, act_dim: int, rescale_actions: bool
) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The observation and action spaces of every task's environment, as :func:`build_env` makes it.

    Every EvoGym task (and the fast simulator's copy) observes in a float64 box of [-100, 100] and
    acts in [0.6, 1.6], or in [-1, 1] with rescaled actions. An SB3 policy clips (PPO) or unscales
    (SAC, TD3) its actions to this box, so it is the one the policy was trained with.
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
        algo: ``ppo``, ``sac`` or ``td3``.
        hidden: the hidden sizes the run was trained with.
        observation_space: the environment's observation space.
        action_space: the environment's action space.

    Raises:
        MorphcompError: the zip is unreadable, holds no ``policy.pth``, holds anything but
            tensors there, its weights do not fit the architecture, or are not finite.
    """
    import pickle

    import torch

    from morphcomp.control.presets import algo_class
    from morphcomp.control.spec import ControllerSpec

    path = Path(path)
    raw = _read_weights_entry(path)
    # torch.save has written zip archives since torch 1.6; the legacy format is refused unread.
    if not zipfile.is_zipfile(io.BytesIO(raw)):
        raise MorphcompError(f"{path}: {SB3_WEIGHTS_ENTRY} is not a torch archive; train the run again")
    try:
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise MorphcompError(
            f"{path}: {SB3_WEIGHTS_ENTRY} holds more than weights ({_first_line(err)}); it was not written "
            "by morphcomp train and is not loaded"
        ) from None
    except Exception as err:
        # A damaged archive fails anywhere in torch's reader (IndexError, struct.error, ...); the
        # weights-only unpickler has refused to build any object by then, so this is only a bad file.
        raise MorphcompError(
            f"{path}: not a readable policy file ({type(err).__name__}: {_first_line(err)}); train the run again"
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
            f"and task ({_first_line(err)}); the folder mixes two runs: train the run again"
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
            return archive.read(info)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as err:
        raise MorphcompError(
            f"{path}: not a readable zip ({_first_line(err)}); train the run again"
        ) from None


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _load_portable(run_dir: Path, run: dict[str, Any], which: str) -> Any:
    from morphcomp.control.portable import PortablePolicy

    path = run_dir / PORTABLE_POLICY_FILES[which]
    if not path.is_file():
        raise MorphcompError(
            f"{run_dir}: no {which} policy ({PORTABLE_POLICY_FILES[which]}); the run saved none"
        )
    policy = PortablePolicy.load(path)
    if policy.rescale_actions != run["settings"]["rescale_actions"]:
        raise MorphcompError(
            f"{path}: the policy has rescale_actions={policy.rescale_actions}, run.json "
            f"{run['settings']['rescale_actions']}: the folder mixes two runs; train the run again"
        )
    return policy


def evaluate_run(
    run_dir: Path, *, episodes: int = 1, which: str = "best", simulator: str | None = None
) -> list[float]:
    """Re-evaluates a saved policy: the returns of ``episodes`` deterministic full episodes.

    With ``episodes`` equal to the run's ``eval_episodes`` and the simulator the run was trained
    on, the mean of the ``best`` policy's returns equals the run's ``fitness`` exactly, and the
    ``final`` policy's its ``final_return``. In the other simulator it is a transfer check.

    Args:
        run_dir: a folder written by :func:`morphcomp.control.train` or the fast backend.
        episodes: number of episodes (episode ``k`` uses the same reset seed as in training).
        which: ``best`` or ``final``.
        simulator: ``evogym``, ``fast``, or None for the run's own backend.
    """
    if episodes < 1:
        raise MorphcompError(f"episodes must be at least 1, got {episodes}")
    if simulator is not None and simulator not in BACKENDS:
        raise MorphcompError(f"unknown simulator {simulator!r}: use one of {', '.join(BACKENDS)}")
    run = load_run(Path(run_dir))
    model = load_policy(Path(run_dir), run, which)
    env = run_env(run, simulator=simulator or run_backend(run))
    try:
        with _one_torch_thread():
            played = evaluate_policy(model, env, episodes=episodes, eval_seed=run["eval_seed"])
    except NonFiniteObservation as err:
        raise MorphcompError(f"{run_dir}: re-evaluating the {which} policy failed: {err}") from None
    finally:
        env.close()
    return [episode.total_return for episode in played]


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Torch on one thread (an SB3 policy at batch 1 only loses to thread overhead), if torch is loaded."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
