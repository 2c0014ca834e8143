"""The study store: ``STUDY_DIR/study.sqlite`` (stdlib sqlite3, WAL) and ``STUDY_DIR/runs/<key>/``.

The study driver is the only writer, and a lock file (``STUDY_DIR/.lock``) keeps a second driver
out. Every change of state is one transaction, so a study killed at any instant leaves the store
as it was before or after that change, never between. A run's artefact folder is renamed into
place, and synced to disk, before the transaction that marks it ``done``: a done run always has its
result, its evaluation curve and its folder. (A folder without a done run is an attempt whose
result never committed; the next attempt replaces it.)
The tables, and what a stored key or JSON column may hold, are :mod:`morphcomp.studies.schema`'s.
"""

from __future__ import annotations

import fcntl
import functools
import json
import math
import os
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

from morphcomp.errors import MorphcompError
from morphcomp.fileio import LinkRefused, fsync_dir, fsync_tree, staged_folder
from morphcomp.studies.schema import (
    OUTCOMES_TABLE,
    SCHEMA,
    SCHEMA_VERSION,
    STATUSES,
    check_schema,
    is_run_key,
    stored_json,
)
from morphcomp.training.presets import FITNESS_PROTOCOLS, LEGACY_FITNESS_PROTOCOL

_T = TypeVar("_T")
DB_NAME = "study.sqlite"
LOCK_NAME = ".lock"
_STAGING_TAG = "incoming"
_NEW_DB_NAME = f".{DB_NAME}.new"
# How often a run may be cut short by the driver stopping before that counts as a failed attempt.
MAX_INTERRUPTIONS = 5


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
            check_schema(self._db, self.db_path)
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
                check_schema(probe, self.db_path)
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
    def query(self, sql: str, parameters: Sequence[Any] = ()) -> list[dict[str, Any]]:
        """The rows of a read of a study kind's own tables (a co-design's), as dicts."""
        return [dict(row) for row in self._db.execute(sql, parameters)]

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


def _nan_to_null(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with NaN as None, so that the stored JSON is strict JSON (it has no NaN)."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in values.items()}
