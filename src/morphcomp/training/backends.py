"""Training backends: where a run is trained, as one registry.

A :class:`TrainingBackend` owns everything that differs between backends: how a study's runs group
into batches and how many batches run at once, what a spec must satisfy, how a batch of runs is
trained, the simulator its runs are evaluated in and its policy format. Everything else (the
study, the executors, evaluation, the CLI) asks :func:`get_backend`; adding a backend (say a GPU
one) is one more entry of :data:`BACKENDS`.

- ``evogym``: Stable-Baselines3 on real EvoGym (:func:`morphcomp.training.train`), one run per
  batch, one batch per core; policies ``policy_*.zip``, each with a portable copy of its actor
  (``policy_*.npz``, :func:`load_portable_policy`).
- ``fast``: the batched JAX PPO on :mod:`morphcomp.sim`
  (:func:`morphcomp.training.fast.train_fast`), one batch per task and architecture
  whose lanes are every body and seed, one batch at a time (it uses every core); policies
  ``policy_*.npz``.

The trainers import EvoGym and JAX only when they train, so the study driver imports neither
(validating a spec does import Stable-Baselines3, and with it torch, to check hyperparameter names
against SB3's constructors).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.training import fast as fast_training
from morphcomp.training import sb3 as training
from morphcomp.training.episodes import load_sb3_policy, policy_spaces
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import PORTABLE_POLICY_FILES, SB3_POLICY_FILES, BatchRun, run_backend

EVOGYM = training.BACKEND
"""The default backend."""

if TYPE_CHECKING:
    import gymnasium as gym

    from morphcomp.training.batch_checkpoint import CheckpointSchedule
    from morphcomp.training.presets import TrainConfig
    from morphcomp.training.run_folder import RunResult


@dataclass(frozen=True, kw_only=True)
class BatchRequest:
    """A batch of runs that share their task, algorithm, preset, architecture and budget.

    Args:
        runs: the runs, each with its own folder (which must not exist or be empty).
        task: an EvoGym task id.
        algo: ``ppo``, ``sac`` or ``td3``.
        preset: ``paper`` or ``sane``.
        hidden: hidden sizes of the actor and the critic.
        timesteps: each run's budget; None keeps the preset's.
        overrides: ``--set`` values.
        n_envs: environments per run.
        padding: the batched simulator's array sizes, or None to fit the batch.
        progress: show a progress bar.
        checkpoints: the fast backend saves the batch's state on this schedule and resumes from
            it (:mod:`morphcomp.training.batch_checkpoint`); the EvoGym backend has none.
    """

    runs: tuple[BatchRun, ...]
    task: str
    algo: str = "ppo"
    preset: str = "paper"
    hidden: tuple[int, ...] = (256, 256)
    timesteps: int | None = None
    overrides: Mapping[str, object] | None = None
    n_envs: int = 1
    padding: Mapping[str, int] | None = None
    progress: bool = True
    checkpoints: CheckpointSchedule | None = None

    def training_options(self) -> dict[str, Any]:
        """The keyword arguments every trainer takes: task, algorithm, preset, architecture, budget."""
        return {
            "task": self.task,
            "algo": self.algo,
            "preset": self.preset,
            "hidden": self.hidden,
            "timesteps": self.timesteps,
            "overrides": dict(self.overrides or {}),
            "progress": self.progress,
        }


@dataclass(frozen=True, kw_only=True)
class TrainingBackend:
    """One way of training runs, with everything that differs between such ways.

    Args:
        name: the name specs, run.json and ``--backend`` use.
        summary: one line for ``--help``.
        batched: runs of one task and architecture train together as one batch (else one run
            per batch).
        local_workers: batches run at once by the local executor when the spec does not say;
            None is one per core.
        train_batch: trains a :class:`BatchRequest`; returns one result per run, in order.
        check_spec: ``check_spec(spec, config)`` raises MorphcompError where a study spec (with its
            resolved training config) asks what the backend cannot do.
        padding: the simulator's array sizes for a batch of one task's bodies (grids), so that a
            batch retrained after an interruption computes the same; None where not needed.
        make_env: the environment a policy acts in (``task, body, seed, render_mode,
            sim_padding, goals_for_seed``), for evaluations in this backend's simulator;
            ``goals_for_seed`` (None: the simulator's own) replays another simulator's goals.
        goal_sequence: ``goal_sequence(task, seed)``, the goals this simulator plays after a reset
            with ``seed`` of a task with random goals, so that an evaluation in another simulator
            can replay the episodes a run was evaluated on; None where they cannot be replayed.
        load_policy: reads a run folder's ``best`` or ``final`` policy (``run_dir, run, which``),
            in the backend's policy format.
        episode_lanes: ``episode_lanes(task, body_text, padding)``, the simulator's one-body task
            with its reset and step vmapped over episode lanes, for outcomes that play many episodes
            at once and perturb what only such a simulator exposes (its velocities, its spring
            constants, its spring forces); None where episodes play one at a time through
            :attr:`make_env`.
    """

    name: str
    summary: str
    batched: bool
    local_workers: int | None
    train_batch: Callable[[BatchRequest], list[RunResult]]
    check_spec: Callable[[Any, TrainConfig], None]
    padding: Callable[[str, list[np.ndarray]], dict[str, int] | None]
    make_env: Callable[..., gym.Env]
    load_policy: Callable[[Path, dict[str, Any], str], Any]
    goal_sequence: Callable[[str, int], list[int]] | None
    episode_lanes: Callable[[str, str, Any], tuple[Any, Callable, Callable]] | None

    def batch_key(self, *, run_key: str, task: str, controller: str) -> tuple[str, ...]:
        """Which batch a run belongs to: runs with the same key train together."""
        return (task, controller) if self.batched else (run_key,)


# --- evogym ---------------------------------------------------------------------------------


def _train_evogym(request: BatchRequest) -> list[RunResult]:
    if request.n_envs != 1:
        raise MorphcompError("--n-envs is for --backend fast; the EvoGym backend trains on 1 env")
    options = request.training_options()
    return [
        training.train(body=run.body, out_dir=run.out_dir, seed=run.seed, **options) for run in request.runs
    ]


def _evogym_env(
    task: str, body: Body, *, seed: int, render_mode: str | None, sim_padding: Any, goals_for_seed: Any
) -> gym.Env:
    from morphcomp.tasks import make_env

    return make_env(task, body, seed=seed, render_mode=render_mode, goals_for_seed=goals_for_seed)


def _load_sb3_run_policy(run_dir: Path, run: dict[str, Any], which: str) -> Any:
    path = Path(run_dir) / SB3_POLICY_FILES[which]
    if not path.is_file():
        raise MorphcompError(f"{run_dir}: no {which} policy ({SB3_POLICY_FILES[which]}); the run saved none")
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


def _no_spec_checks(spec: Any, config: TrainConfig) -> None:
    """The EvoGym backend runs whatever the spec's own validation accepts."""


def _no_padding(task: str, grids: list[np.ndarray]) -> None:
    return None


# --- fast -----------------------------------------------------------------------------------


def _train_fast(request: BatchRequest) -> list[RunResult]:
    return fast_training.train_fast(
        runs=list(request.runs),
        n_envs=request.n_envs,
        padding=None if request.padding is None else dict(request.padding),
        checkpoints=request.checkpoints,
        **request.training_options(),
    )


def _check_fast_spec(spec: Any, config: TrainConfig) -> None:
    from morphcomp.sim.tasks import TASKS as BATCHED_TASKS
    from morphcomp.training.ppo_config import PPOConfig

    missing = [task for task in spec.tasks if task not in BATCHED_TASKS]
    if missing:
        raise MorphcompError(
            f'field "tasks": the fast backend has no {", ".join(missing)} (it has {", ".join(BATCHED_TASKS)}); '
            'use backend = "evogym"'
        )
    try:
        for hidden in spec.controllers:
            PPOConfig.from_train_config(config, hidden=hidden)
    except MorphcompError as err:
        raise MorphcompError(f'backend "{fast_training.BACKEND}": {err}') from None


def _fast_padding(task: str, grids: list[np.ndarray]) -> dict[str, int]:
    from morphcomp.sim.padding import grids_padding

    return {name: int(size) for name, size in grids_padding(task, grids)._asdict().items()}


def _fast_goal_sequence(task: str, seed: int) -> list[int]:
    """The goals a fast evaluation episode reset with ``seed`` plays (``FastEnv.reset(seed=seed)``'s)."""
    import jax
    import numpy as np

    from morphcomp.sim.env import draw_goals
    from morphcomp.sim.gym import next_reset_key

    goals, count = draw_goals(next_reset_key(jax.random.key(seed))[1])
    return [int(goal) for goal in np.asarray(goals)[: int(count)]]


def _fast_env(
    task: str, body: Body, *, seed: int, render_mode: str | None, sim_padding: Any, goals_for_seed: Any
) -> gym.Env:
    import gymnasium as gym

    import morphcomp.sim  # noqa: F401  (registers the morphcomp/<task> ids)
    from morphcomp.sim.padding import checked_padding

    if render_mode is not None:
        raise MorphcompError("the fast simulator cannot render: render in EvoGym (simulator evogym)")
    if goals_for_seed is not None:
        raise MorphcompError(
            "the fast simulator cannot replay another simulator's goals: it plays its own for each seed"
        )
    _check_fast_task(task)
    if not isinstance(body, Body):
        raise MorphcompError(f"the fast simulator needs a morphcomp Body, got {type(body).__name__}")
    padding = None if sim_padding is None else checked_padding(sim_padding)
    env = gym.make(f"morphcomp/{task}", body=body.grid, padding=padding)
    env.action_space.seed(seed)
    return env


def _check_fast_task(task: str) -> None:
    from morphcomp.sim.tasks import TASKS as BATCHED_TASKS

    if task not in BATCHED_TASKS:
        raise MorphcompError(
            f"the fast simulator has no task {task!r} (it has {', '.join(BATCHED_TASKS)}): use simulator evogym"
        )


def _fast_episode_lanes(task: str, body_text: str, padding: Any) -> tuple[Any, Callable, Callable]:
    from morphcomp.sim.lanes import episode_lanes

    _check_fast_task(task)
    return episode_lanes(task, body_text, padding)


def load_portable_policy(run_dir: Path, run: dict[str, Any], which: str) -> PortablePolicy:
    """A run folder's ``best`` or ``final`` actor in the portable format, which every backend writes
    (EvoGym runs beside SB3's zip, since the portable copy was added), checked against its run.json."""
    path = Path(run_dir) / PORTABLE_POLICY_FILES[which]
    if not path.is_file():
        because = (
            "the run was written before SB3 runs kept a portable copy; train it again"
            if run_backend(run) == EVOGYM
            else "the run saved none"
        )
        raise MorphcompError(
            f"{run_dir}: no portable {which} policy ({PORTABLE_POLICY_FILES[which]}); {because}"
        )
    policy = PortablePolicy.load(path)
    if policy.rescale_actions != run["settings"]["rescale_actions"]:
        raise MorphcompError(
            f"{path}: the policy has rescale_actions={policy.rescale_actions}, run.json "
            f"{run['settings']['rescale_actions']}: the folder mixes two runs; train the run again"
        )
    return policy


BACKENDS: dict[str, TrainingBackend] = {
    backend.name: backend
    for backend in (
        TrainingBackend(
            name=EVOGYM,
            summary="Stable-Baselines3 on real EvoGym, one run per process",
            batched=False,
            local_workers=None,
            train_batch=_train_evogym,
            check_spec=_no_spec_checks,
            padding=_no_padding,
            make_env=_evogym_env,
            load_policy=_load_sb3_run_policy,
            goal_sequence=None,  # EvoGym draws them inside the env, from Python's random
            episode_lanes=None,
        ),
        TrainingBackend(
            name=fast_training.BACKEND,
            summary="batched JAX PPO on morphcomp.sim, every body and seed of a task at once",
            batched=True,
            local_workers=1,  # a batch already uses every core: the kernel steps its robots in parallel
            train_batch=_train_fast,
            check_spec=_check_fast_spec,
            padding=_fast_padding,
            make_env=_fast_env,
            load_policy=load_portable_policy,
            goal_sequence=_fast_goal_sequence,
            episode_lanes=_fast_episode_lanes,
        ),
    )
}
"""Every training backend, by name; ``evogym`` is the default."""


def get_backend(name: str, *, what: str = "backend") -> TrainingBackend:
    """The backend called ``name``, or MorphcompError naming the ones there are.

    Args:
        name: a key of :data:`BACKENDS`.
        what: what the caller calls it in the message (a ``simulator`` to evaluate in, say).
    """
    try:
        return BACKENDS[name]
    except (KeyError, TypeError):
        raise MorphcompError(f"unknown {what} {name!r}: use one of {', '.join(BACKENDS)}") from None
