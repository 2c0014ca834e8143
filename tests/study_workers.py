"""Worker functions for the executor tests; module-level so that worker processes can import them."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from morphcomp.studies.workers import BatchJob, BatchOutcome, execute


def crash_for_width_8(batch: BatchJob) -> BatchOutcome:
    """Kills its own process, as a segfaulting simulator would, for every batch of the 8-wide
    controller (a single run on the EvoGym backend, a task's whole batch on the fast one)."""
    if batch.runs[0].hidden == (8,):
        os.kill(os.getpid(), signal.SIGKILL)
    return execute(batch)


def record_pids_then_sleep(batch: BatchJob) -> BatchOutcome:
    """Writes "PID PARENT_PID" to $MORPHCOMP_TEST_PID_FILE, then sleeps: a batch still training
    when its driver is killed."""
    path = Path(os.environ["MORPHCOMP_TEST_PID_FILE"])
    path.with_suffix(".tmp").write_text(f"{os.getpid()} {os.getppid()}")
    path.with_suffix(".tmp").replace(path)
    time.sleep(600)
    return batch.failed("slept through the test")


def _study_run_dying_after(method: str, argv: list[str]) -> None:
    """``morphcomp study run ARGV`` whose driver SIGKILLs itself right after its first call of
    ``StudyStore.<method>`` returns."""
    from morphcomp.cli import main
    from morphcomp.studies import store

    original = getattr(store.StudyStore, method)

    def call_then_die(self: store.StudyStore, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGKILL)

    setattr(store.StudyStore, method, call_then_die)
    main(["study", "run", *argv])


def study_run_dying_after_the_first_run_folder(argv: list[str]) -> None:
    """Dies right after the first run folder is renamed into place, before the store's transaction
    marks the run done: the one instant of complete_run where the folder and the store disagree."""
    _study_run_dying_after("_write_run_dir", argv)


def study_run_dying_after_the_first_outcome(argv: list[str]) -> None:
    """Dies right after the outcome stage commits its first outcome group: the other group of that
    run is computed but not committed, and the other runs' outcomes are in flight in their workers."""
    _study_run_dying_after("record_outcome", argv)


def study_run_dying_after_the_first_done_run(argv: list[str]) -> None:
    """Dies right after the store commits its first done run: a study stopped part-way through
    training, before its outcome stage."""
    _study_run_dying_after("complete_run", argv)


def codesign_dying_after_done_runs(argv: list[str]) -> None:
    """``morphcomp codesign ARGV`` whose driver SIGKILLs itself right after the store commits its
    ``$MORPHCOMP_TEST_KILL_AFTER``-th done run: with that one past the first generation, the second
    is cut mid-way, some of its children committed and the others in flight."""
    from morphcomp.cli import main
    from morphcomp.studies import store

    original = store.StudyStore.complete_run
    limit = int(os.environ["MORPHCOMP_TEST_KILL_AFTER"])
    done = 0

    def complete_then_maybe_die(self: store.StudyStore, *args: object, **kwargs: object) -> None:
        nonlocal done
        original(self, *args, **kwargs)
        done += 1
        if done == limit:
            os.kill(os.getpid(), signal.SIGKILL)

    store.StudyStore.complete_run = complete_then_maybe_die  # type: ignore[method-assign]
    main(["codesign", *argv])
