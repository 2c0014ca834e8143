"""Running a study: bodies, the store, the executor, and the study's status.

:func:`run_study` runs (or resumes) the runs a :class:`~morphcomp.studies.spec.StudySpec` plans, in
batches that its backend (:mod:`morphcomp.training.backends`) forms, and records each outcome in
the study's store (:mod:`morphcomp.studies.store`). A fast batch checkpoints into
``STUDY_DIR/.checkpoints/<batch>/`` (:mod:`morphcomp.training.batch_checkpoint`), so a batch cut
short resumes where it was; the folder goes once the batch's runs are committed. Then, where the
spec enables outcomes, :func:`~morphcomp.studies.outcome_stage.run_outcome_stage` computes them per run.
:func:`study_status` reads the progress of a study, running or not, down to the updates of a
running batch. Its dataset is :mod:`morphcomp.dataset`'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import threading
import tomllib
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from morphcomp import __version__
from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import compute_metrics
from morphcomp.errors import MorphcompError
from morphcomp.studies.executors import Executor, LocalExecutor, RayExecutor
from morphcomp.studies.outcome_stage import run_outcome_stage
from morphcomp.studies.schema import stored_json
from morphcomp.studies.spec import (
    ExecutorSpec,
    RunPlan,
    SpecError,
    StudySpec,
    controller_name,
    parse_executor,
    plan_runs,
)
from morphcomp.studies.store import StudyStore
from morphcomp.studies.workers import BatchJob, BatchOutcome, RunOutcome, Worker, compute_outcomes, execute
from morphcomp.training.backends import EVOGYM, TrainingBackend, get_backend
from morphcomp.training.batch_checkpoint import DEFAULT_EVERY_S, CheckpointSchedule
from morphcomp.training.batch_progress import BatchProgress, read_progress

if TYPE_CHECKING:
    from tqdm import tqdm

CHECKPOINTS_DIR = ".checkpoints"
"""The folder of a study holding one checkpoint folder per batch in training, named by its key."""


@dataclass(frozen=True)
class StudyBody:
    """A body of a study, with its MAP-Elites cell (None for bodies from a folder)."""

    body: Body
    cell: tuple[int, ...] | None


def resolve_bodies(spec: StudySpec, study_dir: Path, *, progress: bool = True) -> list[StudyBody]:
    """The bodies a study trains on.

    MAP-Elites runs once; its archive is saved in ``STUDY_DIR/bodies/`` and reloaded on resume,
    so a resumed study trains exactly the bodies it started with.
    """
    if spec.bodies.source == "folder":
        assert spec.bodies.path is not None
        files = sorted(p for p in spec.bodies.path.iterdir() if p.suffix in (".json", ".npz"))
        if not files:
            raise SpecError(f'field "bodies.path": {spec.bodies.path} holds no .json or .npz body files')
        unique: dict[str, StudyBody] = {}
        for path in files:
            body = Body.load(path)
            unique.setdefault(body.key, StudyBody(body, None))
        chosen = sorted(unique.values(), key=lambda b: (compute_metrics(b.body).composite, b.body.text))
    else:
        from morphcomp.bodies.map_elites import Archive, MapElitesConfig, run_map_elites
        from morphcomp.plots.archive import draw_archive_figures

        archive_dir = study_dir / "bodies"
        if (archive_dir / "archive.json").exists():
            archive = Archive.load(archive_dir)
        else:
            archive = run_map_elites(MapElitesConfig.from_dict(spec.bodies.map_elites), progress=progress)
            archive.save(archive_dir, extras=draw_archive_figures)
        chosen = [StudyBody(elite.body, tuple(elite.cell)) for elite in archive.elites]
        chosen.sort(key=lambda b: (compute_metrics(b.body).composite, b.cell))
    return spread_subset(chosen, spec.bodies.max_bodies)


def spread_subset(bodies: list[StudyBody], limit: int | None) -> list[StudyBody]:
    """``limit`` bodies at evenly spaced positions of the list (all of them without a limit)."""
    if limit is None or limit >= len(bodies):
        return bodies
    if limit == 1:
        return [bodies[len(bodies) // 2]]
    step = (len(bodies) - 1) / (limit - 1)
    return [bodies[round(i * step)] for i in range(limit)]


@dataclass(frozen=True)
class OpenStudy:
    """A study's store, opened by its driver, and the runs its spec plans (in a stable order)."""

    store: StudyStore
    planned: list[RunPlan]


def add_planned_runs(store: StudyStore, planned: list[RunPlan]) -> None:
    """Records planned runs in the store (a run already there is kept as it is)."""
    store.add_runs(
        (t.run_key, Body.from_grid(t.grid).key, t.task, t.algo, controller_name(t.hidden), t.seed)
        for t in planned
    )


def open_study(spec: StudySpec, spec_text: str, study_dir: Path, *, progress: bool = True) -> OpenStudy:
    """Creates or reopens the store, refusing a different spec, and records the bodies and the runs."""
    store = StudyStore(study_dir, create=True)
    try:
        fitness_protocol = store.init_spec(
            spec_hash=spec.spec_hash,
            spec_text=spec_text,
            spec_json=json.dumps(spec.identity(), sort_keys=True),
            version=__version__,
            fitness_protocol=spec.fitness_protocol,
        )
        bodies = resolve_bodies(spec, study_dir, progress=progress)
        store.check_bodies([sb.body.key for sb in bodies])
        store.add_bodies(
            (sb.body.key, sb.body.text, sb.body.grid.tolist(), None if sb.cell is None else list(sb.cell),
             compute_metrics(sb.body).to_json())
            for sb in bodies
        )  # fmt: skip
        planned = plan_runs(spec, [sb.body for sb in bodies], fitness_protocol=fitness_protocol)
        add_planned_runs(store, planned)
    except BaseException:
        store.close()
        raise
    return OpenStudy(store, planned)


def batch_runs(
    backend: TrainingBackend,
    tasks: list[RunPlan],
    planned: list[RunPlan],
    *,
    checkpoints_dir: Path | None = None,
    checkpoint_every_s: float = DEFAULT_EVERY_S,
) -> list[BatchJob]:
    """The batches ``backend`` trains ``tasks`` in (see :meth:`TrainingBackend.batch_key`).

    A batch's simulator is padded for every planned run of its group, not only for the runs still
    to do, so that a batch retrained after an interruption runs the same arithmetic as the first.
    With ``checkpoints_dir``, a batched backend's batch checkpoints into its own folder there,
    named by the batch's key: a digest of its runs' keys, so a retry of the same runs resumes from
    it and a batch of other runs never sees it.
    """

    def key(task: RunPlan) -> tuple[str, ...]:
        return backend.batch_key(
            run_key=task.run_key, task=task.task, controller=controller_name(task.hidden)
        )

    planned_grids: dict[tuple[str, ...], list[np.ndarray]] = {}
    for task in planned:
        planned_grids.setdefault(key(task), []).append(np.asarray(task.grid))
    groups: dict[tuple[str, ...], list[RunPlan]] = {}
    for task in tasks:
        groups.setdefault(key(task), []).append(task)
    batches = []
    for group_key, runs in groups.items():
        first = runs[0]
        if not backend.batched:  # a batch of one run is known by the run's own key
            batch_key = first.run_key
        else:
            digest = hashlib.sha256("\n".join(r.run_key for r in runs).encode()).hexdigest()[:12]
            batch_key = (
                f"batch-{first.task}-{first.algo}-{controller_name(first.hidden)}-{len(runs)}runs-{digest}"
            )
        checkpoints = None
        if backend.batched and checkpoints_dir is not None:
            checkpoints = CheckpointSchedule(folder=checkpoints_dir / batch_key, every_s=checkpoint_every_s)
        batches.append(
            BatchJob(
                run_key=batch_key,
                backend=backend.name,
                runs=tuple(runs),
                padding=backend.padding(first.task, planned_grids[group_key]),
                checkpoints=checkpoints,
            )
        )
    return batches


def training_executor(spec: ExecutorSpec, backend: TrainingBackend) -> ExecutorSpec:
    """The executor that trains a study's batches: the spec's, except that a local one with no
    ``workers`` runs the backend's ``local_workers`` at a time where it has a number (a fast batch
    already uses every core). The outcome stage keeps the spec's own: its EvoGym episodes use a
    core each."""
    if spec.kind == "local" and spec.workers is None and backend.local_workers is not None:
        return dataclasses.replace(spec, workers=backend.local_workers)
    return spec


def make_executor(spec: ExecutorSpec, worker: Worker = execute) -> Executor:
    """The executor an :class:`ExecutorSpec` names."""
    if spec.kind == "ray":
        return RayExecutor(address=spec.ray_address, workers=spec.workers, worker=worker)
    return LocalExecutor(workers=spec.workers, worker=worker)


def train_runs(
    store: StudyStore,
    planned: list[RunPlan],
    *,
    backend: TrainingBackend,
    executor: ExecutorSpec,
    study_dir: Path,
    worker: Worker = execute,
    on_change: Callable[[], None] = lambda: None,
    on_run: Callable[[RunOutcome], None] = lambda outcome: None,
) -> None:
    """Trains the runs of ``planned`` that the store has still to start (pending, or failed with
    attempts left), batch by batch, committing each run's outcome as it arrives, until none is left.

    A batched backend's batch checkpoints into ``study_dir``'s checkpoint folder and resumes from it
    after a kill; the checkpoint is removed once all of the batch's runs are committed. ``on_change``
    is called when a batch starts or ends, ``on_run`` with each run's outcome once committed.
    """
    by_key = {t.run_key: t for t in planned}
    # Absolute: a worker may run in another working folder (Ray's start in a neutral one).
    checkpoints_dir = Path(os.path.abspath(study_dir)) / CHECKPOINTS_DIR

    def on_start(batch: BatchJob) -> None:
        for task in batch.runs:
            store.mark_running(task.run_key)
        on_change()

    def on_outcome(outcome: BatchOutcome) -> None:
        for run in outcome.outcomes:
            if run.result is not None:
                store.complete_run(run.run_key, run.result, run.artefacts)
            else:
                store.mark_failed(run.run_key, run.error or "unknown failure")
            on_run(run)
        # Every run trained to its end and is committed: the batch's checkpoint has served. (A
        # batch whose worker died keeps it, for its retry to resume from.)
        if all(run.result is not None for run in outcome.outcomes):
            shutil.rmtree(checkpoints_dir / outcome.run_key, ignore_errors=True)
            with suppress(OSError):  # not empty while other batches train
                checkpoints_dir.rmdir()
        on_change()

    while True:
        todo = [
            by_key[row.run_key] for row in store.runs_to_start(executor.max_attempts) if row.run_key in by_key
        ]
        if not todo:
            return
        batches = batch_runs(
            backend,
            todo,
            planned,
            checkpoints_dir=checkpoints_dir,
            checkpoint_every_s=executor.checkpoint_every_s,
        )
        make_executor(executor, worker).run(batches, on_start=on_start, on_outcome=on_outcome)


def run_study(
    spec: StudySpec,
    spec_text: str,
    study_dir: Path,
    *,
    executor: ExecutorSpec | None = None,
    progress: bool = True,
    worker: Worker = execute,
    train: bool = True,
) -> dict[str, int]:
    """Runs (or resumes) a study until every run is done or out of attempts; returns status counts.

    The outcome stage follows the training, for every done run whose outcomes are not yet computed.

    Args:
        spec: the validated spec.
        spec_text: its TOML text, kept in the store for the report.
        study_dir: the study folder; an existing one resumes if its spec is the same.
        executor: how to run; default the spec's own executor section.
        progress: show a progress bar of runs.
        worker: the function each worker runs on a batch (tests substitute one that crashes).
        train: False to start no run and only compute the outcomes of the runs done so far (a
            study stopped part-way then has them, and its run folders' policies have served).
    """
    from tqdm import tqdm

    backend = get_backend(spec.backend)
    outcomes_executor = executor or spec.executor
    executor = training_executor(outcomes_executor, backend)
    study_dir = Path(study_dir)
    opened = open_study(spec, spec_text, study_dir, progress=progress)
    with opened.store as store:
        store.recover_interrupted()
        counts = store.counts()
        bar = tqdm(
            total=sum(counts.values()),
            initial=counts["done"],
            desc=f"study {spec.name}",
            unit="run",
            disable=not progress,
            dynamic_ncols=True,
        )

        ticker = BatchTicker(bar, study_dir)

        def on_run(outcome: RunOutcome) -> None:
            if outcome.result is not None and outcome.result.get("status") == "done":
                bar.update(1)
            else:
                bar.write(f"run {outcome.run_key} failed: {outcome.error}")

        try:
            if progress:
                ticker.start()
            if train:
                train_runs(
                    store,
                    opened.planned,
                    backend=backend,
                    executor=executor,
                    study_dir=study_dir,
                    worker=worker,
                    on_change=lambda: ticker.show(_postfix(store)),
                    on_run=on_run,
                )
            if spec.outcomes.groups:
                bar.set_description_str(f"study {spec.name}: outcomes")
                run_outcome_stage(
                    store,
                    spec.outcomes,
                    schedule=make_executor(outcomes_executor, compute_outcomes).run,
                    max_attempts=executor.max_attempts,
                    batched=backend.batched,
                    write=bar.write,
                    on_progress=lambda done, total: ticker.show(f"{done}/{total} outcome groups committed"),
                )
        finally:
            ticker.stop()
            bar.close()
        return store.counts()


class BatchTicker:
    """Keeps the study bar's postfix current with the training batches' updates.

    A batch of a batched backend trains all its runs together for many minutes, so the bar, which
    counts finished runs, would otherwise stand still; a thread rereads the batches' progress files
    (:func:`batch_progress`) every ``every_s`` seconds and appends them to the run counts.

    Args:
        bar: the study's tqdm bar.
        study_dir: the study folder, whose checkpoint folder holds one subfolder per batch.
        every_s: seconds between two refreshes.
    """

    def __init__(self, bar: tqdm, study_dir: Path, *, every_s: float = 5.0) -> None:
        self._bar, self._study_dir, self._every_s = bar, Path(study_dir), every_s
        self._counts = ""
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None
        # Held while a line is built and shown, so a tick cannot show counts older than show()'s.
        self._lock = threading.Lock()

    def line(self) -> str:
        """The run counts, then each batch as ``<task>-<algo>-<controller>: update U/N``."""
        batches = [
            f"{_batch_label(p.batch)}: update {p.update}/{p.updates}" for p in batch_progress(self._study_dir)
        ]
        return " | ".join([self._counts, *batches]) if self._counts else " | ".join(batches)

    def show(self, counts: str) -> None:
        """Records the run counts (from the store, on the caller's thread) and refreshes the bar."""
        with self._lock:
            self._counts = counts
            self._refresh()

    def start(self) -> None:
        """Starts the thread that refreshes the bar every ``every_s`` seconds."""
        self._thread = threading.Thread(target=self._tick, name="study-progress", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stops that thread, if it was started, and waits for it."""
        self._stopped.set()
        if self._thread is not None:
            self._thread.join()

    def _tick(self) -> None:
        while not self._stopped.wait(self._every_s):
            with self._lock:
                self._refresh()

    def _refresh(self) -> None:
        self._bar.set_postfix_str(self.line(), refresh=True)


def _batch_label(batch_key: str) -> str:
    """``batch-Walker-v0-ppo-256x256-81runs-ebf0b3c09af9`` as ``Walker-v0-ppo-256x256-81runs``."""
    label = batch_key.removeprefix("batch-")
    stem, _, digest = label.rpartition("-")
    return stem if stem and all(c in "0123456789abcdef" for c in digest) else label


def _postfix(store: StudyStore) -> str:
    counts = store.counts()
    return f"running={counts['running']} failed={counts['failed']} pending={counts['pending']}"


@dataclass(frozen=True)
class StudyStatus:
    """Counts, an ETA and failures of a study.

    Attributes:
        name: the study's name.
        counts: runs per status.
        mean_run_s: mean wall time of done runs (None before the first).
        eta_s: remaining batches × mean_run_s / workers: a batch is one run, or for a batched
            backend (fast) a task and architecture, whose runs train together; None before the
            first done run.
        workers: the worker count the ETA assumes.
        remaining_batches: batches still to train, running ones included (for a backend that does not
            batch, each run is its own batch, so this counts runs).
        batched: whether the backend trains a task × architecture's runs together, so that
            ``mean_run_s`` is the wall time of a whole batch.
        failures: (run_key, attempts, error) of failed runs.
        batches: the progress of each batch with a checkpoint folder: one training, or one cut
            short that will resume from its last checkpoint.
    """

    name: str
    counts: dict[str, int]
    mean_run_s: float | None
    eta_s: float | None
    workers: int
    remaining_batches: int
    batched: bool
    failures: list[tuple[str, int, str | None]]
    batches: list[BatchProgress] = field(default_factory=list)


def study_status(study_dir: Path) -> StudyStatus:
    """Reads a study's progress from its store (it may be running at the same time)."""
    with StudyStore(Path(study_dir)) as store:
        spec_json = stored_json(store, store.get_meta("spec_json") or "{}", "the recorded spec_json")
        if not isinstance(spec_json, dict):
            raise MorphcompError(
                f"{store.db_path}: the recorded spec_json is not a table; restore it from a backup"
            )
        executor = _recorded_executor(store.get_meta("spec_text") or "")
        counts = store.counts()
        walls = [row["wall_time_s"] for row in store.done_rows() if row["wall_time_s"] is not None]
        failures = [(r.run_key, r.attempts, r.error) for r in store.runs("failed")]
        to_start = store.runs_to_start(executor.max_attempts)
        running = store.runs("running")
    mean = sum(walls) / len(walls) if walls else None
    backend = get_backend(spec_json.get("backend", EVOGYM))
    # A batch's runs train together, each taking the batch's whole wall time.
    workers = executor.workers or backend.local_workers or os.cpu_count() or 1
    remaining = len(
        {
            backend.batch_key(run_key=r.run_key, task=r.task, controller=r.controller)
            for r in [*to_start, *running]
        }
    )
    eta = None if mean is None else remaining * mean / workers
    return StudyStatus(
        name=spec_json.get("name", "?"),
        counts=counts,
        mean_run_s=mean,
        eta_s=eta,
        workers=workers,
        remaining_batches=remaining,
        batched=backend.batched,
        failures=failures,
        batches=batch_progress(Path(study_dir)),
    )


def batch_progress(study_dir: Path) -> list[BatchProgress]:
    """How far each batch with a checkpoint folder in the study is, by batch key."""
    folder = Path(study_dir) / CHECKPOINTS_DIR
    try:
        batches = sorted(path for path in folder.iterdir() if path.is_dir())
    except OSError:  # none yet, or removed by the driver as its last batch was committed
        return []
    found = (read_progress(path) for path in batches)
    return [progress for progress in found if progress is not None]


def _recorded_executor(spec_text: str) -> ExecutorSpec:
    """The executor section of the spec the study was started with (defaults if unreadable)."""
    try:
        return parse_executor(tomllib.loads(spec_text).get("executor", {}))
    except (tomllib.TOMLDecodeError, SpecError):
        return ExecutorSpec()
