"""Worker functions for the executor tests; module-level so that worker processes can import them."""

from __future__ import annotations

import os
import signal

from morphcomp.executors import RunOutcome, RunTask, execute_run


def crash_for_width_8(task: RunTask) -> RunOutcome:
    """Kills its own process, as a segfaulting simulator would, for every run of the 8-wide controller."""
    if task.hidden == (8,):
        os.kill(os.getpid(), signal.SIGKILL)
    return execute_run(task)
