"""A fast batch's progress file (``progress.json`` beside its checkpoint): the update it has reached,
written every few seconds so that ``morphcomp study status`` and the study's bar can show a batch
in flight (:func:`write_progress`, :func:`read_progress`)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from morphcomp.fileio import atomic_write_text

PROGRESS_FILE = "progress.json"


PROGRESS_EVERY_S = 5.0
"""How often the progress file is rewritten while a batch trains (and at each checkpoint)."""


@dataclass(frozen=True, kw_only=True)
class BatchProgress:
    """How far a batch is, from its progress file.

    Args:
        batch: the batch's folder name (in a study, its batch key).
        update: updates done when the file was written.
        updates: the batch's updates in all.
        lanes: runs training in the batch.
        timesteps: env steps per run done; ``timesteps_total`` the run's budget in whole rollouts.
        checkpoint_update: the update of the last checkpoint (where a kill resumes), or None.
        written_at: when the file was written (``time.time()``).
    """

    batch: str
    update: int
    updates: int
    lanes: int
    timesteps: int
    timesteps_total: int
    checkpoint_update: int | None
    written_at: float


def write_progress(
    folder: Path,
    *,
    update: int,
    updates: int,
    lanes: int,
    steps_per_update: int,
    checkpoint_update: int | None,
) -> None:
    """Rewrites ``folder/progress.json`` atomically."""
    atomic_write_text(
        Path(folder) / PROGRESS_FILE,
        json.dumps(
            {
                "update": update,
                "updates": updates,
                "lanes": lanes,
                "timesteps": update * steps_per_update,
                "timesteps_total": updates * steps_per_update,
                "checkpoint_update": checkpoint_update,
                "written_at": time.time(),
            }
        )
        + "\n",
    )


def read_progress(folder: Path) -> BatchProgress | None:
    """The progress file of a batch's folder; None where there is none or it cannot be read (it is
    rewritten every few seconds, and only informs)."""
    folder = Path(folder)
    if (folder / PROGRESS_FILE).is_symlink():
        return None
    try:
        data = json.loads((folder / PROGRESS_FILE).read_text())
        return BatchProgress(
            batch=folder.name,
            update=int(data["update"]),
            updates=int(data["updates"]),
            lanes=int(data["lanes"]),
            timesteps=int(data["timesteps"]),
            timesteps_total=int(data["timesteps_total"]),
            checkpoint_update=None if data["checkpoint_update"] is None else int(data["checkpoint_update"]),
            written_at=float(data["written_at"]),
        )
    except (OSError, ValueError, TypeError, KeyError, OverflowError, RecursionError):
        # ValueError covers bad JSON and text; OverflowError an Infinity where a count belongs.
        return None
