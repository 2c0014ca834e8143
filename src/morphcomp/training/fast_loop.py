"""The fast backend's batch loop (:func:`train_lanes`): every lane's updates, its evaluations on the
schedule SB3 keeps, the held-out episodes of its best policy, and the batch's checkpoints.

A lane is one run of the batch (:class:`Lane`): what it has recorded, its best policy so far, and
why it failed, if it did. :mod:`morphcomp.training.fast` builds the lanes and writes their run
folders from what this loop leaves in them.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from morphcomp.errors import first_line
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
from morphcomp.training.presets import HELD_OUT, TrainConfig
from morphcomp.training.run_folder import BatchRun, EvalPoint, RunRecord

if TYPE_CHECKING:
    from morphcomp.training.ppo_config import PPOConfig

DIVERGED = "non-finite observation or reward: the simulation diverged"


@dataclass
class Lane:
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


@dataclass(frozen=True)
class Trained:
    """What :func:`train_lanes` leaves besides the lanes: each lane's final policy and the clocks
    (resumed from a checkpoint's where the batch was)."""

    final_policies: list[PortablePolicy]
    train_time: float
    started: float
    started_at: str


def policies(states: Any, lanes: list[Lane], rescale: bool) -> list[PortablePolicy]:
    """Each lane's actor as it stands in ``states``, as a portable float64 policy."""
    params = states.params
    return [
        portable_policy(params, i, obs_dim=lane.obs_dim, act_dim=lane.act_dim, rescale=rescale)
        for i, lane in enumerate(lanes)
    ]


class _Evaluations:
    """The batch's evaluations, each lane a batch of one in a thread of its own: an evaluation steps
    one lane at a time and so uses one core, while XLA's step and NumPy's forward pass release the
    GIL, so lanes side by side fill the others. ``seconds`` is their time, which the training rate
    leaves out."""

    def __init__(
        self, evaluator: LaneEvaluator, lanes: list[Lane], config: TrainConfig, workers: int, seconds: float
    ) -> None:
        self.evaluator, self.lanes, self.settings = evaluator, lanes, config.settings
        self.seconds = seconds
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="morphcomp-eval")

    def evaluate(self, states: Any, timestep: int) -> None:
        """Each healthy lane's current policy on its evaluation episodes; the best so far is kept."""
        start = time.perf_counter()
        lanes, current = self.lanes, policies(states, self.lanes, self.settings.rescale_actions)
        live = [i for i, lane in enumerate(lanes) if not lane.error]

        def episodes_of(i: int) -> list[Episode | None]:
            seeds = range(lanes[i].eval_seed, lanes[i].eval_seed + self.settings.eval_episodes)
            return [self.evaluator.run(i, current[i], seed) for seed in seeds]

        for i, episodes in zip(live, self.pool.map(episodes_of, live), strict=True):
            lane = lanes[i]
            if any(episode is None for episode in episodes):
                lane.error = f"{DIVERGED} (evaluation at timestep {timestep})"
                continue
            if lane.record.add_evaluation(EvalPoint.of(timestep, episodes)):
                lane.best_policy = current[i]
        self.seconds += time.perf_counter() - start

    def measure_heldout(self, timestep: int) -> None:
        """Each healthy lane's best policy on its held-out episodes, whose mean is its fitness."""
        start = time.perf_counter()
        lanes = self.lanes
        live = [i for i, lane in enumerate(lanes) if not lane.error and lane.best_policy is not None]

        def episodes_of(i: int) -> list[Episode | None]:
            seeds = range(lanes[i].heldout_seed, lanes[i].heldout_seed + self.settings.heldout_episodes)
            return [self.evaluator.run(i, lanes[i].best_policy, seed) for seed in seeds]

        for i, episodes in zip(live, self.pool.map(episodes_of, live), strict=True):
            if any(episode is None for episode in episodes):
                lanes[i].error = f"{DIVERGED} (held-out evaluation of the best policy)"
            else:
                lanes[i].heldout = EvalPoint.of(timestep, episodes)
        self.seconds += time.perf_counter() - start


def train_lanes(
    *,
    trainer: Any,
    evaluator: LaneEvaluator,
    lanes: list[Lane],
    seeds: np.ndarray,
    config: TrainConfig,
    n_updates: int,
    progress: bool,
    started: float,
    started_at: str,
    checkpoints: CheckpointSchedule | None,
    identity: dict[str, Any],
    eval_workers: int,
) -> Trained:
    """Trains every lane for ``n_updates`` updates (resuming from ``checkpoints`` where they hold
    this batch's), evaluating on the schedule and at the end; each lane's record, best policy,
    held-out episodes and failure are left in it."""
    import jax
    from tqdm import tqdm

    from morphcomp.training.ppo_jax import lane_keys

    settings = config.settings
    rollout = trainer.config.rollout_size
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
        _restore_lanes(lanes, resumed, checkpoints, n_updates)
        # The clocks go on from the checkpoint's: the work a kill lost is not counted.
        started, started_at = time.perf_counter() - resumed.clocks["wall_s"], resumed.started_at
        eval_time, learned_s = resumed.clocks["eval_s"], resumed.clocks["learn_s"]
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
    evaluations = _Evaluations(evaluator, lanes, config, eval_workers, eval_time)
    bar = tqdm(
        total=n_updates * rollout * len(lanes), initial=first_update * rollout * len(lanes), unit="step",
        desc=f"fast {config.algo} {config.preset} ×{len(lanes)}", disable=not progress, mininterval=1.0,
        dynamic_ncols=True,
    )  # fmt: skip
    learn_start = time.perf_counter() - learned_s

    def snapshot() -> Checkpoint:
        """The batch as it stands after update ``done_updates`` and its evaluation."""
        now = time.perf_counter()
        clocks = {"wall_s": now - started, "learn_s": now - learn_start, "eval_s": evaluations.seconds}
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
            steps_per_s = timestep / max(time.perf_counter() - learn_start - evaluations.seconds, 1e-9)
            _record(
                lanes, trainer, states, jax.device_get(stats), jax.device_get(log), done_updates, steps_per_s
            )
            bar.update(rollout * len(lanes))
            # As on the SB3 path: an evaluation is due at a rollout's start, and one is made at the end.
            if done_updates < n_updates and next_eval <= timestep:
                evaluations.evaluate(states, timestep)
                while next_eval <= timestep:
                    next_eval += settings.eval_interval
                best = [lane.record.best for lane in lanes if lane.record.best is not None]
                if best:
                    bar.set_postfix(best=f"{max(best):.3f}", refresh=False)
            if keeper is not None:
                keeper.after_update(done_updates, snapshot)
        evaluations.evaluate(states, n_updates * rollout)
        if settings.fitness_protocol == HELD_OUT:
            evaluations.measure_heldout(n_updates * rollout)
    finally:
        bar.close()
        evaluations.pool.shutdown()
    train_time = max(time.perf_counter() - learn_start - evaluations.seconds, 1e-9)
    final = policies(states, lanes, settings.rescale_actions)
    return Trained(final_policies=final, train_time=train_time, started=started, started_at=started_at)


def _restore_lanes(
    lanes: list[Lane], resumed: Checkpoint, checkpoints: CheckpointSchedule, n_updates: int
) -> None:
    """Puts a checkpoint's records, best policies and failures back into the lanes, and says so."""
    for lane, saved in zip(lanes, resumed.lanes, strict=True):
        lane.record, lane.best_policy = saved.record, saved.best_policy
        lane.error, lane.failed_at = saved.error, saved.failed_at
    print(
        f"morphcomp: resuming the batch from its checkpoint at update {resumed.update} of {n_updates} "
        f"({checkpoints.path})",
        file=sys.stderr,
        flush=True,
    )


def _record(
    lanes: list[Lane], trainer: Any, states: Any, stats: Any, log: Any, done_updates: int, steps_per_s: float
) -> None:
    """Records update ``done_updates``: its rollout's episodes and failures, then its training log."""
    rollout = trainer.config.rollout_size
    timestep = done_updates * rollout
    _record_rollout(lanes, stats, first_timestep=timestep - rollout, n_envs=trainer.config.n_envs)
    _record_update(
        lanes,
        log,
        log_std=np.asarray(states.params.log_std),
        config=trainer.config,
        timestep=timestep,
        iteration=done_updates,
        steps_per_s=steps_per_s,
    )


def _resume(
    checkpoints: CheckpointSchedule,
    identity: dict[str, Any],
    n_updates: int,
    template: Any,
    lanes: list[Lane],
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
    lanes: list[Lane],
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


def _record_rollout(lanes: list[Lane], stats: Any, *, first_timestep: int, n_envs: int) -> None:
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
                lane.error = f"{DIVERGED} (at timestep {lane.failed_at})"
            else:
                lane.error = (
                    f"the simulator's contact buffer or terrain window overflowed at timestep "
                    f"{lane.failed_at}, so its physics was not exact; use the numba backend (CPU) "
                    "or a larger max_contacts/window"
                )
