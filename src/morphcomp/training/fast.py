"""Train many controllers at once on the batched simulator (the ``fast`` backend).

:func:`train_fast` trains one run per :class:`~morphcomp.training.run_folder.BatchRun` (a body, a seed and a run folder) for one
task, algorithm, preset and architecture, as lanes of one vmapped JAX PPO program
(:mod:`morphcomp.training.ppo_jax`). It keeps :func:`morphcomp.training.train`'s contract: inputs
validated first, the same evaluation schedule and protocol (deterministic full episodes, episode
``k`` reset with ``eval_seed + k``, every reward summed, an evaluation at the end), and each run
folder written in a temporary sibling and renamed into place once complete:

- ``policy_best.npz`` / ``policy_final.npz``: :class:`~morphcomp.training.portable.PortablePolicy`
  files (the actor as float64 arrays at the body's true sizes);
- ``run.json`` (a :class:`RunResult` with this backend's name, :data:`BACKEND`), ``evals.csv``,
  ``train_episodes.csv``, ``learning_curve.png``, ``body.json``;
- ``progress.csv``: one row per update, in the columns SB3 writes (policy-gradient, value and
  entropy losses, approx-KL, clip fraction, explained variance, std, steps/s, episode means).

With a :class:`~morphcomp.training.batch_checkpoint.CheckpointSchedule` the batch saves its whole
state between updates every few minutes, and a batch started again with the same schedule folder
resumes from its last checkpoint, to the same bits as a batch never stopped
(:mod:`morphcomp.training.batch_checkpoint`).

Evaluations run the saved policy's own NumPy forward pass (``PortablePolicy.predict``) against the
batched simulator, all lanes in one vmapped step, so ``morphcomp evaluate RUN_DIR`` (``FastEnv``,
one body) reproduces a run's fitness exactly. A lane whose observations or rewards stop being
finite fails alone, with its reason; the others go on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from morphcomp import limits
from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError, first_line
from morphcomp.training.batch_checkpoint import (
    Checkpoint,
    CheckpointError,
    CheckpointKeeper,
    CheckpointSchedule,
    load_checkpoint,
    set_aside,
)
from morphcomp.training.episodes import Episode
from morphcomp.training.fast_evaluation import LaneEvaluator, portable_policy
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.ppo_config import LEARN_CHUNK
from morphcomp.training.presets import HELD_OUT, TrainConfig, for_task, resolve_config
from morphcomp.training.run_folder import (
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    PORTABLE_POLICY_FILES,
    BatchRun,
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
from morphcomp.training.spec import ControllerSpec, flops

if TYPE_CHECKING:
    from morphcomp.training.ppo_config import PPOConfig

BACKEND = "fast"
"""This module's name in :mod:`morphcomp.training.backends` and in the run.json files it writes."""
_DIVERGED = "non-finite observation or reward: the simulation diverged"


@dataclass
class _Lane:
    """What the driver tracks for one run while the batch trains."""

    run: BatchRun
    eval_seed: int
    heldout_seed: int
    obs_dim: int
    act_dim: int
    record: RunRecord = dataclasses.field(default_factory=RunRecord)
    best_policy: PortablePolicy | None = None
    error: str | None = None
    failed_at: int | None = None  # env steps trained when the lane failed
    heldout: EvalPoint | None = None  # the best policy's held-out episodes (the fitness)


def _check_runs(runs: list[BatchRun]) -> None:
    if not runs:
        raise MorphcompError("train_fast needs at least one run")
    folders = [Path(run.out_dir).resolve() for run in runs]
    if len(set(folders)) != len(folders):
        raise MorphcompError("two runs of the batch write to the same folder: give each run its own out_dir")
    for run in runs:
        if not isinstance(run.body, Body):
            raise MorphcompError(f"train_fast needs morphcomp Bodies, got {type(run.body).__name__}")
        check_seed(run.seed)
        check_out_dir(Path(run.out_dir))


def train_fast(
    *,
    runs: list[BatchRun],
    task: str,
    algo: str = "ppo",
    preset: str = "paper",
    hidden: tuple[int, ...] = (256, 256),
    timesteps: int | None = None,
    overrides: dict[str, object] | None = None,
    n_envs: int = 1,
    padding: dict[str, int] | None = None,
    progress: bool = True,
    checkpoints: CheckpointSchedule | None = None,
    eval_workers: int | None = None,
    learn_chunk: int | None = LEARN_CHUNK,
) -> list[RunResult]:
    """Trains every run of ``runs`` at once on the batched simulator; writes each run's folder.

    Args:
        runs: the batch: each a body, a seed and a run folder (which must not exist or be empty).
        task: Walker-v0, BidirectionalWalker-v0 or ObstacleTraverser-v1.
        algo: ``ppo`` (the fast backend trains PPO only).
        preset: ``paper`` (the default, as for every trainer) or ``sane``.
        hidden: hidden sizes of the actor and the critic.
        timesteps: the budget of each run; None keeps the preset's (1e6).
        overrides: ``--set`` values, as for :func:`morphcomp.training.train`.
        n_envs: environments per run.
        padding: the simulator's array sizes (``morphcomp.sim.batched.Padding`` fields); None fits
            the batch. A study passes its (task, architecture) group's, so that a batch retrained
            after an interruption runs the same arithmetic.
        progress: show a progress bar (aggregate env-steps/s) on stderr.
        checkpoints: save the batch's state on this schedule, and resume from the checkpoint in
            its folder if it holds this batch's (one that does not is reported on stderr and
            training starts afresh). None: no checkpoints.
        eval_workers: lanes evaluated side by side, each in a thread of its own (None: one per
            core the process may use). Each lane is still a batch of one, so the returns are the
            same bits whatever the number.
        learn_chunk: lanes whose PPO update runs at once (None: all); see
            :func:`morphcomp.training.ppo_jax.make_train`. Batches of at most this many lanes
            train to the same bits as before the update was chunked.

    Returns:
        One :class:`RunResult` per run, in order; each is also its folder's run.json.

    Raises:
        MorphcompError: bad input, before anything is trained.
    """
    # JAX is imported here, not with the module: the EvoGym backend never needs it.
    from morphcomp.sim.env import BatchedTask
    from morphcomp.sim.padding import checked_padding
    from morphcomp.training.ppo_jax import make_train

    started, started_at = time.perf_counter(), utc_now()
    config = resolve_config(algo, preset, timesteps=timesteps, overrides=overrides)
    task, config, spec, ppo = _checked_batch(config, task, hidden, n_envs, runs, eval_workers)

    bodies = {run.body.key: run.body for run in runs}  # each body once, in order of first use
    slot = {key: i for i, key in enumerate(bodies)}
    fixed = None if padding is None else checked_padding(padding)
    sim = BatchedTask.build(task, [body.grid for body in bodies.values()], padding=fixed)
    body_index = np.array([slot[run.body.key] for run in runs])
    trainer = make_train(ppo, sim, body_index, learn_chunk=learn_chunk)
    evaluator = LaneEvaluator(sim, body_index)
    lanes = [
        _Lane(
            run=run,
            eval_seed=run.seed + EVAL_SEED_OFFSET,
            heldout_seed=run.seed + HELDOUT_SEED_OFFSET,
            obs_dim=int(sim.obs_dims[b]),
            act_dim=int(sim.act_dims[b]),
        )
        for run, b in zip(runs, body_index, strict=True)
    ]
    seeds = np.array([run.seed for run in runs])
    settings = config.settings
    n_updates = math.ceil(settings.timesteps / ppo.rollout_size)
    return _train_lanes(
        trainer=trainer,
        evaluator=evaluator,
        lanes=lanes,
        seeds=seeds,
        config=config,
        spec=spec,
        n_updates=n_updates,
        progress=progress,
        started=started,
        started_at=started_at,
        task=task,
        checkpoints=checkpoints,
        identity=_batch_identity(task=task, config=config, ppo=ppo, runs=runs, sim=sim),
        eval_workers=len(os.sched_getaffinity(0)) if eval_workers is None else eval_workers,
    )


def _checked_batch(
    config: TrainConfig,
    task: str,
    hidden: tuple[int, ...],
    n_envs: int,
    runs: list[BatchRun],
    eval_workers: int | None,
) -> tuple[str, TrainConfig, ControllerSpec, Any]:
    """Task id, config, controller and PPO settings, once :func:`train_fast`'s input is checked."""
    from morphcomp.sim.tasks import TASKS as BATCHED_TASKS
    from morphcomp.tasks import resolve_task
    from morphcomp.training.ppo_jax import PPOConfig

    task = resolve_task(task).task_id
    config = for_task(config, task)
    if task not in BATCHED_TASKS:
        raise MorphcompError(
            f"the fast backend has no task {task!r} (it has {', '.join(BATCHED_TASKS)}): use --backend evogym"
        )
    spec = ControllerSpec(hidden=tuple(hidden))
    if spec.activation != "tanh":
        raise MorphcompError(f"the fast backend's networks use tanh, not {spec.activation}")
    ppo = PPOConfig.from_train_config(config, hidden=spec.hidden, n_envs=n_envs)
    _check_runs(runs)
    limits.BATCH_ENVS.check(len(runs) * n_envs, "lanes × n_envs")
    limits.BATCH_ROLLOUT.check(len(runs) * ppo.rollout_size, "lanes × n_envs × n_steps")
    if eval_workers is not None and (
        isinstance(eval_workers, bool) or not isinstance(eval_workers, int) or eval_workers < 1
    ):
        raise MorphcompError(
            f"eval_workers must be a positive integer, or None for one per core, got {eval_workers!r}"
        )
    return task, config, spec, ppo


def _batch_identity(
    *, task: str, config: TrainConfig, ppo: PPOConfig, runs: list[BatchRun], sim: Any
) -> dict[str, Any]:
    """What decides a batch's bits: a checkpoint is resumed only by a batch with the same identity.

    Run folders are left out (a study trains each attempt in a new temporary folder), package
    versions and the simulator's backend are in (another build may round otherwise).
    """
    import jax

    identity = {
        "task": task,
        "algo": config.algo,
        "preset": config.preset,
        "ppo": {**dataclasses.asdict(ppo), "dtype": str(np.dtype(ppo.dtype))},
        "settings": dataclasses.asdict(config.settings),
        "lanes": [[run.body.key, run.seed] for run in runs],
        "padding": {k: int(v) for k, v in sim.padding._asdict().items()},
        "simulator": [sim.backend, jax.default_backend()],
        "versions": package_versions("jax", "jaxlib", "optax", "numba"),
    }
    return json.loads(json.dumps(identity, default=str))  # as a checkpoint's JSON gives it back


def _policies(states: Any, lanes: list[_Lane], rescale: bool) -> list[PortablePolicy]:
    params = states.params
    return [
        portable_policy(params, i, obs_dim=lane.obs_dim, act_dim=lane.act_dim, rescale=rescale)
        for i, lane in enumerate(lanes)
    ]


def _train_lanes(
    *,
    trainer: Any,
    evaluator: LaneEvaluator,
    lanes: list[_Lane],
    seeds: np.ndarray,
    config: TrainConfig,
    spec: ControllerSpec,
    n_updates: int,
    progress: bool,
    started: float,
    started_at: str,
    task: str,
    checkpoints: CheckpointSchedule | None,
    identity: dict[str, Any],
    eval_workers: int,
) -> list[RunResult]:
    import jax
    from tqdm import tqdm

    from morphcomp.training.ppo_jax import lane_keys

    settings = config.settings
    rescale = settings.rescale_actions
    rollout = trainer.config.rollout_size
    n_envs = trainer.config.n_envs
    states = trainer.init(trainer.initial_params(seeds), lane_keys(seeds))
    # Compiled ahead, so that the training rate excludes XLA's compilation (tens of seconds). Compiled
    # for the fresh states, whose shapes and dtypes a resumed batch's restored states must have.
    update = trainer.update.lower(states).compile()
    eval_time, learned_s = 0.0, 0.0
    first_update, next_eval = 0, settings.eval_interval
    resumed = (
        None if checkpoints is None else _resume(checkpoints, identity, n_updates, states, lanes, trainer)
    )
    if resumed is not None:
        states, first_update, next_eval = resumed.states, resumed.update, resumed.next_eval
        for lane, saved in zip(lanes, resumed.lanes, strict=True):
            lane.record, lane.best_policy = saved.record, saved.best_policy
            lane.error, lane.failed_at = saved.error, saved.failed_at
        # The clocks go on from the checkpoint's: the work a kill lost is not counted.
        started, started_at = time.perf_counter() - resumed.clocks["wall_s"], resumed.started_at
        eval_time, learned_s = resumed.clocks["eval_s"], resumed.clocks["learn_s"]
        print(
            f"morphcomp: resuming the batch from its checkpoint at update {first_update} of {n_updates} "
            f"({checkpoints.path})",
            file=sys.stderr,
            flush=True,
        )
    keeper = None
    if checkpoints is not None:
        keeper = CheckpointKeeper(
            checkpoints,
            identity=identity,
            n_updates=n_updates,
            lanes=len(lanes),
            steps_per_update=rollout,
            start_update=first_update,
        )

    # An evaluation steps one lane at a time and so uses one core; XLA's step and NumPy's forward
    # pass release the GIL, so lanes in threads of their own fill the others.
    eval_pool = ThreadPoolExecutor(max_workers=eval_workers, thread_name_prefix="morphcomp-eval")

    def evaluate(timestep: int) -> None:
        nonlocal eval_time
        start = time.perf_counter()
        policies = _policies(states, lanes, rescale)
        live = [i for i, lane in enumerate(lanes) if not lane.error]

        def episodes_of(i: int) -> list[Episode | None]:
            return [
                evaluator.run(i, policies[i], lanes[i].eval_seed + k) for k in range(settings.eval_episodes)
            ]

        for i, episodes in zip(live, eval_pool.map(episodes_of, live), strict=True):
            lane = lanes[i]
            if any(episode is None for episode in episodes):
                lane.error = f"{_DIVERGED} (evaluation at timestep {timestep})"
                continue
            if lane.record.add_evaluation(EvalPoint.of(timestep, episodes)):
                lane.best_policy = policies[i]
        eval_time += time.perf_counter() - start

    def measure_heldout(timestep: int) -> None:
        """Each healthy lane's best policy on its held-out episodes, whose mean is its fitness."""
        nonlocal eval_time
        start = time.perf_counter()
        live = [i for i, lane in enumerate(lanes) if not lane.error and lane.best_policy is not None]

        def episodes_of(i: int) -> list[Episode | None]:
            lane = lanes[i]
            return [
                evaluator.run(i, lane.best_policy, lane.heldout_seed + k)
                for k in range(settings.heldout_episodes)
            ]

        for i, episodes in zip(live, eval_pool.map(episodes_of, live), strict=True):
            if any(episode is None for episode in episodes):
                lanes[i].error = f"{_DIVERGED} (held-out evaluation of the best policy)"
            else:
                lanes[i].heldout = EvalPoint.of(timestep, episodes)
        eval_time += time.perf_counter() - start

    bar = tqdm(
        total=n_updates * rollout * len(lanes),
        initial=first_update * rollout * len(lanes),
        unit="step",
        desc=f"fast {config.algo} {config.preset} ×{len(lanes)}",
        disable=not progress,
        mininterval=1.0,
        dynamic_ncols=True,
    )
    learn_start = time.perf_counter() - learned_s

    def snapshot() -> Checkpoint:
        """The batch as it stands after update ``done_updates`` and its evaluation."""
        now = time.perf_counter()
        clocks = {"wall_s": now - started, "learn_s": now - learn_start, "eval_s": eval_time}
        return Checkpoint(
            update=done_updates,
            next_eval=next_eval,
            states=states,
            lanes=lanes,
            clocks=clocks,
            started_at=started_at,
        )

    try:
        for done_updates in range(first_update + 1, n_updates + 1):
            states, stats, log = update(states)
            timestep = done_updates * rollout
            _record_rollout(lanes, jax.device_get(stats), first_timestep=timestep - rollout, n_envs=n_envs)
            _record_update(
                lanes,
                jax.device_get(log),
                log_std=np.asarray(states.params.log_std),
                config=trainer.config,
                timestep=timestep,
                iteration=done_updates,
                steps_per_s=timestep / max(time.perf_counter() - learn_start - eval_time, 1e-9),
            )
            bar.update(rollout * len(lanes))
            # As on the SB3 path: an evaluation is due at a rollout's start, and one is made at the end.
            if done_updates < n_updates and next_eval <= timestep:
                evaluate(timestep)
                while next_eval <= timestep:
                    next_eval += settings.eval_interval
                best = [lane.record.best for lane in lanes if lane.record.best is not None]
                if best:
                    bar.set_postfix(best=f"{max(best):.3f}", refresh=False)
            if keeper is not None:
                keeper.after_update(done_updates, snapshot)
        evaluate(n_updates * rollout)
        if settings.fitness_protocol == HELD_OUT:
            measure_heldout(n_updates * rollout)
    finally:
        bar.close()
        eval_pool.shutdown()
    train_time = max(time.perf_counter() - learn_start - eval_time, 1e-9)
    final = _policies(states, lanes, rescale)
    results = []
    for lane, final_policy in zip(lanes, final, strict=True):
        common = {
            "config": config,
            "spec": spec,
            "task": task,
            "timesteps": n_updates * rollout if lane.failed_at is None else lane.failed_at,
            "train_time": train_time,
            "started": started,
            "started_at": started_at,
            "sim_padding": {k: int(v) for k, v in trainer.sim.padding._asdict().items()},
        }
        try:
            results.append(_write_run(lane, final_policy=final_policy, **common))
        except Exception as err:  # one folder that cannot be written must not lose the others
            lane.error = f"writing the run folder failed: {type(err).__name__}: {err}"
            results.append(_result(lane, **common))
    return results


def _resume(
    checkpoints: CheckpointSchedule,
    identity: dict[str, Any],
    n_updates: int,
    template: Any,
    lanes: list[_Lane],
    trainer: Any,
) -> Checkpoint | None:
    """The batch's checkpoint, if its folder holds a usable one; a bad one is reported and ignored."""
    try:
        return load_checkpoint(
            checkpoints.path,
            identity=identity,
            n_updates=n_updates,
            template=template,
            policy_sizes=[(lane.obs_dim, lane.act_dim) for lane in lanes],
            hidden=trainer.config.hidden,
            rescale_actions=trainer.config.rescale_actions,
        )
    except CheckpointError as err:
        try:
            where = f"set aside as {set_aside(checkpoints.path).name}"
        except OSError as move_err:
            where = f"not set aside ({first_line(move_err)})"
        print(
            f"morphcomp: ignoring {err} ({where}); training the batch from the start",
            file=sys.stderr,
            flush=True,
        )
        return None


def _record_update(
    lanes: list[_Lane],
    log: Any,
    *,
    log_std: np.ndarray,
    config: PPOConfig,
    timestep: int,
    iteration: int,
    steps_per_s: float,
) -> None:
    """Adds one update's row to each healthy lane's training log, in SB3's ``progress.csv`` columns."""
    for i, lane in enumerate(lanes):
        if lane.error:
            continue
        recent = lane.record.episodes[-100:]  # SB3's ep_info_buffer holds the last 100 episodes
        lane.record.progress.append(
            {
                "time/total_timesteps": timestep,
                "time/iterations": iteration,
                "time/fps": int(steps_per_s),
                "rollout/ep_rew_mean": float(np.mean([e[1] for e in recent])) if recent else "",
                "rollout/ep_len_mean": float(np.mean([e[2] for e in recent])) if recent else "",
                "train/n_updates": iteration * config.n_epochs,
                "train/learning_rate": config.learning_rate,
                "train/clip_range": config.clip_range,
                **{f"train/{name}": float(value[i]) for name, value in log._asdict().items()},
                "train/std": float(np.exp(log_std[i, : lane.act_dim]).mean()),
            }
        )


def _record_rollout(lanes: list[_Lane], stats: Any, *, first_timestep: int, n_envs: int) -> None:
    """Adds one rollout's finished episodes and instabilities to each lane's record; a lane whose
    simulation diverged or overflowed fails, keeping what happened before that step."""
    done = np.asarray(stats.episode_done)  # (lanes, n_steps, n_envs)
    for i, lane in enumerate(lanes):
        if lane.error:
            continue
        bad = ~np.asarray(stats.finite[i]).all(axis=-1)
        overflow = np.asarray(stats.overflow[i]).any(axis=-1)
        stop = int(np.argmax(bad | overflow)) if (bad | overflow).any() else done.shape[1]
        record = lane.record
        record.unstable_count += int(np.asarray(stats.unstable[i])[:stop].sum())
        for step, env in np.argwhere(done[i][:stop]):
            record.episodes.append(
                (
                    first_timestep + (int(step) + 1) * n_envs,
                    float(stats.episode_return[i][step, env]),
                    int(stats.episode_length[i][step, env]),
                    bool(stats.unstable[i][step, env]),
                )
            )
        if stop < done.shape[1]:
            lane.failed_at = first_timestep + stop * n_envs  # as SB3 counts: the failing step is not
            if bad[stop]:
                lane.error = f"{_DIVERGED} (at timestep {lane.failed_at})"
            else:
                lane.error = (
                    f"the simulator's contact buffer or terrain window overflowed at timestep "
                    f"{lane.failed_at}, so its physics was not exact; use the numba backend (CPU) "
                    "or a larger max_contacts/window"
                )


def _result(
    lane: _Lane,
    *,
    config: TrainConfig,
    spec: ControllerSpec,
    task: str,
    timesteps: int,
    train_time: float,
    started: float,
    started_at: str,
    sim_padding: dict[str, int],
) -> RunResult:
    """The lane's run.json content."""
    return build_result(
        record=lane.record,
        status="failed" if lane.error else "done",
        error=lane.error,
        task=task,
        config=config,
        spec=spec,
        body=lane.run.body,
        seed=lane.run.seed,
        obs_dim=lane.obs_dim,
        act_dim=lane.act_dim,
        timesteps=timesteps,
        train_time_s=train_time,
        started=started,
        started_at=started_at,
        run_dir=Path(lane.run.out_dir),
        backend=BACKEND,
        squash_output=False,
        versions=package_versions("jax", "optax"),
        sim_padding=sim_padding,
        heldout=lane.heldout,
    )


def _write_run(lane: _Lane, *, final_policy: PortablePolicy, **common: Any) -> RunResult:
    """Writes the lane's run folder (policies, tables, run.json) atomically; returns its result."""
    if final_policy.flops != flops(lane.obs_dim, lane.act_dim, common["spec"].hidden):
        raise RuntimeError(f"the policy has {final_policy.flops} FLOPs, the formula says otherwise")
    result = _result(lane, **common)
    with staged_run_folder(Path(lane.run.out_dir)) as work_dir:
        if lane.best_policy is not None:
            lane.best_policy.save(work_dir / PORTABLE_POLICY_FILES["best"])
        if final_policy.finite:
            final_policy.save(work_dir / PORTABLE_POLICY_FILES["final"])
        write_run_outputs(work_dir, result, lane.record)
    return result
