"""Child processes that never import code from the working folder.

``python -c CODE`` puts the working folder first on ``sys.path``, so a study folder someone sends
you, holding a ``json.py`` or a ``multiprocessing/__init__.py``, would run its own code in every
child started while you ``cd`` into it: the report's GIF child, the forkserver of the local
executor, Ray's workers (Ray adds the driver's working folder to its workers' path) and the Ray
watchdog. Python 3.11's safe-path mode (``-P``, ``PYTHONSAFEPATH``) leaves it off; this module
starts every child that way.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

SAFE_PATH_VARIABLE = "PYTHONSAFEPATH"


def python_command(*args: str) -> list[str]:
    """The command line of a Python child in safe-path mode: ``[python, -P, *args]``."""
    return [sys.executable, "-P", *args]


def protect_command_process() -> None:
    """For the ``morphcomp`` command's own process: every Python child it starts, directly or
    through a library, runs in safe-path mode, and its own path holds no working folder
    (``python -m morphcomp`` puts it there, and multiprocessing hands the path to its children)."""
    os.environ[SAFE_PATH_VARIABLE] = "1"
    here = os.getcwd()
    sys.path[:] = [entry for entry in sys.path if entry not in ("", ".", here)]


@contextmanager
def safe_path_environment() -> Iterator[None]:
    """While inside, processes started inherit ``PYTHONSAFEPATH=1`` (for a library that starts its
    own Python children, such as multiprocessing's forkserver or Ray's raylet)."""
    before = os.environ.get(SAFE_PATH_VARIABLE)
    os.environ[SAFE_PATH_VARIABLE] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(SAFE_PATH_VARIABLE, None)
        else:
            os.environ[SAFE_PATH_VARIABLE] = before


@contextmanager
def working_folder(path: str) -> Iterator[None]:
    """Runs the block in the folder ``path`` and returns to the previous one after it."""
    before = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(before)
