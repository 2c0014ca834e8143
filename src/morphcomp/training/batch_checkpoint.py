"""Checkpoints of a fast batch: its whole training state, saved between updates, so a killed batch resumes.

A batch of the fast backend (:func:`morphcomp.training.fast.train_fast`) trains for hours
at paper scale. With a :class:`CheckpointSchedule` it saves, between two updates, everything its
next update and its run folders depend on:

- every lane's :class:`~morphcomp.training.ppo_jax.LaneState`: actor, critic and log-std, Adam's
  moments and step count, the env states and observations, the running episode sums, the RNG
  key and the timestep counter;
- every lane's record so far: evaluations, the best policy and its fitness, training episodes,
  the training log's rows (``progress.csv``), instabilities, and the lane's failure if it failed;
- the update counter, the next evaluation's timestep, and the clocks.

A resumed batch (same call, same folder) loads it and goes on from the next update. The
checkpoint is taken between updates and only reads the state, and an update is one compiled
program whatever ran before it, so a resumed batch computes the same bits as one that was never
stopped; what a kill loses is the work since the last checkpoint, one interval at most.

File format: ``FOLDER/checkpoint.npz``, written whole to a temporary file, synced and renamed
into place (:func:`morphcomp.fileio.atomic_write_bytes`), so a kill leaves the previous
checkpoint or the new one. It is an ``.npz`` of plain arrays read with ``allow_pickle=False``, and
a ``metadata`` array holding JSON: the format and version, the batch's identity (task, preset,
hyperparameters, architecture, bodies and seeds of the lanes, padding, package versions), the
counters and each lane's small facts. Nothing is pickled.

A checkpoint that cannot be used (truncated, not an ``.npz``, another format version, another
batch's identity, arrays of other shapes or dtypes) raises :class:`CheckpointError`, one line;
the trainer then says so on stderr and trains the batch from the start. A checkpoint only saves
time, so a bad one costs that time, never a result, and never stops a study.

``FOLDER/progress.json`` says how far the batch is (updates done, the last checkpoint's update),
written every few seconds; ``morphcomp study status`` shows it (:func:`read_progress`).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import suppress
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from morphcomp.errors import MorphcompError, first_line
from morphcomp.fileio import UnreadableArchive, atomic_write_bytes, read_plain_npz
from morphcomp.training.batch_progress import PROGRESS_EVERY_S, write_progress
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import EvalPoint, RunRecord

CHECKPOINT_FILE = "checkpoint.npz"
FORMAT = "morphcomp.batch_checkpoint"
FORMAT_VERSION = 1
DEFAULT_EVERY_S = 300.0
"""A batch's default checkpoint interval: five minutes of wall time."""

# The RunRecord fields saved as arrays or lists; every other field is a scalar kept in the JSON.
_LIST_FIELDS = ("evals", "episodes", "progress")
# How a training-log value is kept: the log's cells are integers, floats or empty strings.
_INT, _FLOAT, _EMPTY = 0, 1, 2


class CheckpointError(MorphcompError):
    """A checkpoint file that cannot be resumed from; the message is one line."""


@dataclass(frozen=True, kw_only=True)
class CheckpointSchedule:
    """Where a batch keeps its checkpoint and how often it saves one.

    A checkpoint is saved after an update once ``every_s`` seconds of wall time or
    ``every_updates`` updates have passed since the last one (whichever comes first; None turns
    that trigger off), never after the last update. When it is taken changes nothing in the
    results, only how much work a kill loses.

    Args:
        folder: the batch's own folder (created if missing). The trainer leaves it in place; its
            owner removes it once the batch's run folders are safe (a study does, after it has
            committed them).
        every_s: wall seconds between checkpoints.
        every_updates: updates between checkpoints.
    """

    folder: Path
    every_s: float | None = DEFAULT_EVERY_S
    every_updates: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "folder", Path(self.folder))
        if self.every_s is not None and not (
            isinstance(self.every_s, int | float) and math.isfinite(self.every_s) and self.every_s >= 0
        ):
            raise MorphcompError(f"checkpoint_every_s must be a non-negative number, got {self.every_s!r}")
        if self.every_updates is not None and (
            isinstance(self.every_updates, bool)
            or not isinstance(self.every_updates, int)
            or self.every_updates < 1
        ):
            raise MorphcompError(
                f"checkpoint every_updates must be a positive integer, got {self.every_updates!r}"
            )
        if self.every_s is None and self.every_updates is None:
            raise MorphcompError("a checkpoint schedule needs every_s or every_updates")

    @property
    def path(self) -> Path:
        """The checkpoint file."""
        return self.folder / CHECKPOINT_FILE

    def due(self, *, updates_since: int, seconds_since: float) -> bool:
        """Whether a checkpoint is due, ``updates_since`` updates and ``seconds_since`` s after the last."""
        return (self.every_updates is not None and updates_since >= self.every_updates) or (
            self.every_s is not None and seconds_since >= self.every_s
        )


class LaneLike(Protocol):
    """What a checkpoint keeps of a lane (the trainer's per-run bookkeeping)."""

    record: RunRecord
    best_policy: PortablePolicy | None
    error: str | None
    failed_at: int | None


@dataclass(frozen=True, kw_only=True)
class LaneSnapshot:
    """One lane's bookkeeping, as restored from a checkpoint."""

    record: RunRecord
    best_policy: PortablePolicy | None
    error: str | None
    failed_at: int | None


@dataclass(frozen=True, kw_only=True)
class Checkpoint:
    """A batch's state between two updates.

    Args:
        update: updates done.
        next_eval: the timestep from which the next evaluation is due.
        states: every lane's ``LaneState``, stacked (JAX arrays on restore).
        lanes: each lane's bookkeeping, in lane order.
        clocks: ``wall_s`` (since the batch started), ``learn_s`` (since its training loop
            started) and ``eval_s`` (spent evaluating): a resumed batch's clocks go on from them.
        started_at: the UTC start of the batch's first attempt.
    """

    update: int
    next_eval: int
    states: Any
    lanes: Sequence[LaneLike]
    clocks: dict[str, float]
    started_at: str


def identity_hash(identity: dict[str, Any]) -> str:
    """A short digest of a batch's identity, by which a refusal names the two batches."""
    return hashlib.sha256(_canonical(identity).encode()).hexdigest()[:16]


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


# --- saving ---------------------------------------------------------------------------------


def save_checkpoint(path: Path, checkpoint: Checkpoint, *, identity: dict[str, Any], n_updates: int) -> None:
    """Writes ``checkpoint`` to ``path`` atomically (temporary file, fsync, rename)."""
    import jax

    arrays: dict[str, np.ndarray] = {}
    leaves = jax.tree_util.tree_leaves(checkpoint.states)
    is_key = [_is_key(leaf) for leaf in leaves]
    host = jax.device_get([jax.random.key_data(x) if k else x for x, k in zip(leaves, is_key, strict=True)])
    for i, leaf in enumerate(host):
        arrays[f"state.{i}"] = np.asarray(leaf)
    lanes_meta = []
    episodes: list[tuple[int, float, int, bool]] = []
    episode_counts, progress_counts = [], []
    rows: list[dict[str, Any]] = []
    for lane_index, lane in enumerate(checkpoint.lanes):
        record = lane.record
        lanes_meta.append(
            {
                "error": lane.error,
                "failed_at": lane.failed_at,
                "scalars": {name: getattr(record, name) for name in _scalar_fields()},
                "evals": [[e.timestep, list(e.returns), list(e.lengths), e.unstable] for e in record.evals],
                "best_policy": lane.best_policy is not None,
            }
        )
        episodes.extend(record.episodes)
        episode_counts.append(len(record.episodes))
        rows.extend(record.progress)
        progress_counts.append(len(record.progress))
        if lane.best_policy is not None:
            policy = lane.best_policy
            for i, (kernel, bias) in enumerate(zip(policy.kernels, policy.biases, strict=True)):
                arrays[f"best.{lane_index}.kernel.{i}"] = kernel
                arrays[f"best.{lane_index}.bias.{i}"] = bias
            arrays[f"best.{lane_index}.log_std"] = policy.log_std
    arrays["episodes.timestep"] = np.array([e[0] for e in episodes], np.int64)
    arrays["episodes.return"] = np.array([e[1] for e in episodes], np.float64)
    arrays["episodes.length"] = np.array([e[2] for e in episodes], np.int64)
    arrays["episodes.unstable"] = np.array([e[3] for e in episodes], bool)
    arrays["episodes.count"] = np.array(episode_counts, np.int64)
    arrays["progress.count"] = np.array(progress_counts, np.int64)
    columns = list(rows[0]) if rows else []
    for j, column in enumerate(columns):
        arrays[f"progress.{j}.kind"], arrays[f"progress.{j}.value"] = _encode_column(
            [row[column] for row in rows], column
        )
    metadata = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "identity": identity,
        "n_updates": n_updates,
        "update": checkpoint.update,
        "next_eval": checkpoint.next_eval,
        "clocks": checkpoint.clocks,
        "started_at": checkpoint.started_at,
        "state_leaves": len(leaves),
        "key_leaves": [i for i, k in enumerate(is_key) if k],
        "lanes": lanes_meta,
        "progress_columns": columns,
    }
    arrays["metadata"] = np.array(json.dumps(metadata))
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(Path(path), buffer.getvalue())


def _is_key(leaf: Any) -> bool:
    import jax

    return jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _scalar_fields() -> list[str]:
    return [f.name for f in fields(RunRecord) if f.name not in _LIST_FIELDS]


def _encode_column(values: list[Any], column: str) -> tuple[np.ndarray, np.ndarray]:
    """A training-log column as (kind, value) arrays, which give back each cell exactly."""
    kinds = np.empty(len(values), np.uint8)
    numbers = np.zeros(len(values), np.float64)
    for i, value in enumerate(values):
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise TypeError(f"progress column {column!r} holds {value!r}, which a checkpoint cannot keep")
        if isinstance(value, str):
            if value:
                raise TypeError(f"progress column {column!r} holds the text {value!r}")
            kinds[i] = _EMPTY
        elif isinstance(value, int):
            if abs(value) > 2**53:  # float64 holds every integer up to here exactly
                raise TypeError(f"progress column {column!r} holds {value}, too large to keep exactly")
            kinds[i], numbers[i] = _INT, value
        else:
            kinds[i], numbers[i] = _FLOAT, value
    return kinds, numbers


# --- loading --------------------------------------------------------------------------------


def load_checkpoint(
    path: Path,
    *,
    identity: dict[str, Any],
    n_updates: int,
    template: Any,
    policy_sizes: Sequence[tuple[int, int]],
    hidden: tuple[int, ...],
    rescale_actions: bool,
) -> Checkpoint | None:
    """Reads a checkpoint :func:`save_checkpoint` wrote for this batch; None if there is none.

    Args:
        path: the checkpoint file.
        identity: the batch's identity; a checkpoint of any other is refused.
        n_updates: the batch's updates in all.
        template: the batch's freshly initialised states: the saved ones must have their
            structure, shapes and dtypes.
        policy_sizes: each lane's (obs_dim, act_dim), the sizes of its best policy.
        hidden: the hidden sizes of the lanes' networks.
        rescale_actions: the policies' action convention.

    Raises:
        CheckpointError: the file is unreadable, of another format, another batch's, or its
            arrays do not fit the batch; the message is one line naming the file.
    """
    path = Path(path)

    def refuse(reason: str) -> CheckpointError:
        return CheckpointError(f"{path}: {reason}")

    if path.is_symlink():
        raise refuse("a symbolic link, which morphcomp does not follow")
    if not path.exists():
        return None

    try:
        arrays = read_plain_npz(path)
    except UnreadableArchive as err:
        raise refuse(f"not a readable checkpoint ({first_line(err)})") from None
    try:
        metadata = json.loads(str(arrays.pop("metadata")[()]))
        if not isinstance(metadata, dict):
            raise ValueError("metadata is not a JSON object")
        found = (metadata.get("format"), metadata.get("version"))
    except (KeyError, ValueError, TypeError, IndexError, RecursionError) as err:
        raise refuse(f"not a batch checkpoint (unreadable metadata: {first_line(err)})") from None
    if found != (FORMAT, FORMAT_VERSION):
        raise refuse(
            f"format {found[0]!r} version {found[1]!r}, this morphcomp reads {FORMAT} {FORMAT_VERSION}"
        )
    if _canonical(metadata.get("identity")) != _canonical(identity) or metadata.get("n_updates") != n_updates:
        raise refuse(
            f"the checkpoint of another batch (identity {identity_hash(metadata.get('identity') or {})}, "
            f"this batch {identity_hash(identity)}: other runs, settings or package versions)"
        )
    try:
        return _decode(arrays, metadata, n_updates, template, policy_sizes, hidden, rescale_actions)
    except CheckpointError as err:
        raise refuse(str(err)) from None
    except (
        KeyError, ValueError, TypeError, IndexError, AttributeError, OverflowError, MemoryError, RecursionError,
        MorphcompError,
    ) as err:  # fmt: skip
        raise refuse(f"malformed checkpoint ({type(err).__name__}: {first_line(err)})") from None


def set_aside(path: Path) -> Path:
    """Renames a checkpoint that cannot be used to ``<name>.damaged-<time>`` beside it, so that it
    is kept for a look but never read again; returns the new path."""
    path = Path(path)
    aside = path.with_name(
        f"{path.name}.damaged-{time.strftime('%Y%m%dT%H%M%S')}-{time.time_ns() % 10**9:09d}"
    )
    path.rename(aside)
    return aside


def _decode_states(arrays: dict[str, np.ndarray], metadata: dict[str, Any], template: Any) -> Any:
    """The batch's training state, each array checked against this batch's ``template``."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(template)
    if metadata["state_leaves"] != len(leaves):
        raise CheckpointError(f"{metadata['state_leaves']} state arrays, this batch has {len(leaves)}")
    restored = []
    for i, leaf in enumerate(leaves):
        key = _is_key(leaf)
        if (i in metadata["key_leaves"]) != key:
            raise CheckpointError(
                f"state array {i} is {'not ' if key else ''}an RNG key where this batch's is"
            )
        expected = jax.random.key_data(leaf) if key else leaf
        saved = arrays[f"state.{i}"]
        if saved.shape != expected.shape or saved.dtype != expected.dtype:
            raise CheckpointError(
                f"state array {i} has shape {saved.shape} and dtype {saved.dtype}, this batch's "
                f"{tuple(expected.shape)} and {expected.dtype} (another batch or another build)"
            )
        restored.append(
            jax.random.wrap_key_data(saved, impl=jax.random.key_impl(leaf)) if key else jax.device_put(saved)
        )
    return treedef.unflatten(restored)


def _decode(
    arrays: dict[str, np.ndarray],
    metadata: dict[str, Any],
    n_updates: int,
    template: Any,
    policy_sizes: Sequence[tuple[int, int]],
    hidden: tuple[int, ...],
    rescale_actions: bool,
) -> Checkpoint:
    update = metadata["update"]
    if not (_is_int(update) and 1 <= update < n_updates):
        raise CheckpointError(f"update {update!r} is not between 1 and {n_updates - 1}")
    states = _decode_states(arrays, metadata, template)
    lanes_meta = metadata["lanes"]
    if len(lanes_meta) != len(policy_sizes):
        raise CheckpointError(f"{len(lanes_meta)} lanes, this batch has {len(policy_sizes)}")
    episodes = _split(
        list(
            zip(
                arrays["episodes.timestep"].tolist(),
                arrays["episodes.return"].astype(np.float64).tolist(),
                arrays["episodes.length"].tolist(),
                arrays["episodes.unstable"].astype(bool).tolist(),
                strict=True,
            )
        ),
        arrays["episodes.count"],
    )
    columns = metadata["progress_columns"]
    decoded = [
        _decode_column(arrays[f"progress.{j}.kind"], arrays[f"progress.{j}.value"])
        for j in range(len(columns))
    ]
    rows = [dict(zip(columns, cells, strict=True)) for cells in zip(*decoded, strict=True)] if columns else []
    progress = _split(rows, arrays["progress.count"])
    if len(episodes) != len(lanes_meta) or len(progress) != len(lanes_meta):
        raise CheckpointError("the episode or training-log counts do not match the lanes")
    lanes = []
    for index, (meta, (obs_dim, act_dim)) in enumerate(zip(lanes_meta, policy_sizes, strict=True)):
        scalars = meta["scalars"]
        if set(scalars) != set(_scalar_fields()):
            raise CheckpointError(f"lane {index}'s record has fields {sorted(scalars)}")
        record = RunRecord(
            evals=[
                EvalPoint(
                    timestep=int(t),
                    returns=tuple(float(r) for r in returns),
                    lengths=tuple(int(n) for n in lengths),
                    unstable=int(unstable),
                )
                for t, returns, lengths, unstable in meta["evals"]
            ],
            episodes=episodes[index],
            progress=progress[index],
            **scalars,
        )
        best = None
        if meta["best_policy"]:
            n_layers = len(hidden) + 1
            best = PortablePolicy(
                kernels=tuple(arrays[f"best.{index}.kernel.{i}"] for i in range(n_layers)),
                biases=tuple(arrays[f"best.{index}.bias.{i}"] for i in range(n_layers)),
                log_std=arrays[f"best.{index}.log_std"],
                rescale_actions=rescale_actions,
            )
            if (best.obs_dim, best.act_dim, best.hidden) != (obs_dim, act_dim, tuple(hidden)):
                raise CheckpointError(f"lane {index}'s best policy has other sizes than its body's")
        failed_at = meta["failed_at"]
        if not (failed_at is None or _is_int(failed_at)) or not (
            meta["error"] is None or isinstance(meta["error"], str)
        ):
            raise CheckpointError(f"lane {index}'s failure is malformed")
        lanes.append(LaneSnapshot(record=record, best_policy=best, error=meta["error"], failed_at=failed_at))
    clocks = {name: float(metadata["clocks"][name]) for name in ("wall_s", "learn_s", "eval_s")}
    if not _is_int(metadata["next_eval"]):
        raise CheckpointError(f"next_eval {metadata['next_eval']!r} is not an integer")
    return Checkpoint(
        update=update,
        next_eval=metadata["next_eval"],
        states=states,
        lanes=lanes,
        clocks=clocks,
        started_at=str(metadata["started_at"]),
    )


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _split(items: list[Any], counts: np.ndarray) -> list[list[Any]]:
    """``items`` cut into consecutive pieces of ``counts``; every item must be used."""
    counts = [int(n) for n in np.asarray(counts).tolist()]
    if any(n < 0 for n in counts) or sum(counts) != len(items):
        raise CheckpointError(f"{len(items)} saved entries, the lanes' counts say {sum(counts)}")
    pieces, start = [], 0
    for n in counts:
        pieces.append(items[start : start + n])
        start += n
    return pieces


def _decode_column(kinds: np.ndarray, values: np.ndarray) -> list[Any]:
    if kinds.shape != values.shape or kinds.ndim != 1:
        raise CheckpointError("a training-log column is malformed")
    cells: list[Any] = []
    for kind, value in zip(kinds.tolist(), values.astype(np.float64).tolist(), strict=True):
        if kind == _INT:
            cells.append(int(value))
        elif kind == _FLOAT:
            cells.append(float(value))
        elif kind == _EMPTY:
            cells.append("")
        else:
            raise CheckpointError(f"a training-log cell of unknown kind {kind}")
    return cells


# --- progress -------------------------------------------------------------------------------


# --- the trainer's side ---------------------------------------------------------------------


class CheckpointKeeper:
    """Saves a training batch's checkpoints on schedule and keeps its progress file current.

    Args:
        schedule: where and how often.
        identity: the batch's identity, recorded in each checkpoint.
        n_updates: the batch's updates in all.
        lanes: runs in the batch.
        steps_per_update: env steps per run and update.
        start_update: the update training starts after (that of the checkpoint resumed from, or 0).
    """

    def __init__(
        self,
        schedule: CheckpointSchedule,
        *,
        identity: dict[str, Any],
        n_updates: int,
        lanes: int,
        steps_per_update: int,
        start_update: int,
    ) -> None:
        self.schedule = schedule
        self.identity = identity
        self.n_updates = n_updates
        self._lanes = lanes
        self._steps = steps_per_update
        self._last_update = start_update
        self._checkpoint_update = start_update or None
        self._last_save = self._last_progress = time.perf_counter()
        schedule.folder.mkdir(parents=True, exist_ok=True)
        self._write_progress(start_update)

    def after_update(self, update: int, snapshot: Callable[[], Checkpoint]) -> None:
        """Called after each update (its evaluation included): saves ``snapshot()`` if one is due
        (never after the last update), and rewrites the progress file every few seconds."""
        now = time.perf_counter()
        if update < self.n_updates and self.schedule.due(
            updates_since=update - self._last_update, seconds_since=now - self._last_save
        ):
            try:
                save_checkpoint(
                    self.schedule.path, snapshot(), identity=self.identity, n_updates=self.n_updates
                )
            except (OSError, TypeError, ValueError) as err:  # a lost checkpoint costs time, not the batch
                print(
                    f"morphcomp: could not write the checkpoint {self.schedule.path} ({first_line(err)}); "
                    "training goes on",
                    file=sys.stderr,
                    flush=True,
                )
            else:
                self._checkpoint_update = update
            self._last_update, self._last_save = update, time.perf_counter()
            self._write_progress(update)
        elif update == self.n_updates or now - self._last_progress >= PROGRESS_EVERY_S:
            self._write_progress(update)

    def _write_progress(self, update: int) -> None:
        with suppress(OSError):  # the progress file only informs `study status`
            write_progress(
                self.schedule.folder,
                update=update,
                updates=self.n_updates,
                lanes=self._lanes,
                steps_per_update=self._steps,
                checkpoint_update=self._checkpoint_update,
            )
        self._last_progress = time.perf_counter()
