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
import json
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from morphcomp.body import Body
from morphcomp.errors import MorphcompError

RUN_JSON = "run.json"
POLICY_FILES = {"best": "policy_best.zip", "final": "policy_final.zip"}
"""The SB3 policy files of an ``evogym`` run."""
PORTABLE_POLICY_FILES = {"best": "policy_best.npz", "final": "policy_final.npz"}
"""The :class:`~morphcomp.control.portable.PortablePolicy` files of a ``fast`` run."""
BACKENDS = ("evogym", "fast")
"""Where a run is trained, and the simulators a policy can be evaluated in."""
EVAL_SEED_OFFSET = 1_000_000
# What replaying a run's policy reads from its run.json.
_REPLAY_KEYS = ("task", "algo", "body", "eval_seed", "settings")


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
    """Reads ``run_dir/run.json``, or raises MorphcompError naming what is missing."""
    path = Path(run_dir) / RUN_JSON
    if not path.is_file():
        raise MorphcompError(
            f"{run_dir}: not a run directory (no {RUN_JSON}); train one with morphcomp train"
        )
    try:
        run = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise MorphcompError(f"{path}: unreadable run.json ({err})") from None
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
    return run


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
    return build_env(
        run["task"],
        Body.from_json(run["body"]),
        seed=run["eval_seed"],
        rescale_actions=run["settings"]["rescale_actions"],
        render_mode=render_mode,
        simulator=simulator,
        sim_padding=run.get("sim_padding") if simulator == "fast" else None,
    )


def load_policy(run_dir: Path, run: dict[str, Any], which: str) -> Any:
    """Loads the policy saved at the best evaluation (``best``) or at the end (``final``).

    Returns an SB3 model for an ``evogym`` run, a
    :class:`~morphcomp.control.portable.PortablePolicy` for a ``fast`` one; both have SB3's
    ``predict(obs, deterministic=True)``.
    """
    if which not in POLICY_FILES:
        raise MorphcompError(f"unknown policy {which!r}: use one of {', '.join(POLICY_FILES)}")
    if run_backend(run) == "fast":
        return _load_portable(Path(run_dir), run, which)
    import torch

    from morphcomp.control.presets import algo_class

    path = Path(run_dir) / POLICY_FILES[which]
    if not path.is_file():
        raise MorphcompError(f"{run_dir}: no {which} policy ({POLICY_FILES[which]}); the run saved none")
    model = algo_class(run["algo"]).load(path, device="cpu")
    # SB3 raises a ValueError deep inside predict() on NaN weights.
    if not all(bool(torch.isfinite(p).all()) for p in model.policy.parameters()):
        raise MorphcompError(f"{path}: the policy has non-finite weights (its training diverged)")
    return model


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
