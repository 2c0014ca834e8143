"""Worker functions for the executor tests; module-level so that worker processes can import them."""

from __future__ import annotations

import os
import signal

from morphcomp.executors import BatchOutcome, BatchTask, RunOutcome, RunTask, execute_batch, execute_run


def crash_for_width_8(task: RunTask) -> RunOutcome:
    """Kills its own process, as a segfaulting simulator would, for every run of the 8-wide controller."""
    if task.hidden == (8,):
        os.kill(os.getpid(), signal.SIGKILL)
    return execute_run(task)


def crash_batch_with_width_8(batch: BatchTask) -> BatchOutcome:
    """The fast backend's version: kills the process of the batch of the 8-wide controller."""
    if batch.runs[0].hidden == (8,):
        os.kill(os.getpid(), signal.SIGKILL)
    return execute_batch(batch)
