"""The one worker of a study: it trains a batch of runs and hands back their outcomes.

A study's unit of work is a :class:`BatchTask`: the runs of one task, algorithm, preset,
architecture and budget that its backend (:mod:`morphcomp.control.backends`) trains together. For
the ``evogym`` backend a batch is a single run; for ``fast`` it is every body and seed of a task
and architecture. :func:`execute` trains a batch into a private temporary folder and returns each
run's result and files (as a tar); it writes nothing into the study, so the driver stays the only
writer and workers on other machines need no shared file system. The executors
(:mod:`morphcomp.executors`) only schedule batches.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

WORKER_LOG = "worker.log"

# What every batch imports; a worker process forked from a server that has them loaded skips that.
PRELOAD_MODULES = ("torch", "stable_baselines3", "evogym.envs", "morphcomp.control")


@dataclass(frozen=True, kw_only=True)
class RunTask:
    """Everything a worker needs to train one run; picklable and small.

    Args:
        run_key: the run's id in the store.
        grid: the body's material codes.
        task: EvoGym task id.
        algo, preset: training algorithm and hyperparameter preset.
        hidden: the controller's hidden sizes.
        timesteps: training budget; None for the preset's.
        seed: the run's seed.
        overrides: hyperparameter overrides.
    """

    run_key: str
    grid: list[list[int]]
    task: str
    algo: str
    preset: str
    hidden: tuple[int, ...]
    timesteps: int | None
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RunOutcome:
    """One run's outcome: ``result`` is run.json's content (None if the run failed before training
    produced one), ``artefacts`` the run folder as a tar, ``error`` a one-line reason."""

    run_key: str
    result: dict[str, Any] | None
    artefacts: bytes
    error: str | None


@dataclass(frozen=True, kw_only=True)
class BatchTask:
    """Runs that one worker trains together; they share task, algorithm, preset, architecture and budget.

    Args:
        run_key: the batch's id (the run's own key for a batch of one).
        backend: the :mod:`morphcomp.control.backends` name that trains it.
        runs: the runs.
        padding: the batched simulator's array sizes (those of the whole planned group, so that
            a retrained batch computes the same), or None.
    """

    run_key: str
    backend: str
    runs: tuple[RunTask, ...]
    padding: dict[str, int] | None = None

    def failed(self, reason: str) -> BatchOutcome:
        """The outcome of a batch whose worker died or failed: every run fails with ``reason``."""
        return BatchOutcome(self.run_key, tuple(RunOutcome(t.run_key, None, b"", reason) for t in self.runs))


@dataclass(frozen=True)
class BatchOutcome:
    """What a worker returns: one :class:`RunOutcome` per run of the batch, in order."""

    run_key: str
    outcomes: tuple[RunOutcome, ...]


Worker = Callable[[BatchTask], BatchOutcome]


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


def execute(batch: BatchTask) -> BatchOutcome:
    """Trains a batch in this process and packs each run's folder, the batch's output in every run's
    ``worker.log``. Never raises: a failure of the whole batch fails each of its runs with its reason."""
    from morphcomp.body import Body
    from morphcomp.control.backends import BatchRequest, get_backend
    from morphcomp.control.run_folder import BatchRun
    from morphcomp.store import pack_run_dir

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
