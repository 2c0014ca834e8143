"""The tables of a study's store (``study.sqlite``), as SQL. :class:`morphcomp.studies.store.StudyStore`
creates them in a new study and checks them in an existing one (:func:`check_schema`); changing
one is a new :data:`SCHEMA_VERSION`.

Tables:
    meta     key/value: spec hash, spec text, creation time, morphcomp version.
    bodies   one row per body: key, text, grid, MAP-Elites cell, metrics.
    runs     one row per run: key (body, task, algo, controller, seed), status
             (pending/running/done/failed), attempts, interruptions, error, times.
    results  one row per done run: fitness, final_return, dims, FLOPs, throughput, full run.json.
    evals    evaluation curve points (run_key, timestep, mean_return).
    outcomes one row per done run and outcome group (``energy``, ``robustness``; see
             docs/outcomes.md) once computed: status (done/failed), attempts, the group's flat
             columns as JSON (null for NaN), error, wall time. A store made before outcomes
             existed gains the (empty) table when its driver next opens it.
"""

from __future__ import annotations

import json
import re
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING, Any

from morphcomp.errors import MorphcompError, first_line

if TYPE_CHECKING:
    from morphcomp.studies.store import StudyStore

STATUSES = ("pending", "running", "done", "failed")
SCHEMA_VERSION = 1
TABLES = ("meta", "bodies", "runs", "results", "evals")
"""The tables every study store has; ``outcomes`` may be missing from one that predates it."""
OUTCOMES_TABLE = """
CREATE TABLE IF NOT EXISTS outcomes (
    run_key TEXT NOT NULL REFERENCES runs(run_key),
    outcome_group TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('done', 'failed')),
    attempts INTEGER NOT NULL,
    values_json TEXT,
    error TEXT,
    wall_time_s REAL,
    computed_at REAL NOT NULL,
    PRIMARY KEY (run_key, outcome_group)
);
"""

SCHEMA = (
    """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS bodies (
    body_key TEXT PRIMARY KEY,
    body_text TEXT NOT NULL,
    grid_json TEXT NOT NULL,
    cell_json TEXT,
    metrics_json TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS runs (
    run_key TEXT PRIMARY KEY,
    body_key TEXT NOT NULL REFERENCES bodies(body_key),
    task TEXT NOT NULL,
    algo TEXT NOT NULL,
    controller TEXT NOT NULL,
    seed INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('pending', 'running', 'done', 'failed')),
    attempts INTEGER NOT NULL DEFAULT 0,
    interruptions INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    started_at REAL,
    finished_at REAL,
    UNIQUE (body_key, task, algo, controller, seed)
);
CREATE TABLE IF NOT EXISTS results (
    run_key TEXT PRIMARY KEY REFERENCES runs(run_key),
    fitness REAL,
    final_return REAL,
    obs_dim INTEGER,
    act_dim INTEGER,
    flops INTEGER,
    log2_flops REAL,
    timesteps INTEGER,
    wall_time_s REAL,
    env_steps_per_s REAL,
    unstable_count INTEGER,
    result_json TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS evals (
    run_key TEXT NOT NULL REFERENCES runs(run_key),
    timestep INTEGER NOT NULL,
    mean_return REAL NOT NULL,
    PRIMARY KEY (run_key, timestep)
);
"""
    + OUTCOMES_TABLE
)


def check_schema(db: sqlite3.Connection, db_path: Path) -> None:
    """Refuses a database that is corrupt, not a study's, or of another schema version."""
    try:
        problems = [row[0] for row in db.execute("PRAGMA quick_check")]
        tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        version = db.execute("PRAGMA user_version").fetchone()[0]
    except sqlite3.DatabaseError as err:
        problems = [str(err)]
    if problems != ["ok"]:
        raise MorphcompError(
            f"{db_path} is corrupt or not a database ({problems[0]}): restore it from a backup, "
            f"or remove {db_path.parent} to start the study afresh"
        )
    missing = sorted(set(TABLES) - tables)
    if missing:
        raise MorphcompError(
            f"{db_path} is an SQLite database but not a morphcomp study (no table "
            f"{', '.join(missing)}): point at a study folder, or choose a new --out"
        )
    # Stores written before the version was recorded have user_version 0 and the same schema.
    if version not in (0, SCHEMA_VERSION):
        raise MorphcompError(
            f"{db_path} has store schema version {version}, this morphcomp reads version "
            f"{SCHEMA_VERSION}: use the morphcomp that wrote it"
        )


# A run's or batch's key as the planner makes them (body key, task, algo, controller, seed joined by
# dashes); a key is a folder's name, so it must never be read as a path.
_RUN_KEY = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}")


def is_run_key(key: object) -> bool:
    """Whether ``key`` can be a run key: a plain folder name, never ``..``, a path or an absolute one."""
    return isinstance(key, str) and _RUN_KEY.fullmatch(key) is not None and ".." not in key


def stored_json(store: StudyStore, text: str | None, what: str) -> Any:
    """A JSON column or meta value of the store, parsed.

    Raises:
        MorphcompError: it is not JSON (or is nested absurdly deep); one line naming ``what``.
    """
    try:
        return json.loads(text) if text is not None else None
    except (ValueError, TypeError, RecursionError) as err:
        reason = "nested too deeply" if isinstance(err, RecursionError) else first_line(err)
        raise MorphcompError(
            f"{store.db_path}: {what} is not valid JSON ({reason:.120}); the store was edited or is "
            "damaged: restore it from a backup"
        ) from None
