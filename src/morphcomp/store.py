"""The study store: ``STUDY_DIR/study.sqlite`` (stdlib sqlite3, WAL) and ``STUDY_DIR/runs/<key>/``.

The study driver is the only writer, and a lock file (``STUDY_DIR/.lock``) keeps a second driver
out. Every change of state is one transaction, so a study killed at any instant leaves the store
as it was before or after that change, never between. A run's artefact folder is renamed into
place, and synced to disk, before the transaction that marks it ``done``: a done run always has its
result, its evaluation curve and its folder. (A folder without a done run is an attempt whose
result never committed; the next attempt replaces it.)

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

import fcntl
import functools
import json
import math
import os
import re
import shutil
import sqlite3
import tarfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any, TextIO, TypeVar

from morphcomp.control.presets import FITNESS_PROTOCOLS, LEGACY_FITNESS_PROTOCOL
from morphcomp.errors import MorphcompError, first_line
from morphcomp.fileio import LinkRefused, fsync_dir, fsync_tree, refuse_links, staged_folder
from morphcomp.metrics import METRIC_NAMES

_T = TypeVar("_T")
STATUSES = ("pending", "running", "done", "failed")
DB_NAME = "study.sqlite"
LOCK_NAME = ".lock"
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
_STAGING_TAG = "incoming"
_NEW_DB_NAME = f".{DB_NAME}.new"
# How often a run may be cut short by the driver stopping before that counts as a failed attempt.
MAX_INTERRUPTIONS = 5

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


@dataclass(frozen=True)
class RunRow:
    """One row of the ``runs`` table."""

    run_key: str
    body_key: str
    task: str
    algo: str
    controller: str
    seed: int
    status: str
    attempts: int
    interruptions: int
    error: str | None
    started_at: float | None
    finished_at: float | None


def _reading(method: Callable[..., _T]) -> Callable[..., _T]:
    """A read of the store that SQLite may fail (a page damaged after the check on open): one line."""

    @functools.wraps(method)
    def read(self: StudyStore, *args: Any, **kwargs: Any) -> _T:
        with self._sqlite_errors("reading"):
            return method(self, *args, **kwargs)

    return read


class StudyStore:
    """Read and write access to one study folder.

    Args:
        study_dir: the folder; ``study.sqlite`` and ``runs/`` live in it.
        create: open as the study's driver, the one writer, creating the folder and the database
            if they do not exist. Without it the store is opened read-only, so ``study status``
            or an export can run beside a running study without ever writing to it.
    """

    def __init__(self, study_dir: Path, *, create: bool = False) -> None:
        self.study_dir = Path(study_dir)
        self.db_path = self.study_dir / DB_NAME
        self._lock = None
        for part in (self.db_path, self.runs_dir, self.study_dir / LOCK_NAME):
            if part.is_symlink():
                raise LinkRefused(part)
        if not create:
            if not self.db_path.exists():
                raise MorphcompError(
                    f"{self.study_dir} is not a study folder (no {DB_NAME}); run `morphcomp study run`"
                )
            self._refuse_empty_store()
            self._db = self._connect_read_only()
            self._check_store(self._db)
            return
        if self.study_dir.exists() and not self.study_dir.is_dir():
            raise MorphcompError(f"{self.study_dir} is a file, not a study folder; choose another --out")
        if self.study_dir.is_dir() and not self.db_path.exists():
            self._refuse_foreign_folder()  # before the lock file is made, so a refusal adds nothing
        self.study_dir.mkdir(parents=True, exist_ok=True)
        self._lock = _lock_study(self.study_dir)
        try:
            if not self.db_path.exists():
                self._refuse_foreign_folder()
                self._create_database()
            self._refuse_empty_store()
            # Checked through a read-only connection first, so that a refused file is left byte for byte.
            probe = self._connect_read_only()
            try:
                self._check_store(probe)
            finally:
                probe.close()
            self.runs_dir.mkdir(exist_ok=True)
            # isolation_level=None: transactions are explicit (see `transaction`), never implicit.
            self._db = self._connect(lambda: sqlite3.connect(self.db_path, isolation_level=None, timeout=30))
            with self._sqlite_errors("opening"):
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.execute("PRAGMA foreign_keys=ON")
                self._db.execute(OUTCOMES_TABLE)  # a no-op but on a store older than the table
            self._remove_stale_staging()
        except BaseException:
            self.close()
            raise

    def _create_database(self) -> None:
        """Writes a new, empty store beside ``study.sqlite`` and renames it into place.

        So a ``study.sqlite`` exists only with its whole schema, and one that is empty or lacks its
        tables is never a study this code began: it is refused, not taken for a new study.
        """
        building = self.study_dir / _NEW_DB_NAME
        for leftover in (building, *(building.with_name(building.name + s) for s in ("-wal", "-shm"))):
            leftover.unlink(missing_ok=True)
        with self._sqlite_errors("creating"):
            db = sqlite3.connect(building, isolation_level=None)
            try:
                db.execute("PRAGMA journal_mode=WAL")  # recorded in the file: every later connection uses it
                db.executescript(SCHEMA)
                db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            finally:
                db.close()  # the last connection checkpoints the WAL into the file
        with open(building, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(building, self.db_path)
        fsync_dir(self.study_dir)

    def _connect_read_only(self) -> sqlite3.Connection:
        uri = f"{self.db_path.resolve().as_uri()}?mode=ro"
        return self._connect(lambda: sqlite3.connect(uri, uri=True, isolation_level=None, timeout=30))

    def _connect(self, connect: Callable[[], sqlite3.Connection]) -> sqlite3.Connection:
        with self._sqlite_errors("opening"):
            db = connect()
        db.row_factory = sqlite3.Row
        return db

    def _refuse_empty_store(self) -> None:
        # SQLite takes a 0-byte file for a new, empty database; here it is a study that lost its data.
        if self.db_path.stat().st_size == 0:
            raise MorphcompError(
                f"{self.db_path} is empty (0 bytes), not a study: restore it from a backup, or remove "
                f"{self.study_dir} to start the study afresh"
            )

    def _refuse_foreign_folder(self) -> None:
        """A new study goes into an empty folder only, so no one's files are mixed with it."""
        others = sorted(
            p.name
            for p in self.study_dir.iterdir()
            # A killed creation's database (and its -wal/-shm) is ours: _create_database replaces it.
            if p.name != LOCK_NAME
            and not p.name.startswith(_NEW_DB_NAME)
            and not (p.name == "runs" and p.is_dir() and not any(p.iterdir()))
        )
        if others:
            raise MorphcompError(
                f"{self.study_dir} is not empty and holds no study ({', '.join(others[:3])}"
                f"{', …' if len(others) > 3 else ''}): choose a new or empty --out folder"
            )

    def _check_store(self, db: sqlite3.Connection) -> None:
        """Refuses a database that is corrupt, not a study's, or of another schema version."""
        try:
            problems = [row[0] for row in db.execute("PRAGMA quick_check")]
            tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            version = db.execute("PRAGMA user_version").fetchone()[0]
        except sqlite3.DatabaseError as err:
            problems = [str(err)]
        if problems != ["ok"]:
            raise MorphcompError(
                f"{self.db_path} is corrupt or not a database ({problems[0]}): restore it from a backup, "
                f"or remove {self.study_dir} to start the study afresh"
            )
        missing = sorted(set(TABLES) - tables)
        if missing:
            raise MorphcompError(
                f"{self.db_path} is an SQLite database but not a morphcomp study (no table "
                f"{', '.join(missing)}): point at a study folder, or choose a new --out"
            )
        # Stores written before the version was recorded have user_version 0 and the same schema.
        if version not in (0, SCHEMA_VERSION):
            raise MorphcompError(
                f"{self.db_path} has store schema version {version}, this morphcomp reads version "
                f"{SCHEMA_VERSION}: use the morphcomp that wrote it"
            )

    @contextmanager
    def _sqlite_errors(self, doing: str) -> Iterator[None]:
        """Turns SQLite's errors (a corrupt file, a full disk) into one line naming the store."""
        try:
            yield
        except sqlite3.DatabaseError as err:
            raise MorphcompError(
                f"{self.db_path}: {doing} the study store failed ({err}); if the disk is full, free space "
                "and run again (the study resumes); if the file is damaged, restore it from a backup"
            ) from None

    def _remove_stale_staging(self) -> None:
        """Removes run folders a killed driver left half-extracted (never renamed into place)."""
        # The driver is the only writer and holds the lock: every staging folder is a dead one's.
        for staging in self.runs_dir.glob(f".*.{_STAGING_TAG}-*"):
            shutil.rmtree(staging, ignore_errors=True)

    @property
    def runs_dir(self) -> Path:
        return self.study_dir / "runs"

    def run_dir(self, run_key: str) -> Path:
        """The folder of a run, ``runs/<run_key>``.

        Raises:
            MorphcompError: the key, read from the store, is not a run key but a path (``../x``).
        """
        if not is_run_key(run_key):
            raise MorphcompError(
                f"{self.db_path}: the run key {run_key!r:.80} is not a run key but a path; the store was "
                "edited: restore it from a backup"
            )
        return self.runs_dir / run_key

    def close(self) -> None:
        if getattr(self, "_db", None) is not None:
            self._db.close()
            self._db = None
        if self._lock is not None:
            self._lock.close()  # closing the file releases the lock
            self._lock = None

    def __enter__(self) -> StudyStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE … COMMIT, rolled back on any exception."""
        with self._sqlite_errors("writing to"):
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                # SQLite may already have rolled back (a full disk does), then there is nothing to undo.
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # --- meta -------------------------------------------------------------------------------

    @_reading
    def get_meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else row["value"]

    def init_spec(
        self, *, spec_hash: str, spec_text: str, spec_json: str, version: str, fitness_protocol: str
    ) -> str:
        """Records the spec of a new study, or refuses a different spec for an existing one; returns
        the study's fitness protocol.

        A new study records ``fitness_protocol``. One made before protocols were recorded measured
        fitness as ``best-eval``, which is recorded then, so that its runs still to train keep the
        meaning of those already done.
        """
        existing = self.get_meta("spec_hash")
        if existing is None:
            with self.transaction() as db:
                db.executemany(
                    "INSERT INTO meta (key, value) VALUES (?, ?)",
                    [
                        ("spec_hash", spec_hash),
                        ("spec_text", spec_text),
                        ("spec_json", spec_json),
                        ("created_at", str(time.time())),
                        ("morphcomp_version", version),
                        ("fitness_protocol", fitness_protocol),
                    ],
                )
            return fitness_protocol
        if existing != spec_hash:
            raise MorphcompError(
                f"{self.study_dir} holds a study with a different spec (hash {existing[:12]}, this spec "
                f"{spec_hash[:12]}); use a new --out folder, or the original spec to resume"
            )
        return self.fitness_protocol(record=True)

    def fitness_protocol(self, *, record: bool = False) -> str:
        """The study's fitness protocol (``presets.FITNESS_PROTOCOLS``); a store without one is
        ``best-eval``, which ``record`` writes into it."""
        stored = self.get_meta("fitness_protocol")
        if stored is None:
            if record:
                with self.transaction() as db:
                    db.execute(
                        "INSERT INTO meta (key, value) VALUES ('fitness_protocol', ?)",
                        (LEGACY_FITNESS_PROTOCOL,),
                    )
            return LEGACY_FITNESS_PROTOCOL
        if stored not in FITNESS_PROTOCOLS:
            raise MorphcompError(
                f"{self.db_path}: the recorded fitness protocol {stored[:40]!r} is none of "
                f"{', '.join(FITNESS_PROTOCOLS)}; restore the store from a backup"
            )
        return stored

    # --- bodies and runs --------------------------------------------------------------------

    def add_bodies(
        self, rows: Iterable[tuple[str, str, list[list[int]], list[int] | None, dict[str, Any]]]
    ) -> None:
        """Inserts (key, text, grid, cell, metrics) rows; existing keys are kept as they are."""
        with self.transaction() as db:
            db.executemany(
                "INSERT OR IGNORE INTO bodies (body_key, body_text, grid_json, cell_json, metrics_json) "
                "VALUES (?, ?, ?, ?, ?)",
                [
                    (
                        key,
                        text,
                        json.dumps(grid),
                        None if cell is None else json.dumps(cell),
                        json.dumps(metrics),
                    )
                    for key, text, grid, cell, metrics in rows
                ],
            )

    def add_runs(self, rows: Iterable[tuple[str, str, str, str, str, int]]) -> None:
        """Inserts (run_key, body_key, task, algo, controller, seed) as pending; keeps existing runs."""
        with self.transaction() as db:
            db.executemany(
                "INSERT OR IGNORE INTO runs (run_key, body_key, task, algo, controller, seed, status) "
                "VALUES (?, ?, ?, ?, ?, ?, 'pending')",
                list(rows),
            )

    @_reading
    def runs(self, status: str | None = None) -> list[RunRow]:
        query = "SELECT * FROM runs" + (" WHERE status = ?" if status else "") + " ORDER BY rowid"
        return [RunRow(**dict(row)) for row in self._db.execute(query, (status,) if status else ())]

    @_reading
    def counts(self) -> dict[str, int]:
        counts = dict.fromkeys(STATUSES, 0)
        for row in self._db.execute("SELECT status, COUNT(*) AS n FROM runs GROUP BY status"):
            counts[row["status"]] = row["n"]
        return counts

    def recover_interrupted(self, max_interruptions: int = MAX_INTERRUPTIONS) -> int:
        """Returns runs left ``running`` by a driver that stopped to ``pending``; returns how many.

        The driver's death is not the run's failure, so the attempt is given back and counted as
        an interruption instead. A run interrupted ``max_interruptions`` times (one that may be
        what kills the driver, e.g. by exhausting memory) is failed with its attempt kept, so
        retries stay bounded either way.
        """
        now = time.time()
        with self.transaction() as db:
            given_back = db.execute(
                "UPDATE runs SET status = 'pending', attempts = attempts - 1, interruptions = interruptions + 1, "
                "error = 'interrupted: the study stopped while it ran', finished_at = ? "
                "WHERE status = 'running' AND interruptions + 1 < ?",
                (now, max_interruptions),
            ).rowcount
            failed = db.execute(
                "UPDATE runs SET status = 'failed', interruptions = interruptions + 1, "
                "error = 'interrupted ' || (interruptions + 1) || ' times: the study stopped while it ran', "
                "finished_at = ? WHERE status = 'running'",
                (now,),
            ).rowcount
        return given_back + failed

    def check_bodies(self, body_keys: list[str]) -> None:
        """Records the study's bodies, or refuses a resume whose bodies changed (a body folder edited)."""
        stored = self.get_meta("body_keys")
        current = sorted(body_keys)
        if stored is None:
            with self.transaction() as db:
                db.execute("INSERT INTO meta (key, value) VALUES ('body_keys', ?)", (json.dumps(current),))
            return
        before = stored_json(self, stored, "the recorded body keys")
        if not isinstance(before, list) or not all(isinstance(key, str) for key in before):
            raise MorphcompError(
                f"{self.db_path}: the recorded body keys are not a list; restore it from a backup"
            )
        before = set(before)
        if before != set(current):
            added, removed = len(set(current) - before), len(before - set(current))
            raise MorphcompError(
                f"the bodies of {self.study_dir} changed since the study started ({added} added, "
                f"{removed} removed or edited); restore the body folder, or use a new --out folder"
            )

    @_reading
    def runs_to_start(self, max_attempts: int) -> list[RunRow]:
        """Pending runs, then failed runs with attempts left, in insertion order."""
        rows = self._db.execute(
            "SELECT * FROM runs WHERE status = 'pending' OR (status = 'failed' AND attempts < ?) "
            "ORDER BY rowid",
            (max_attempts,),
        )
        return [RunRow(**dict(row)) for row in rows]

    def mark_running(self, run_key: str) -> None:
        with self.transaction() as db:
            db.execute(
                "UPDATE runs SET status = 'running', attempts = attempts + 1, error = NULL, started_at = ?, "
                "finished_at = NULL WHERE run_key = ?",
                (time.time(), run_key),
            )

    def mark_failed(self, run_key: str, error: str) -> None:
        with self.transaction() as db:
            db.execute(
                "UPDATE runs SET status = 'failed', error = ?, finished_at = ? WHERE run_key = ?",
                (error, time.time(), run_key),
            )

    def complete_run(self, run_key: str, result: dict[str, Any], artefacts: bytes) -> None:
        """Stores a finished run: its artefact folder first (atomically), then one transaction.

        ``artefacts`` is the run folder as an uncompressed tar. A run that failed inside training
        (status ``failed`` in ``result``, e.g. a NaN observation) keeps its artefacts and reason.
        """
        self._write_run_dir(run_key, artefacts)
        failed = result.get("status") != "done"
        with self.transaction() as db:
            db.execute("DELETE FROM evals WHERE run_key = ?", (run_key,))
            db.execute("DELETE FROM results WHERE run_key = ?", (run_key,))
            # Outcomes belong to the folder being replaced (none exist unless the run was done).
            db.execute("DELETE FROM outcomes WHERE run_key = ?", (run_key,))
            if failed:
                db.execute(
                    "UPDATE runs SET status = 'failed', error = ?, finished_at = ? WHERE run_key = ?",
                    (result.get("error") or "training failed", time.time(), run_key),
                )
                return
            db.execute(
                "INSERT INTO results (run_key, fitness, final_return, obs_dim, act_dim, flops, log2_flops, "
                "timesteps, wall_time_s, env_steps_per_s, unstable_count, result_json) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    run_key,
                    result["fitness"],
                    result["final_return"],
                    result["obs_dim"],
                    result["act_dim"],
                    result["flops"],
                    result["log2_flops"],
                    result["timesteps"],
                    result["wall_time_s"],
                    result["env_steps_per_s"],
                    result["unstable_count"],
                    json.dumps(result),
                ),
            )
            db.executemany(
                "INSERT INTO evals (run_key, timestep, mean_return) VALUES (?, ?, ?)",
                [(run_key, int(step), float(ret)) for step, ret in result["evals"]],
            )
            db.execute(
                "UPDATE runs SET status = 'done', error = NULL, finished_at = ? WHERE run_key = ?",
                (time.time(), run_key),
            )

    def _write_run_dir(self, run_key: str, artefacts: bytes) -> None:
        final = self.run_dir(run_key)
        try:
            with staged_folder(final, _STAGING_TAG) as staging:
                with tarfile.open(fileobj=BytesIO(artefacts), mode="r:") as tar:
                    tar.extractall(staging, filter="data")
                # The transaction that follows is durable (synchronous=FULL); the files must be too.
                fsync_tree(staging)
            fsync_dir(self.runs_dir)
        except OSError as err:
            # The run stays `running`; the next `study run` gives it back as an interruption.
            raise MorphcompError(
                f"writing the run folder {final} failed ({err.strerror or err}); free space (or fix "
                "the folder's permissions) and run the study again: it resumes with this run"
            ) from None

    # --- outcomes --------------------------------------------------------------------------

    @_reading
    def outcomes_to_compute(self, groups: Sequence[str], max_attempts: int) -> list[tuple[str, str]]:
        """(run_key, group) of each done run whose ``groups`` outcome is not done yet, with attempts
        left, in run order. An outcome cut short by the driver stopping left no row: it is here again."""
        if not groups:
            return []
        recorded = {
            (row["run_key"], row["outcome_group"]): (row["status"], row["attempts"])
            for row in self._db.execute("SELECT run_key, outcome_group, status, attempts FROM outcomes")
        }
        todo = []
        for (run_key,) in self._db.execute("SELECT run_key FROM runs WHERE status = 'done' ORDER BY rowid"):
            for group in groups:
                status, attempts = recorded.get((run_key, group), ("failed", 0))
                if status == "failed" and attempts < max_attempts:
                    todo.append((run_key, group))
        return todo

    def record_outcome(
        self,
        run_key: str,
        group: str,
        *,
        values: dict[str, Any] | None,
        error: str | None,
        wall_time_s: float | None,
    ) -> None:
        """Commits one computed outcome group of a run (``values``, or the ``error`` it failed with)."""
        payload = None if values is None else json.dumps(_nan_to_null(values), allow_nan=False)
        with self.transaction() as db:
            db.execute(
                "INSERT INTO outcomes (run_key, outcome_group, status, attempts, values_json, error, "
                "wall_time_s, computed_at) VALUES (?, ?, ?, 1, ?, ?, ?, ?) "
                "ON CONFLICT (run_key, outcome_group) DO UPDATE SET status = excluded.status, "
                "attempts = attempts + 1, values_json = excluded.values_json, error = excluded.error, "
                "wall_time_s = excluded.wall_time_s, computed_at = excluded.computed_at",
                (run_key, group, "done" if values is not None else "failed", payload, error,
                 wall_time_s, time.time()),
            )  # fmt: skip

    @_reading
    def outcome_rows(self) -> list[dict[str, Any]]:
        """Every outcomes row of a done run, in run order (none from a store that predates the table)."""
        exists = self._db.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'outcomes'"
        ).fetchone()
        if exists is None:
            return []
        query = (
            "SELECT outcomes.* FROM outcomes JOIN runs USING (run_key) WHERE runs.status = 'done' "
            "ORDER BY runs.rowid, outcomes.outcome_group"
        )
        return [dict(row) for row in self._db.execute(query)]

    # --- reading ---------------------------------------------------------------------------

    @_reading
    def done_rows(self) -> list[dict[str, Any]]:
        """One joined dict per done run: run, body and result columns."""
        query = (
            "SELECT runs.*, bodies.body_text, bodies.cell_json, bodies.metrics_json, results.* "
            "FROM runs JOIN bodies USING (body_key) JOIN results USING (run_key) "
            "WHERE runs.status = 'done' ORDER BY runs.rowid"
        )
        return [dict(row) for row in self._db.execute(query)]

    @_reading
    def eval_rows(self) -> list[dict[str, Any]]:
        query = (
            "SELECT evals.run_key, runs.task, runs.controller, runs.body_key, runs.seed, evals.timestep, "
            "evals.mean_return FROM evals JOIN runs USING (run_key) WHERE runs.status = 'done' "
            "ORDER BY runs.rowid, evals.timestep"
        )
        return [dict(row) for row in self._db.execute(query)]


def _lock_study(study_dir: Path) -> TextIO:
    """Takes the study's exclusive lock, or says which process holds it. The OS drops the lock
    when its holder dies, so a killed driver never leaves the study locked."""
    handle = open(study_dir / LOCK_NAME, "a+")  # noqa: SIM115 (held open for the store's lifetime)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        handle.close()
        raise MorphcompError(
            f"{study_dir} is in use by a running study driver ({holder}); wait for it or stop it first"
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"pid {os.getpid()}\n")
    handle.flush()
    return handle


# A run's or batch's key as the planner makes them (body key, task, algo, controller, seed joined by
# dashes); a key is a folder's name, so it must never be read as a path.
_RUN_KEY = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}")


def is_run_key(key: object) -> bool:
    """Whether ``key`` can be a run key: a plain folder name, never ``..``, a path or an absolute one."""
    return isinstance(key, str) and _RUN_KEY.fullmatch(key) is not None and ".." not in key


def pack_run_dir(run_dir: Path) -> bytes:
    """The files of a run folder as an uncompressed tar (policies are already zip-compressed).

    Raises:
        LinkRefused: the folder holds a symbolic link, which the tar would carry to the worker.
    """
    refuse_links(run_dir)
    buffer = BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:") as tar:
        for path in sorted(Path(run_dir).rglob("*")):
            if path.is_file():
                tar.add(path, arcname=str(path.relative_to(run_dir)))
    return buffer.getvalue()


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


def dataset_records(store: StudyStore) -> list[dict[str, Any]]:
    """The dataset of docs/architecture.md: one flat record per done run.

    Raises:
        MorphcompError: a run's stored metrics or result are not what the store writes; one line.
    """
    records = []
    for row in store.done_rows():
        try:
            records.append(_dataset_record(store, row))
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
            raise MorphcompError(
                f"{store.db_path}: run {row['run_key']!r:.80}'s stored metrics or result lack what the "
                f"dataset needs ({type(err).__name__}: {first_line(err):.80}); restore the store from a backup"
            ) from None
    return records


def _dataset_record(store: StudyStore, row: dict[str, Any]) -> dict[str, Any]:
    where = f"run {row['run_key']!r:.80}'s"
    metrics = stored_json(store, row["metrics_json"], f"{where} metrics_json")
    cell = stored_json(store, row["cell_json"], f"{where} cell_json") if row["cell_json"] else None
    result = stored_json(store, row["result_json"], f"{where} result_json")
    record: dict[str, Any] = {
        "run_key": row["run_key"],
        "task": row["task"],
        "algo": row["algo"],
        "preset": result.get("preset"),
        "controller": row["controller"],
        "seed": row["seed"],
        "timesteps": row["timesteps"],
        "body_key": row["body_key"],
        "body": row["body_text"],
    }
    for name in METRIC_NAMES:
        record[name] = metrics[name]
    for name in METRIC_NAMES:
        record[f"{name}_norm"] = metrics["normalized"][name]
    record["composite"] = metrics["composite"]
    for i, name in enumerate(METRIC_NAMES):
        record[f"{name}_level"] = None if cell is None else cell[i]
    for name in ("obs_dim", "act_dim", "flops", "log2_flops", "fitness", "final_return"):
        record[name] = row[name]
    # A result stored before protocols existed is best-eval: its fitness is the best evaluation.
    record["best_eval_return"] = result.get("best_eval_return", row["fitness"])
    record["fitness_protocol"] = result.get("fitness_protocol", LEGACY_FITNESS_PROTOCOL)
    if record["fitness_protocol"] not in FITNESS_PROTOCOLS:
        raise ValueError(
            f"fitness_protocol {record['fitness_protocol']!r:.40} is none of {FITNESS_PROTOCOLS}"
        )
    if not isinstance(record["preset"], str | None):
        raise TypeError(f"preset {record['preset']!r:.40} is not a name")
    numeric = [
        *METRIC_NAMES,
        *(f"{m}_norm" for m in METRIC_NAMES),
        "composite",
        *(f"{m}_level" for m in METRIC_NAMES),
        "best_eval_return",
    ]
    for name in numeric:
        value = record[name]
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise TypeError(f"{name} {value!r:.40} is not a number")
    return record


def outcome_records(store: StudyStore) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """The outcome columns of each done run (keyed by run_key), and every such column in order.

    A group's columns are its values' keys (docs/outcomes.md), then ``<group>_error``: empty where
    the group was computed, the reason where it failed (its values are then missing). A group no
    run has gives no columns, so a study without outcomes exports exactly :func:`dataset_columns`.
    """
    by_run: dict[str, dict[str, Any]] = {}
    columns: dict[str, list[str]] = {}
    for row in store.outcome_rows():
        group = row["outcome_group"]
        names = columns.setdefault(group, [])
        record = by_run.setdefault(row["run_key"], {})
        if row["values_json"] is not None:
            values = stored_json(store, row["values_json"], f"run {row['run_key']!r:.80}'s {group} outcomes")
            if not isinstance(values, dict) or not all(
                v is None or isinstance(v, int | float | str) for v in values.values()
            ):
                raise MorphcompError(
                    f"{store.db_path}: run {row['run_key']!r:.80}'s {group} outcomes are not a table of "
                    "plain values; the store was edited or is damaged: restore it from a backup"
                )
            names += [name for name in values if name not in names]
            record.update({k: math.nan if v is None else v for k, v in values.items()})
        record[f"{group}_error"] = row["error"] or ""
    ordered = [name for group in sorted(columns) for name in (*columns[group], f"{group}_error")]
    return by_run, ordered


def load_dataset(study_dir: Path):
    """The study's dataset as a pandas DataFrame (columns of docs/architecture.md), with the
    outcome columns of docs/outcomes.md where the study computed outcomes."""
    import pandas as pd

    with StudyStore(study_dir) as store:
        records = dataset_records(store)
        outcomes, outcome_columns = outcome_records(store)
    for record in records:
        record.update(outcomes.get(record["run_key"], {}))
    return pd.DataFrame.from_records(records, columns=dataset_columns(outcome_columns))


def dataset_columns(outcome_columns: Sequence[str] = ()) -> list[str]:
    """Column order of the exported dataset, then ``outcome_columns`` (see :func:`outcome_records`)."""
    return [
        "run_key", "task", "algo", "preset", "controller", "seed", "timesteps", "body_key", "body",
        *METRIC_NAMES, *(f"{m}_norm" for m in METRIC_NAMES), "composite",
        *(f"{m}_level" for m in METRIC_NAMES),
        "obs_dim", "act_dim", "flops", "log2_flops", "fitness", "final_return", "best_eval_return",
        "fitness_protocol", *outcome_columns,
    ]  # fmt: skip


def load_eval_curves(study_dir: Path):
    """Evaluation curves of done runs: run_key, task, controller, body_key, seed, timestep, mean_return."""
    import pandas as pd

    with StudyStore(study_dir) as store:
        rows = store.eval_rows()
    return pd.DataFrame.from_records(
        rows, columns=["run_key", "task", "controller", "body_key", "seed", "timestep", "mean_return"]
    )


def load_spec_text(study_dir: Path) -> str:
    """The TOML text of the spec the study was started with."""
    with StudyStore(study_dir) as store:
        text = store.get_meta("spec_text")
    if text is None:
        raise MorphcompError(f"{study_dir}: the study has no spec recorded")
    return text


def _nan_to_null(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with NaN as None, so that the stored JSON is strict JSON (it has no NaN)."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in values.items()}
