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
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from morphcomp import limits
from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.training.batch_checkpoint import (
    CheckpointSchedule,
)
from morphcomp.training.fast_evaluation import LaneEvaluator
from morphcomp.training.fast_loop import Lane, train_lanes
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.ppo_config import LEARN_CHUNK
from morphcomp.training.presets import TrainConfig, for_task, resolve_config
from morphcomp.training.run_folder import (
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    PORTABLE_POLICY_FILES,
    BatchRun,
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
        Lane(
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
    trained = train_lanes(
        trainer=trainer,
        evaluator=evaluator,
        lanes=lanes,
        seeds=seeds,
        config=config,
        n_updates=n_updates,
        progress=progress,
        started=started,
        started_at=started_at,
        checkpoints=checkpoints,
        identity=_batch_identity(task=task, config=config, ppo=ppo, runs=runs, sim=sim),
        eval_workers=len(os.sched_getaffinity(0)) if eval_workers is None else eval_workers,
    )
    common = {
        "config": config,
        "spec": spec,
        "task": task,
        "train_time": trained.train_time,
        "started": trained.started,
        "started_at": trained.started_at,
        "sim_padding": {k: int(v) for k, v in sim.padding._asdict().items()},
    }
    return _write_runs(lanes, trained.final_policies, n_updates * ppo.rollout_size, common)


def _write_runs(
    lanes: list[Lane], final_policies: list[PortablePolicy], timesteps: int, common: dict[str, Any]
) -> list[RunResult]:
    """Each lane's run folder and result; a lane that failed counts the steps it trained."""
    results = []
    for lane, final_policy in zip(lanes, final_policies, strict=True):
        steps = timesteps if lane.failed_at is None else lane.failed_at
        try:
            results.append(_write_run(lane, final_policy=final_policy, timesteps=steps, **common))
        except Exception as err:  # one folder that cannot be written must not lose the others
            lane.error = f"writing the run folder failed: {type(err).__name__}: {err}"
            results.append(_result(lane, timesteps=steps, **common))
    return results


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


def _result(
    lane: Lane,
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


def _write_run(lane: Lane, *, final_policy: PortablePolicy, **common: Any) -> RunResult:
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
