"""Train one controller for one body in one task, and write the run's outputs atomically.

:func:`train` is what ``morphcomp train`` and a study's workers call. It validates everything first
(task, algorithm, preset, ``--set`` keys, hidden sizes, the output folder, the body's placement),
then sets torch to one thread, seeds Python's ``random``, NumPy, torch, SB3 and the environment,
trains with Stable-Baselines3, evaluates on the preset's schedule and at the end, measures the
best policy's fitness on held-out episodes (``held-out`` protocol, :mod:`morphcomp.training.presets`),
and writes every output into a temporary sibling folder that is renamed to ``out_dir`` once
complete:

- ``policy_best.zip``: the policy at its best evaluation; ``policy_final.zip``: at the end; each
  also as its actor in the portable format (``policy_best.npz``, ``policy_final.npz``,
  :class:`~morphcomp.training.portable.PortablePolicy`), which needs no torch to run;
- ``run.json``: everything :class:`RunResult` holds (body, task, algorithm, hyperparameters, seeds,
  dimensions, FLOPs, fitness, timings, package versions, status);
- ``evals.csv``: every evaluation; ``train_episodes.csv``: every training episode;
- ``learning_curve.png``; ``body.json``; ``progress.csv`` (SB3's training log).

A simulator instability keeps EvoGym's -3 and termination and is counted. A NaN observation ends
the run with status ``failed`` and a reason; the outputs up to that point are still written.
"""

from __future__ import annotations

import copy
import math
import random
import time
from pathlib import Path
from typing import Any

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.training.episodes import NonFiniteObservation, evaluate_policy, wrap_env
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.presets import HELD_OUT, TrainConfig, algo_class, for_task, resolve_config
from morphcomp.training.run_folder import (
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    PORTABLE_POLICY_FILES,
    SB3_POLICY_FILES,
    EvalPoint,
    RunRecord,
    RunResult,
    build_result,
    check_out_dir,
    check_seed,
    package_versions,
    staged_run_folder,
    utc_now,
    write_run_outputs,
)
from morphcomp.training.spec import ControllerSpec, actor_network, flops, module_flops

BACKEND = "evogym"
"""This module's name in :mod:`morphcomp.training.backends` and in the run.json files it writes."""


def _save_policy(model: Any, work_dir: Path, which: str, *, rescale_actions: bool) -> None:
    """Writes the model's policy as ``which`` (``best`` or ``final``): SB3's zip and the portable actor."""
    model.save(work_dir / SB3_POLICY_FILES[which])
    portable = PortablePolicy.from_sb3(model, rescale_actions=rescale_actions)
    portable.save(work_dir / PORTABLE_POLICY_FILES[which])


def _make_callback(
    *, eval_env: Any, config: TrainConfig, eval_seed: int, work_dir: Path, record: RunRecord, progress: bool
):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    settings = config.settings

    class TrainingCallback(BaseCallback):
        """Evaluates on schedule, saves the best policy, counts episodes and drives the progress bar."""

        def __init__(self) -> None:
            super().__init__()
            # Made here, not at training start: learn() can fail before that (a NaN at the first
            # reset), and close() must still work.
            self.next_eval = settings.eval_interval
            self.shown = 0
            self.best_state: dict[str, Any] | None = None
            self.bar = tqdm(
                total=_expected_timesteps(config),
                unit="step",
                desc=f"{config.algo} {config.preset}",
                disable=not progress,
                mininterval=1.0,
                dynamic_ncols=True,
            )

        def evaluate(self) -> None:
            start = time.perf_counter()
            played = evaluate_policy(
                self.model, eval_env, episodes=settings.eval_episodes, eval_seed=eval_seed
            )
            record.eval_time_s += time.perf_counter() - start
            point = EvalPoint.of(self.model.num_timesteps, played)
            if record.add_evaluation(point):
                _save_policy(self.model, work_dir, "best", rescale_actions=settings.rescale_actions)
                self.best_state = copy.deepcopy(self.model.policy.state_dict())
            self.bar.set_postfix(last=f"{point.mean_return:.3f}", best=f"{record.best:.3f}", refresh=False)

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                unstable = bool(info.get("unstable", False))
                record.unstable_count += unstable
                if done and "episode" in info:
                    episode = info["episode"]
                    record.episodes.append(
                        (int(self.model.num_timesteps), float(episode["r"]), int(episode["l"]), unstable)
                    )
            if self.model.num_timesteps - self.shown >= 100:
                self.bar.update(self.model.num_timesteps - self.shown)
                self.shown = self.model.num_timesteps
            return True

        def _on_rollout_start(self) -> None:
            # SB3 updates the policy after each rollout (PPO: n_steps steps; SAC/TD3: train_freq), so
            # at a rollout's start the policy has had every update on the first num_timesteps steps;
            # in _on_step it would still lack the current rollout's. learn() ends after its last
            # update: the evaluation at the end is made once it returns.
            if self.next_eval <= self.model.num_timesteps:
                self.evaluate()
                while self.next_eval <= self.model.num_timesteps:
                    self.next_eval += settings.eval_interval

        def close(self) -> None:
            # self.num_timesteps follows the model's on every step and is 0 before learn() starts.
            self.bar.update(self.num_timesteps - self.shown)
            self.bar.close()

    return TrainingCallback()


def _heldout_evaluation(
    model: Any, best_state: dict[str, Any] | None, eval_env: Any, config: TrainConfig, seed: int
) -> tuple[EvalPoint | None, str | None]:
    """The best policy's held-out episodes (the fitness), or the reason they could not be played.

    The model ends with the best policy's weights (the final one is saved before this).
    """
    if best_state is None:
        return None, "no evaluation finished, so there is no policy to measure on held-out episodes"
    model.policy.load_state_dict(best_state)
    try:
        played = evaluate_policy(
            model,
            eval_env,
            episodes=config.settings.heldout_episodes,
            eval_seed=seed + HELDOUT_SEED_OFFSET,
        )
    except NonFiniteObservation as err:
        return None, f"{err} (held-out evaluation of the best policy)"
    return EvalPoint.of(model.num_timesteps, played), None


def _expected_timesteps(config: TrainConfig) -> int:
    """Env steps ``learn`` will run: PPO collects whole rollouts of ``n_steps``."""
    if config.algo == "ppo":
        n_steps = int(config.hyperparameters["n_steps"])
        return math.ceil(config.settings.timesteps / n_steps) * n_steps
    return config.settings.timesteps


def _build_model(config: TrainConfig, spec: ControllerSpec, env: Any, seed: int, act_dim: int) -> Any:
    import numpy as np

    kwargs = dict(config.hyperparameters)
    # SB3 explores with TD3's and DDPG's deterministic actors only through an explicit action noise.
    if config.algo in ("td3", "ddpg") and config.settings.action_noise_std > 0:
        from stable_baselines3.common.noise import NormalActionNoise

        kwargs["action_noise"] = NormalActionNoise(
            mean=np.zeros(act_dim), sigma=config.settings.action_noise_std * np.ones(act_dim)
        )
    try:
        return algo_class(config.algo)(
            "MlpPolicy",
            env,
            seed=seed,
            device="cpu",
            verbose=0,
            policy_kwargs=spec.policy_kwargs(config.algo),
            **kwargs,
        )
    except (AssertionError, ValueError, TypeError) as err:
        raise MorphcompError(f"invalid {config.algo} hyperparameters {kwargs}: {err}") from None


def _checked_inputs(
    body: Any,
    task: str,
    out_dir: Path,
    algo: str,
    preset: str,
    timesteps: int | None,
    overrides: dict[str, object] | None,
    hidden: tuple[int, ...],
    seed: int,
) -> tuple[str, TrainConfig, ControllerSpec]:
    """The task's id, the run's config and its controller, after every check of :func:`train`'s
    input, in the order they were always made (one line each)."""
    from morphcomp.tasks import resolve_task

    if not isinstance(body, Body):
        raise MorphcompError(f"train needs a morphcomp Body, got {type(body).__name__}: use Body.parse")
    config = resolve_config(algo, preset, timesteps=timesteps, overrides=overrides)
    task = resolve_task(task).task_id
    config = for_task(config, task)
    spec = ControllerSpec(hidden=tuple(hidden))
    check_out_dir(Path(out_dir))
    check_seed(seed)
    return task, config, spec


def _seed_one_thread(seed: int) -> int:
    """Seeds Python's ``random``, NumPy, torch and SB3 with ``seed`` and runs torch on one thread,
    so that a run is the same on any machine; returns torch's threads before, to restore."""
    import numpy as np
    import torch
    from stable_baselines3.common.utils import set_random_seed

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    random.seed(seed)
    np.random.seed(seed)
    set_random_seed(seed)
    return threads


def _check_actor_flops(model: Any, obs_dim: int, act_dim: int, spec: ControllerSpec) -> None:
    """The built actor's counted FLOPs are the formula's, which run.json records."""
    counted = module_flops(actor_network(model))
    if counted != flops(obs_dim, act_dim, spec.hidden):
        raise RuntimeError(
            f"actor has {counted} FLOPs, the formula says {flops(obs_dim, act_dim, spec.hidden)}"
        )


def _learn(model: Any, callback: Any, config: TrainConfig) -> tuple[str, str | None, float]:
    """Trains ``model`` for the budget, then evaluates it once more; returns the status, the error
    of a run whose simulation diverged, and the seconds it took."""
    status, error = "done", None
    learn_start = time.perf_counter()
    try:
        model.learn(
            total_timesteps=config.settings.timesteps,
            callback=callback,
            log_interval=config.settings.log_interval,
        )
        # Every run, however short, is evaluated at the end, so fitness and final_return exist.
        callback.evaluate()
    except NonFiniteObservation as err:
        status = "failed"
        error = f"{err} (at timestep {model.num_timesteps})"
    finally:
        callback.close()
    return status, error, time.perf_counter() - learn_start


def train(
    *,
    body: Body,
    task: str,
    out_dir: Path,
    algo: str = "ppo",
    preset: str = "paper",
    hidden: tuple[int, ...] = (256, 256),
    timesteps: int | None = None,
    seed: int = 0,
    overrides: dict[str, object] | None = None,
    progress: bool = True,
) -> RunResult:
    """Trains a controller for ``body`` in ``task`` and writes the run into ``out_dir``.

    Args:
        body: the robot.
        task: an EvoGym task id (see :data:`morphcomp.tasks.TASKS`).
        out_dir: the run folder; it must not exist or be empty. It appears only once complete.
        algo: ``ppo``, ``sac``, ``td3`` or ``ddpg``.
        preset: ``paper`` or ``sane`` (see :mod:`morphcomp.training.presets`).
        hidden: hidden sizes of the actor and the critic.
        timesteps: the training budget; None keeps the preset's (1e6).
        seed: seeds Python's ``random``, NumPy, torch, SB3 and the environment.
        overrides: ``{key: value}`` for SB3 hyperparameters or run settings (``--set``).
        progress: show a progress bar (steps/s, ETA) on stderr.

    Returns:
        The :class:`RunResult`, also written as ``out_dir/run.json``.

    Raises:
        MorphcompError: bad input, before anything is trained.
    """
    from morphcomp.tasks import make_env

    started, started_at = time.perf_counter(), utc_now()
    task, config, spec = _checked_inputs(
        body, task, out_dir, algo, preset, timesteps, overrides, hidden, seed
    )
    out_dir, eval_seed = Path(out_dir), seed + EVAL_SEED_OFFSET

    import torch
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    threads = _seed_one_thread(seed)
    rescale = config.settings.rescale_actions
    train_env = wrap_env(make_env(task, body, seed=seed), rescale_actions=rescale)
    eval_env = wrap_env(make_env(task, body, seed=eval_seed), rescale_actions=rescale)
    obs_dim, act_dim = int(train_env.observation_space.shape[0]), int(train_env.action_space.shape[0])
    try:
        with staged_run_folder(out_dir) as work_dir:
            vec_env = DummyVecEnv([lambda: Monitor(train_env)])
            model = _build_model(config, spec, vec_env, seed, act_dim)
            model.set_logger(configure(str(work_dir), ["csv"]))
            _check_actor_flops(model, obs_dim, act_dim, spec)
            record = RunRecord()
            callback = _make_callback(
                eval_env=eval_env,
                config=config,
                eval_seed=eval_seed,
                work_dir=work_dir,
                record=record,
                progress=progress,
            )
            status, error, learn_time = _learn(model, callback, config)
            _save_policy(model, work_dir, "final", rescale_actions=rescale)
            heldout = None
            if status == "done" and config.settings.fitness_protocol == HELD_OUT:
                heldout, error = _heldout_evaluation(model, callback.best_state, eval_env, config, seed)
                status = "failed" if error else status
            result = build_result(
                record=record,
                status=status,
                error=error,
                task=task,
                config=config,
                spec=spec,
                body=body,
                seed=seed,
                obs_dim=obs_dim,
                act_dim=act_dim,
                timesteps=int(model.num_timesteps),
                train_time_s=max(learn_time - record.eval_time_s, 1e-9),
                started=started,
                started_at=started_at,
                run_dir=out_dir,
                backend=BACKEND,
                squash_output=config.algo != "ppo",
                versions=package_versions(),
                heldout=heldout,
            )
            write_run_outputs(work_dir, result, record)
    finally:
        train_env.close()
        eval_env.close()
        torch.set_num_threads(threads)
    return result
