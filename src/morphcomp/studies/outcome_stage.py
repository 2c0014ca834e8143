"""The outcome stage of a study: the outcomes beyond fitness of each done run (docs/outcomes.md).

It runs after a study's runs are trained, when the spec's ``[outcomes]`` table enables a group.
Its unit of work (:class:`~morphcomp.studies.workers.OutcomeJob`: committed run folders as tars, and the
groups still to compute) is one done run, or for a batched backend up to :data:`RUNS_PER_BATCHED_JOB`
runs of one task and controller (a training batch's, whose simulator shapes they share, so that
its worker compiles the simulator once for them); the study's executor schedules it on
:func:`~morphcomp.studies.workers.compute_outcomes`. Each group's result is committed to the store's
``outcomes`` table in its own transaction, so a study killed during the stage resumes with every
committed group kept and only the others computed; a group that failed is tried again while it
has attempts left (``max_attempts``).
"""

from __future__ import annotations

from collections.abc import Callable, Collection

from morphcomp.errors import MorphcompError, first_line
from morphcomp.studies.spec import OutcomesSpec
from morphcomp.studies.store import StudyStore
from morphcomp.studies.workers import GroupOutcome, OutcomeJob, OutcomeResults, OutcomeRun
from morphcomp.training.run_folder import pack_run_dir

Schedule = Callable[..., None]
"""An executor's ``run(tasks, *, on_start, on_outcome)``."""

RUNS_PER_BATCHED_JOB = 4
"""The most runs a batched backend's job holds. A job's groups are committed when its worker ends,
so this bounds what a kill loses (a BidirectionalWalker-v0 transfer takes about 40 s a run), and it
splits a training batch over the executor's workers: EvoGym's episodes use one core each. Each job
compiles the fast simulator once, for a few seconds, against minutes of episodes."""


def run_outcome_stage(
    store: StudyStore,
    outcomes: OutcomesSpec,
    *,
    schedule: Schedule,
    max_attempts: int,
    batched: bool,
    write: Callable[[str], None] = print,
    run_keys: Collection[str] | None = None,
    on_progress: Callable[[int, int], None] = lambda _done, _total: None,
) -> None:
    """Computes every enabled outcome group not yet done for the store's done runs (or for those
    of them in ``run_keys``: a co-design measures only its retrained elites).

    Args:
        store: the study's store, opened by its driver.
        outcomes: the spec's ``[outcomes]``.
        schedule: an executor's ``run``, with :func:`~morphcomp.studies.workers.compute_outcomes` as its
            worker: the study's, with one worker per core unless the spec says (not the batched
            backend's one batch at a time, :func:`~morphcomp.studies.driver.training_executor`).
        max_attempts: how often a group may be computed before it stays failed.
        batched: group the runs of a task and controller into jobs of up to
            :data:`RUNS_PER_BATCHED_JOB` (a batched backend's).
        write: where a failure's line goes (the driver's progress bar).
        on_progress: called with (groups committed, groups to compute) once the refused runs'
            groups are (as the stage starts) and after each job, for a progress bar; a retry of
            failed groups starts a new count.
    """
    groups = outcomes.groups
    while todo := [
        (key, group)
        for key, group in store.outcomes_to_compute(groups, max_attempts)
        if run_keys is None or key in run_keys
    ]:
        by_run: dict[str, list[str]] = {}
        for run_key, group in todo:
            by_run.setdefault(run_key, []).append(group)
        tasks, refused = _tasks(store, by_run, outcomes, batched=batched)
        committed = 0

        def on_outcome(results: OutcomeResults) -> None:
            nonlocal committed
            for result in results.groups:
                store.record_outcome(
                    result.run_key,
                    result.group,
                    values=result.values,
                    error=result.error,
                    wall_time_s=result.wall_time_s,
                )
                if result.error is not None:
                    write(f"{result.group} outcomes of run {result.run_key} failed: {result.error}")
            committed += len(results.groups)
            on_progress(committed, len(todo))

        on_outcome(refused)
        schedule(tasks, on_start=lambda _task: None, on_outcome=on_outcome)


def _tasks(
    store: StudyStore, by_run: dict[str, list[str]], outcomes: OutcomesSpec, *, batched: bool
) -> tuple[list[OutcomeJob], OutcomeResults]:
    """The tasks of the runs ``by_run`` (run key: its groups still to do), in run order, and the
    failed groups of the runs whose folders cannot be sent (a key that is a path, a symbolic link
    inside): their damage fails those runs' outcomes only, never their batch-mates'. A batched
    backend's runs of one task and controller go in jobs of up to :data:`RUNS_PER_BATCHED_JOB`."""
    rows = {row.run_key: row for row in store.runs("done")}
    tasks: dict[tuple[str, ...], list[OutcomeRun]] = {}
    refused = []
    for run_key, groups in by_run.items():
        key = (rows[run_key].task, rows[run_key].controller) if batched else (run_key,)
        try:
            folder = pack_run_dir(store.run_dir(run_key))
        except (MorphcompError, OSError) as err:
            refused += [GroupOutcome(run_key, group, None, first_line(err), None) for group in groups]
            continue
        tasks.setdefault(key, []).append(OutcomeRun(run_key=run_key, groups=tuple(groups), artefacts=folder))
    step = RUNS_PER_BATCHED_JOB  # a key of a backend that does not batch holds one run anyway
    work = [
        OutcomeJob(runs=tuple(runs[start : start + step]), episodes=outcomes.episodes, seed=outcomes.seed)
        for runs in tasks.values()
        for start in range(0, len(runs), step)
    ]
    return work, OutcomeResults(tuple(refused))
