"""Worker functions for the executor tests; module-level so that worker processes can import them."""

from __future__ import annotations

import os
import signal

from morphcomp.workers import BatchOutcome, BatchTask, execute


def crash_for_width_8(batch: BatchTask) -> BatchOutcome:
    """Kills its own process, as a segfaulting simulator would, for every batch of the 8-wide
    controller (a single run on the EvoGym backend, a task's whole batch on the fast one)."""
    if batch.runs[0].hidden == (8,):
        os.kill(os.getpid(), signal.SIGKILL)
    return execute(batch)


def study_run_dying_after_the_first_run_folder(argv: list[str]) -> None:
    """``morphcomp study run ARGV`` whose driver SIGKILLs itself right after the first run folder is
    renamed into place, before the store's transaction marks the run done: the one instant of
    complete_run where the folder and the store disagree."""
    from morphcomp import store
    from morphcomp.cli import main

    write_run_dir = store.StudyStore._write_run_dir

    def write_then_die(self: store.StudyStore, run_key: str, artefacts: bytes) -> None:
        write_run_dir(self, run_key, artefacts)
        os.kill(os.getpid(), signal.SIGKILL)

    store.StudyStore._write_run_dir = write_then_die
    main(["study", "run", *argv])


def study_run_dying_after_the_first_outcome(argv: list[str]) -> None:
    """``morphcomp study run ARGV`` whose driver SIGKILLs itself right after the outcome stage commits
    its first outcome group: the other group of that run is computed but not committed, and the
    other runs' outcomes are in flight in their workers."""
    from morphcomp import store
    from morphcomp.cli import main

    record_outcome = store.StudyStore.record_outcome

    def record_then_die(self: store.StudyStore, *args: object, **kwargs: object) -> None:
        record_outcome(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGKILL)

    store.StudyStore.record_outcome = record_then_die
    main(["study", "run", *argv])


def study_run_dying_after_the_first_done_run(argv: list[str]) -> None:
    """``morphcomp study run ARGV`` whose driver SIGKILLs itself right after the store commits its
    first done run: a study stopped part-way through training, before its outcome stage."""
    from morphcomp import store
    from morphcomp.cli import main

    complete_run = store.StudyStore.complete_run

    def complete_then_die(self: store.StudyStore, *args: object, **kwargs: object) -> None:
        complete_run(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGKILL)

    store.StudyStore.complete_run = complete_then_die
    main(["study", "run", *argv])
