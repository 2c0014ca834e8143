"""The one worker of a study: it trains a batch of runs and hands back their outcomes.

A study's unit of work is a :class:`BatchJob`: the runs of one task, algorithm, preset,
architecture and budget that its backend (:mod:`morphcomp.training.backends`) trains together. For
the ``evogym`` backend a batch is a single run; for ``fast`` it is every body and seed of a task
and architecture. :func:`execute` trains a batch into a private temporary folder and returns each
run's result and files (as a tar). Of the study it writes only a fast batch's checkpoint folder
(``STUDY_DIR/.checkpoints/<batch>/``, :mod:`morphcomp.training.batch_checkpoint`), which no one
else writes and the driver removes once it has committed the batch's runs; so the driver stays the
only writer of the store, and workers on other machines need no shared file system (without one,
a worker's checkpoints land on its own disk, and a retry resumes from them only there). The executors
(:mod:`morphcomp.studies.executors`) only schedule batches.

The outcome stage (:mod:`morphcomp.studies.outcome_stage`) uses the same executors with another task:
:func:`compute_outcomes` gets an :class:`OutcomeJob` (committed run folders, as tars, and the
outcome groups to compute) and returns an :class:`OutcomeResults`; it writes nothing in the study.
"""

from __future__ import annotations

import os
import shutil
import sys
import tarfile
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING, Any

from morphcomp.studies.spec import RunPlan

if TYPE_CHECKING:
    from morphcomp.training.batch_checkpoint import CheckpointSchedule

WORKER_LOG = "worker.log"

# What every batch imports; a worker process forked from a server that has them loaded skips that.
PRELOAD_MODULES = ("torch", "stable_baselines3", "evogym.envs", "morphcomp.training", "morphcomp.evaluation")


@dataclass(frozen=True)
class RunOutcome:
    """One run's outcome: ``result`` is run.json's content (None if the run failed before training
    produced one), ``artefacts`` the run folder as a tar, ``error`` a one-line reason."""

    run_key: str
    result: dict[str, Any] | None
    artefacts: bytes
    error: str | None


@dataclass(frozen=True, kw_only=True)
class BatchJob:
    """Runs that one worker trains together; they share task, algorithm, preset, architecture and budget.

    Args:
        run_key: the batch's id (the run's own key for a batch of one).
        backend: the :mod:`morphcomp.training.backends` name that trains it.
        runs: the runs.
        padding: the batched simulator's array sizes (those of the whole planned group, so that
            a retrained batch computes the same), or None.
        checkpoints: where and how often a batched backend's batch saves its state, so that a
            retried batch resumes (the one folder a worker writes in the study), or None.
    """

    run_key: str
    backend: str
    runs: tuple[RunPlan, ...]
    padding: dict[str, int] | None = None
    checkpoints: CheckpointSchedule | None = None

    def failed(self, reason: str) -> BatchOutcome:
        """The outcome of a batch whose worker died or failed: every run fails with ``reason``."""
        return BatchOutcome(self.run_key, tuple(RunOutcome(t.run_key, None, b"", reason) for t in self.runs))


@dataclass(frozen=True)
class BatchOutcome:
    """What a worker returns: one :class:`RunOutcome` per run of the batch, in order."""

    run_key: str
    outcomes: tuple[RunOutcome, ...]


@dataclass(frozen=True, kw_only=True)
class OutcomeRun:
    """One done run of an :class:`OutcomeJob`.

    Args:
        run_key: the run's id in the store.
        groups: the outcome groups still to compute (``energy`` and/or ``robustness``).
        artefacts: the committed run folder as a tar (so that a worker needs no shared file system).
    """

    run_key: str
    groups: tuple[str, ...]
    artefacts: bytes


@dataclass(frozen=True, kw_only=True)
class OutcomeJob:
    """Done runs whose outcome groups (docs/outcomes.md) one worker computes; picklable.

    Args:
        runs: the runs: one, or for a batched backend a training batch's, whose simulator the
            worker then compiles once for all of them.
        episodes: the robustness outcomes' perturbed episodes per perturbation.
        seed: the robustness outcomes' seed.
    """

    runs: tuple[OutcomeRun, ...]
    episodes: int
    seed: int

    def failed(self, reason: str) -> OutcomeResults:
        """The results of a task whose worker died: every group of every run fails with ``reason``."""
        return OutcomeResults(
            tuple(GroupOutcome(run.run_key, g, None, reason, None) for run in self.runs for g in run.groups)
        )


@dataclass(frozen=True)
class GroupOutcome:
    """One outcome group of a run: its flat columns (``to_dict()``), or the one-line ``error``."""

    run_key: str
    group: str
    values: dict[str, Any] | None
    error: str | None
    wall_time_s: float | None


@dataclass(frozen=True)
class OutcomeResults:
    """What :func:`compute_outcomes` returns: one :class:`GroupOutcome` per run and group of the task."""

    groups: tuple[GroupOutcome, ...]


Worker = Callable[[BatchJob], BatchOutcome] | Callable[[OutcomeJob], OutcomeResults]


@contextmanager
def _output_to(path: Path) -> Iterator[None]:
    """Sends this process's stdout and stderr, C++ output included, to ``path`` for a while.

    EvoGym prints from C++ and Python (banners, "SIMULATION UNSTABLE"); in a study those lines
    belong in the run's log, not across the driver's progress bar.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def failure_reason(err: Exception) -> str:
    """One line for the store: the exception and where it was raised."""
    last = traceback.extract_tb(err.__traceback__)[-1]
    return f"{type(err).__name__}: {err} at {Path(last.filename).name}:{last.lineno}"


def execute(batch: BatchJob) -> BatchOutcome:
    """Trains a batch in this process and packs each run's folder, the batch's output in every run's
    ``worker.log``. Never raises: a failure of the whole batch fails each of its runs with its reason."""
    from morphcomp.bodies.body import Body
    from morphcomp.training.backends import BatchRequest, get_backend
    from morphcomp.training.run_folder import BatchRun, pack_run_dir

    first = batch.runs[0]
    with tempfile.TemporaryDirectory(prefix=f"morphcomp-{batch.run_key[:24]}-") as tmp:
        log_path = Path(tmp) / WORKER_LOG
        runs = tuple(
            BatchRun(body=Body.from_grid(task.grid), seed=task.seed, out_dir=Path(tmp) / task.run_key)
            for task in batch.runs
        )
        request = BatchRequest(
            runs=runs,
            task=first.task,
            algo=first.algo,
            preset=first.preset,
            hidden=first.hidden,
            timesteps=first.timesteps,
            overrides=first.overrides,
            padding=batch.padding,
            progress=False,
            checkpoints=batch.checkpoints,
        )
        try:
            with _output_to(log_path):
                results = get_backend(batch.backend).train_batch(request)
        except Exception as err:  # the batch's failure must not stop the study; the reason is kept
            return batch.failed(failure_reason(err))
        outcomes = []
        for task, run, result in zip(batch.runs, runs, results, strict=True):
            payload = result.to_json()
            artefacts = b""
            if run.out_dir.exists():  # absent when writing that one folder failed
                shutil.copyfile(log_path, run.out_dir / WORKER_LOG)
                artefacts = pack_run_dir(run.out_dir)
            error = payload.get("error") if payload.get("status") != "done" else None
            outcomes.append(RunOutcome(task.run_key, payload, artefacts, error))
        return BatchOutcome(batch.run_key, tuple(outcomes))


def compute_outcomes(task: OutcomeJob) -> OutcomeResults:
    """Computes each run's outcome groups in this process, each in the simulator the run was trained
    on. Never raises: a group that fails (a diverged baseline, an unreadable run folder) fails alone."""
    from morphcomp.evaluation import outcomes

    compute = {
        "energy": lambda run_dir: outcomes.energy_outcomes(run_dir),
        "robustness": lambda run_dir: outcomes.robustness_outcomes(
            run_dir, episodes=task.episodes, seed=task.seed
        ),
        "transfer": outcomes.transfer_outcomes,
    }
    results = []
    with tempfile.TemporaryDirectory(prefix="morphcomp-outcomes-") as tmp:
        for run in task.runs:
            run_dir = Path(tmp) / run.run_key
            try:
                with tarfile.open(fileobj=BytesIO(run.artefacts), mode="r:") as tar:
                    tar.extractall(run_dir, filter="data")
            except (tarfile.TarError, OSError) as err:  # this run's folder fails this run only
                results += [
                    GroupOutcome(run.run_key, group, None, failure_reason(err), None) for group in run.groups
                ]
                continue
            for group in run.groups:
                start = time.perf_counter()
                try:
                    # EvoGym prints from C++; in a study that would cross the driver's progress bar.
                    with _output_to(Path(tmp) / WORKER_LOG):
                        values = compute[group](run_dir).to_dict()
                except Exception as err:  # one group's failure must not lose the others' values
                    results.append(GroupOutcome(run.run_key, group, None, failure_reason(err), None))
                    continue
                results.append(GroupOutcome(run.run_key, group, values, None, time.perf_counter() - start))
    return OutcomeResults(tuple(results))
