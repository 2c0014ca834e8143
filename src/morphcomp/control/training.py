"""Train one controller for one body in one task, and write the run's outputs atomically.

:func:`train` is what ``morphcomp train`` and a study's workers call. It validates everything first
(task, algorithm, preset, ``--set`` keys, hidden sizes, the output folder, the body's placement),
then sets torch to one thread, seeds Python's ``random``, NumPy, torch, SB3 and the environment,
trains with Stable-Baselines3, evaluates on the preset's schedule and at the end, and writes every
output into a temporary sibling folder that is renamed to ``out_dir`` once complete:

- ``policy_best.zip``: the policy at its best evaluation; ``policy_final.zip``: at the end;
- ``run.json``: everything :class:`RunResult` holds (body, task, algorithm, hyperparameters, seeds,
  dimensions, FLOPs, fitness, timings, package versions, status);
- ``evals.csv``: every evaluation; ``train_episodes.csv``: every training episode;
- ``learning_curve.png``; ``body.json``; ``progress.csv`` (SB3's training log).

A simulator instability keeps EvoGym's -3 and termination and is counted. A NaN observation ends
the run with status ``failed`` and a reason; the outputs up to that point are still written.
"""

from __future__ import annotations

import dataclasses
import math
import random
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from morphcomp.body import Body
from morphcomp.control.evaluation import (
    EVAL_SEED_OFFSET,
    POLICY_FILES,
    NonFiniteObservation,
    build_env,
    evaluate_policy,
)
from morphcomp.control.presets import TrainConfig, algo_class, resolve_config
from morphcomp.control.run_outputs import (
    RunRecord,
    check_out_dir,
    jsonable,
    new_work_dir,
    package_versions,
    publish_run_folder,
    utc_now,
    write_run_outputs,
)
from morphcomp.control.spec import (
    ControllerSpec,
    actor_network,
    flops,
    flops_detailed,
    log2_flops,
    module_flops,
)
from morphcomp.errors import MorphcompError


@dataclass(kw_only=True)
class RunResult:
    """The outcome of one training run, as written to ``run.json``.

    Args:
        status: ``done``, or ``failed`` (then ``error`` says why).
        error: the reason of a failure, or None.
        task: EvoGym task id.
        algo: ``ppo``, ``sac`` or ``td3``.
        preset: ``paper`` or ``sane``.
        seed: the training seed.
        eval_seed: episode ``k`` of every evaluation is reset with ``eval_seed + k``.
        body: the body's JSON form, ``{"grid": [[...]]}``.
        body_text: the body as text, e.g. ``33333/30303``.
        body_key: :attr:`Body.key`.
        controller: hidden sizes as text, e.g. ``256x256``.
        hidden: hidden sizes.
        obs_dim: observation size of the real environment.
        act_dim: action size (actuators).
        flops: ``2 * sum(in * out)`` of the actor.
        log2_flops: ``log2(flops)``.
        flops_detailed: ``flops`` plus bias adds and one operation per activation.
        fitness: best evaluation mean return over training (EvoGym's convention); None if no
            evaluation finished.
        best_timestep: when the best evaluation was made.
        final_return: the last evaluation's mean return (made at the end of training).
        timesteps: env steps actually trained (PPO rounds up to whole rollouts of ``n_steps``).
        timesteps_requested: the budget asked for.
        wall_time_s: seconds for the whole run, set-up and evaluations included.
        train_time_s: seconds spent training, evaluations excluded.
        env_steps_per_s: ``timesteps / train_time_s``.
        unstable_count: training episodes ended by a simulator instability.
        eval_unstable_count: evaluation episodes ended by a simulator instability.
        train_episodes: training episodes completed.
        evals: ``(timestep, mean_return)`` of every evaluation.
        hyperparameters: the SB3 constructor arguments used.
        settings: the run settings used (:class:`~morphcomp.control.presets.RunSettings`).
        versions: package versions and the Python version.
        started_at: UTC start time, ISO 8601.
        finished_at: UTC end time, ISO 8601.
        run_dir: where the outputs are.
        backend: where the controller was trained: ``evogym`` (Stable-Baselines3 on real EvoGym,
            policies ``policy_*.zip``) or ``fast`` (JAX PPO on :mod:`morphcomp.sim`, policies
            ``policy_*.npz``); a run.json without it is an ``evogym`` run.
        sim_padding: fast runs: the batched simulator's array sizes during training, with which
            a re-evaluation in the fast simulator reproduces the fitness bit for bit.
    """

    status: str
    error: str | None
    task: str
    algo: str
    preset: str
    seed: int
    eval_seed: int
    body: dict[str, Any]
    body_text: str
    body_key: str
    controller: str
    hidden: list[int]
    obs_dim: int
    act_dim: int
    flops: int
    log2_flops: float
    flops_detailed: int
    fitness: float | None
    best_timestep: int | None
    final_return: float | None
    timesteps: int
    timesteps_requested: int
    wall_time_s: float
    train_time_s: float
    env_steps_per_s: float
    unstable_count: int
    eval_unstable_count: int
    train_episodes: int
    evals: list[tuple[int, float]] = field(default_factory=list)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    started_at: str = ""
    finished_at: str = ""
    run_dir: str = ""
    backend: str = "evogym"
    sim_padding: dict[str, int] | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable dict (evals as lists of two)."""
        data = dataclasses.asdict(self)
        data["evals"] = [[int(t), float(r)] for t, r in self.evals]
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunResult:
        """Reads the dict :meth:`to_json` wrote (e.g. a run.json)."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {key: value for key, value in data.items() if key in names}
        values["evals"] = [(int(t), float(r)) for t, r in values.get("evals", [])]
        return cls(**values)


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
            returns = [episode.total_return for episode in played]
            mean = float(sum(returns) / len(returns))
            record.eval_unstable_count += sum(episode.unstable for episode in played)
            record.evals.append(
                {
                    "timestep": int(self.model.num_timesteps),
                    "mean_return": mean,
                    "returns": returns,
                    "lengths": [episode.length for episode in played],
                    "unstable": sum(episode.unstable for episode in played),
                }
            )
            if record.best is None or mean > record.best:
                record.best, record.best_timestep = mean, int(self.model.num_timesteps)
                self.model.save(work_dir / POLICY_FILES["best"])
            self.bar.set_postfix(last=f"{mean:.3f}", best=f"{record.best:.3f}", refresh=False)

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


def _expected_timesteps(config: TrainConfig) -> int:
    """Env steps ``learn`` will run: PPO collects whole rollouts of ``n_steps``."""
    if config.algo == "ppo":
        n_steps = int(config.hyperparameters["n_steps"])
        return math.ceil(config.settings.timesteps / n_steps) * n_steps
    return config.settings.timesteps


def _build_model(config: TrainConfig, spec: ControllerSpec, env: Any, seed: int, act_dim: int) -> Any:
    import numpy as np

    kwargs = dict(config.hyperparameters)
    if config.algo == "td3" and config.settings.action_noise_std > 0:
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
        algo: ``ppo``, ``sac`` or ``td3``.
        preset: ``paper`` or ``sane`` (see :mod:`morphcomp.control.presets`).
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
    from morphcomp.tasks import resolve_task

    started, started_at = time.perf_counter(), utc_now()
    if not isinstance(body, Body):
        raise MorphcompError(f"train needs a morphcomp Body, got {type(body).__name__}: use Body.parse")
    config = resolve_config(algo, preset, timesteps=timesteps, overrides=overrides)
    task = resolve_task(task).task_id
    spec = ControllerSpec(hidden=tuple(hidden))
    out_dir = Path(out_dir)
    check_out_dir(out_dir)
    # NumPy's legacy global seed (np.random.seed), which SB3 sets, takes 32 bits only.
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise MorphcompError(
            f"seed must be a non-negative integer below 2**32 (NumPy's seed range), got {seed!r}"
        )
    eval_seed = seed + EVAL_SEED_OFFSET

    import numpy as np
    import torch
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    random.seed(seed)
    np.random.seed(seed)
    set_random_seed(seed)
    rescale = config.settings.rescale_actions
    train_env = build_env(task, body, seed=seed, rescale_actions=rescale)
    eval_env = build_env(task, body, seed=eval_seed, rescale_actions=rescale)
    obs_dim, act_dim = int(train_env.observation_space.shape[0]), int(train_env.action_space.shape[0])
    work_dir = new_work_dir(out_dir)
    try:
        vec_env = DummyVecEnv([lambda: Monitor(train_env)])
        model = _build_model(config, spec, vec_env, seed, act_dim)
        model.set_logger(configure(str(work_dir), ["csv"]))
        counted = module_flops(actor_network(model))
        if counted != flops(obs_dim, act_dim, spec.hidden):
            raise RuntimeError(
                f"actor has {counted} FLOPs, the formula says {flops(obs_dim, act_dim, spec.hidden)}"
            )

        record = RunRecord()
        callback = _make_callback(
            eval_env=eval_env,
            config=config,
            eval_seed=eval_seed,
            work_dir=work_dir,
            record=record,
            progress=progress,
        )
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
        learn_time = time.perf_counter() - learn_start
        model.save(work_dir / POLICY_FILES["final"])

        train_time = max(learn_time - record.eval_time_s, 1e-9)
        last = record.evals[-1]["mean_return"] if record.evals else None
        result = RunResult(
            status=status,
            error=error,
            task=task,
            algo=config.algo,
            preset=config.preset,
            seed=seed,
            eval_seed=eval_seed,
            body=body.to_json(),
            body_text=body.text,
            body_key=body.key,
            controller=spec.name,
            hidden=list(spec.hidden),
            obs_dim=obs_dim,
            act_dim=act_dim,
            flops=flops(obs_dim, act_dim, spec.hidden),
            log2_flops=log2_flops(obs_dim, act_dim, spec.hidden),
            flops_detailed=flops_detailed(obs_dim, act_dim, spec.hidden, squash_output=config.algo != "ppo"),
            fitness=record.best,
            best_timestep=record.best_timestep,
            final_return=last if status == "done" else None,
            timesteps=int(model.num_timesteps),
            timesteps_requested=config.settings.timesteps,
            wall_time_s=0.0,
            train_time_s=train_time,
            env_steps_per_s=model.num_timesteps / train_time,
            unstable_count=record.unstable_count,
            eval_unstable_count=record.eval_unstable_count,
            train_episodes=len(record.episodes),
            evals=[(e["timestep"], e["mean_return"]) for e in record.evals],
            hyperparameters={key: jsonable(value) for key, value in config.hyperparameters.items()},
            settings=dataclasses.asdict(config.settings),
            versions=package_versions(),
            started_at=started_at,
            run_dir=str(out_dir),
        )
        result.finished_at = utc_now()
        result.wall_time_s = time.perf_counter() - started
        write_run_outputs(work_dir, result, record)
        publish_run_folder(work_dir, out_dir)
    except BaseException:
        shutil.rmtree(work_dir, ignore_errors=True)
        raise
    finally:
        train_env.close()
        eval_env.close()
        torch.set_num_threads(threads)
    return result
