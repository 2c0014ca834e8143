"""Study specs: one TOML file describes the whole grid of runs (bodies × tasks × controllers × seeds).

A spec looks like ``studies/demo.toml``::

    name = "demo"
    tasks = ["Walker-v0"]
    controllers = [[16, 16], [64, 64]]     # hidden sizes of each controller architecture
    algo = "ppo"
    preset = "sane"
    timesteps = 16384
    seeds = [0]

    [bodies]                 # either a MAP-Elites run ...
    source = "map_elites"
    max_bodies = 6           # optional: an evenly spread subset of the elites, by composite
    [bodies.map_elites]      # the keys of `morphcomp bodies`
    population = 50
    generations = 100

    # ... or a folder of body files:  [bodies] source = "folder"  path = "my_bodies"

    [overrides]              # hyperparameter overrides, as `morphcomp train --set key=value`
    n_steps = 256

    [executor]
    kind = "local"           # or "ray"
    workers = 2              # default: one per core
    max_attempts = 3         # a failed or interrupted run is retried up to this many times in all

The executor section says how to run, not what to run, so it is not part of the spec's identity
(:attr:`StudySpec.spec_hash`): a study started locally may be resumed on Ray.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import io
import json
import os
import reprlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from morphcomp import __version__
from morphcomp.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.executors import (
    BatchOutcome,
    BatchTask,
    LocalExecutor,
    RayExecutor,
    RunOutcome,
    RunTask,
    Worker,
    execute_batch,
    execute_run,
)
from morphcomp.fileio import atomic_write_bytes
from morphcomp.metrics import compute_metrics
from morphcomp.store import StudyStore, load_dataset

BACKENDS = ("evogym", "fast")
ExecutorKind = Literal["local", "ray"]
EXECUTOR_KINDS: tuple[ExecutorKind, ...] = ("local", "ray")
TOP_LEVEL_KEYS = {
    "name",
    "tasks",
    "controllers",
    "algo",
    "preset",
    "timesteps",
    "seeds",
    "bodies",
    "overrides",
    "executor",
    "backend",
}


# How much of a bad value a message quotes.
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 60


class SpecError(MorphcompError):
    """An invalid study spec; the message names the field."""


@dataclass(frozen=True, kw_only=True)
class ExecutorSpec:
    """How a study runs.

    Args:
        kind: ``local`` (a process per run, up to ``workers`` at once) or ``ray``.
        workers: concurrent runs; default one per core (local) or the cluster's CPUs (ray).
        ray_address: an existing Ray cluster to connect to; default a local instance.
        max_attempts: how many times a run may be started before it stays failed.
    """

    kind: ExecutorKind = "local"
    workers: int | None = None
    ray_address: str | None = None
    max_attempts: int = 3


@dataclass(frozen=True, kw_only=True)
class BodySource:
    """Where a study's bodies come from.

    Args:
        source: ``map_elites`` or ``folder``.
        map_elites: the MAP-Elites config keys (as ``morphcomp bodies``), for ``map_elites``.
        max_bodies: train only this many elites, spread evenly over composite complexity.
        path: the folder of body files (.json, .npz), for ``folder``; relative to the spec file.
    """

    source: Literal["map_elites", "folder"]
    map_elites: dict[str, Any] = field(default_factory=dict)
    max_bodies: int | None = None
    path: Path | None = None


@dataclass(frozen=True, kw_only=True)
class StudySpec:
    """A validated study spec; build it with :meth:`load` or :meth:`from_dict`."""

    name: str
    bodies: BodySource
    tasks: tuple[str, ...]
    controllers: tuple[tuple[int, ...], ...]
    algo: str = "ppo"
    preset: str = "paper"
    timesteps: int | None = None
    seeds: tuple[int, ...] = (0,)
    overrides: dict[str, Any] = field(default_factory=dict)
    backend: str = "evogym"
    executor: ExecutorSpec = field(default_factory=ExecutorSpec)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> StudySpec:
        """Reads and validates a TOML spec file."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise SpecError(f"{path}: no such spec file") from None
        except (OSError, UnicodeDecodeError) as err:
            raise SpecError(f"{path}: cannot read spec ({err})") from None
        except tomllib.TOMLDecodeError as err:
            raise SpecError(f"{path}: not valid TOML ({err})") from None
        except RecursionError:
            raise SpecError(f"{path}: not valid TOML (arrays or tables nested too deeply)") from None
        except ValueError as err:
            # tomllib lets int() refuse an integer of over 4,300 digits with a plain ValueError.
            raise SpecError(f"{path}: not valid TOML ({err})") from None
        try:
            return cls.from_dict(data, base_dir=path.parent)
        except SpecError as err:
            raise SpecError(f"{path}: {err}") from None

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, base_dir: Path = Path(".")) -> StudySpec:
        """Validates a parsed spec; relative body folders resolve against ``base_dir``."""
        if not isinstance(data, dict):
            raise SpecError(f"a study spec must be a table of fields, got {type(data).__name__}")
        _reject_dates(data)
        unknown = sorted(set(data) - TOP_LEVEL_KEYS)
        if unknown:
            raise SpecError(f"unknown field(s) {unknown}; known fields: {sorted(TOP_LEVEL_KEYS)}")
        name = data.get("name")
        if not isinstance(name, str) or not name.strip():
            raise SpecError('field "name" must be a non-empty string')
        spec = cls(
            name=name,
            bodies=_parse_bodies(data.get("bodies"), base_dir),
            tasks=_parse_tasks(data.get("tasks")),
            controllers=_parse_controllers(data.get("controllers")),
            algo=_parse_str(data, "algo", "ppo"),
            preset=_parse_str(data, "preset", "paper"),
            timesteps=_parse_positive_int(data, "timesteps", None),
            seeds=_parse_seeds(data.get("seeds", [0])),
            overrides=_parse_overrides(data.get("overrides", {})),
            backend=_parse_str(data, "backend", "evogym"),
            executor=_parse_executor(data.get("executor", {})),
        )
        _check_training_fields(spec)
        return spec

    def identity(self) -> dict[str, Any]:
        """Everything that decides which runs exist and what they compute (no executor)."""
        return {
            "name": self.name,
            "bodies": {
                "source": self.bodies.source,
                "map_elites": self.bodies.map_elites,
                "max_bodies": self.bodies.max_bodies,
                "path": str(self.bodies.path.resolve()) if self.bodies.path else None,
            },
            "tasks": list(self.tasks),
            "controllers": [list(c) for c in self.controllers],
            "algo": self.algo,
            "preset": self.preset,
            "timesteps": self.timesteps,
            "seeds": list(self.seeds),
            "overrides": self.overrides,
            "backend": self.backend,
        }

    @property
    def spec_hash(self) -> str:
        """SHA-256 of :meth:`identity` as canonical JSON: a reformatted file keeps its hash."""
        canonical = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()


def controller_name(hidden: tuple[int, ...]) -> str:
    """``(256, 256)`` → ``"256x256"``; ``()`` (a linear policy) → ``"linear"``."""
    return "x".join(str(h) for h in hidden) if hidden else "linear"


def _shown(value: Any) -> str:
    """``repr(value)`` cut to a line's worth, and not recursing into deep nesting, for a message."""
    return _REPR.repr(value)


def _field_name(name: str) -> str:
    """A field's dotted name for a message, quoted; escaped where a TOML key holds a line break."""
    return f'"{name}"' if name.isprintable() else _shown(name)


def _reject_dates(data: dict[str, Any]) -> None:
    """Refuses TOML's dates and times anywhere in a spec: no field takes one, and the spec's
    identity (:attr:`StudySpec.spec_hash`) is JSON, which has none."""
    pending: list[tuple[str, Any]] = [("", data)]
    while pending:
        where, value = pending.pop()
        if isinstance(value, dt.date | dt.time):
            raise SpecError(
                f"field {_field_name(where)} holds a date or time ({value}); no spec field takes one"
            )
        if isinstance(value, dict):
            pending += [(f"{where}.{key}" if where else str(key), item) for key, item in value.items()]
        elif isinstance(value, list):
            pending += [(where, item) for item in value]


def _parse_str(data: dict[str, Any], key: str, default: str) -> str:
    value = data.get(key, default)
    if not isinstance(value, str) or not value:
        raise SpecError(f'field "{key}" must be a non-empty string, got {value!r}')
    return value


def _parse_positive_int(
    data: dict[str, Any], key: str, default: int | None, *, section: str | None = None
) -> int | None:
    value = data.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        name = f"{section}.{key}" if section else key
        raise SpecError(f'field "{name}" must be a positive integer, got {value!r}')
    return value


def _reject_unknown_fields(section: str, value: dict[str, Any], known: set[str]) -> None:
    unknown = sorted(set(value) - known)
    if unknown:
        raise SpecError(f'section "{section}": unknown field(s) {unknown}; known: {sorted(known)}')


def _parse_tasks(value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(t, str) and t for t in value):
        raise SpecError('field "tasks" must be a non-empty list of EvoGym ids, e.g. ["Walker-v0"]')
    if len(set(value)) != len(value):
        raise SpecError(f'field "tasks" lists a task twice: {value}')
    return tuple(value)


def _parse_controllers(value: Any) -> tuple[tuple[int, ...], ...]:
    from morphcomp.control.spec import validate_hidden

    example = "e.g. [[16, 16], [64, 64], [256, 256]]"
    if not isinstance(value, list) or not value:
        raise SpecError(f'field "controllers" must be a non-empty list of hidden-size lists, {example}')
    controllers = []
    for entry in value:
        if not isinstance(entry, list):
            raise SpecError(
                f'field "controllers": {_shown(entry)} is not a list of positive layer sizes, {example}'
            )
        try:
            # The training code's own check, with its size bounds: a run of a larger controller fails.
            controllers.append(validate_hidden(entry))
        except MorphcompError as err:
            raise SpecError(f'field "controllers": {err}') from None
    if len(set(controllers)) != len(controllers):
        raise SpecError(f'field "controllers" lists an architecture twice: {_shown(value)}')
    return tuple(controllers)


def _parse_seeds(value: Any) -> tuple[int, ...]:
    if (
        not isinstance(value, list)
        or not value
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**32 for s in value)
    ):
        # 2**32: NumPy's legacy seed, which SB3 sets, takes 32 bits; a larger seed fails every run.
        raise SpecError(
            f'field "seeds" must be a non-empty list of integers in 0..2**32-1, got {_shown(value)}'
        )
    if len(set(value)) != len(value):
        raise SpecError(f'field "seeds" lists a seed twice: {_shown(value)}')
    return tuple(value)


def _parse_overrides(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise SpecError('section "overrides" must be a table of hyperparameter = value')
    for key, item in value.items():
        # What `morphcomp train --set` can say, plus flat lists (such as SAC's train_freq = [1, "episode"]).
        scalars = item if isinstance(item, list) else [item]
        if not all(isinstance(x, bool | int | float | str) for x in scalars):
            raise SpecError(
                f"field {_field_name(f'overrides.{key}')} must be a number, a string, true/false "
                f"or a list of those, got {_shown(item)}"
            )
    return dict(value)


def _parse_bodies(value: Any, base_dir: Path) -> BodySource:
    if not isinstance(value, dict):
        raise SpecError('section "bodies" is required: source = "map_elites" or source = "folder"')
    _reject_unknown_fields("bodies", value, {"source", "map_elites", "max_bodies", "path"})
    source = value.get("source")
    max_bodies = _parse_positive_int(value, "max_bodies", None, section="bodies")
    if source == "map_elites":
        config = value.get("map_elites", {})
        if not isinstance(config, dict):
            raise SpecError('field "bodies.map_elites" must be a table of MAP-Elites settings')
        from morphcomp.map_elites import MapElitesConfig

        # Checked here too, as MapElitesConfig's own message quotes an unknown key unescaped.
        known = {f.name for f in dataclasses.fields(MapElitesConfig)}
        _reject_unknown_fields("bodies.map_elites", config, known)
        try:
            MapElitesConfig.from_dict(config)
        except MorphcompError as err:
            raise SpecError(f'section "bodies.map_elites": {err}') from None
        return BodySource(source="map_elites", map_elites=dict(config), max_bodies=max_bodies)
    if source == "folder":
        folder = value.get("path")
        if not isinstance(folder, str) or not folder:
            raise SpecError('field "bodies.path" must name a folder of body files when source = "folder"')
        try:
            path = (base_dir / folder).resolve()
            is_dir = path.is_dir()
        except (OSError, ValueError) as err:
            # ValueError: a NUL byte in the name; OSError: a name too long for the file system.
            raise SpecError(f'field "bodies.path": {_shown(folder)} cannot be a folder ({err})') from None
        if not is_dir:
            raise SpecError(f'field "bodies.path": {path} is not a folder')
        return BodySource(source="folder", path=path, max_bodies=max_bodies)
    raise SpecError(f'field "bodies.source" must be "map_elites" or "folder", got {source!r}')


def _parse_executor(value: Any) -> ExecutorSpec:
    if not isinstance(value, dict):
        raise SpecError('section "executor" must be a table')
    _reject_unknown_fields("executor", value, {"kind", "workers", "ray_address", "max_attempts"})
    kind = value.get("kind", "local")
    if kind not in EXECUTOR_KINDS:
        raise SpecError(f'field "executor.kind" must be one of {list(EXECUTOR_KINDS)}, got {kind!r}')
    address = value.get("ray_address")
    if address is not None and not isinstance(address, str):
        raise SpecError('field "executor.ray_address" must be a string such as "ray://head:10001" or "auto"')
    return ExecutorSpec(
        kind=kind,
        workers=_parse_positive_int(value, "workers", None, section="executor"),
        ray_address=address,
        max_attempts=_parse_positive_int(value, "max_attempts", 3, section="executor") or 3,
    )


def _check_training_fields(spec: StudySpec) -> None:
    """Checks tasks, algo, preset and overrides with the training code's own validation."""
    from morphcomp.control import resolve_config
    from morphcomp.tasks import resolve_task

    for task in spec.tasks:
        try:
            resolve_task(task)
        except MorphcompError as err:
            raise SpecError(f'field "tasks": {err}') from None
    try:
        resolve_config(spec.algo, spec.preset, timesteps=spec.timesteps, overrides=spec.overrides)
    except MorphcompError as err:
        raise SpecError(f"training options: {err}") from None
    if spec.backend not in BACKENDS:
        raise SpecError(f'field "backend" must be one of {list(BACKENDS)}, got {spec.backend!r}')
    if spec.backend == "fast":
        from morphcomp.control.ppo_jax import PPOConfig
        from morphcomp.sim.tasks import TASKS as FAST_TASKS

        missing = [task for task in spec.tasks if task not in FAST_TASKS]
        if missing:
            raise SpecError(
                f'field "tasks": the fast backend has no {", ".join(missing)} (it has {", ".join(FAST_TASKS)}); '
                'use backend = "evogym"'
            )
        config = resolve_config(spec.algo, spec.preset, timesteps=spec.timesteps, overrides=spec.overrides)
        try:
            for hidden in spec.controllers:
                PPOConfig.from_train_config(config, hidden=hidden)
        except MorphcompError as err:
            raise SpecError(f'backend "fast": {err}') from None


# --- running a study ------------------------------------------------------------------------


@dataclass(frozen=True)
class StudyBody:
    """A body of a study, with its MAP-Elites cell (None for bodies from a folder)."""

    body: Body
    cell: tuple[int, ...] | None


def resolve_bodies(spec: StudySpec, study_dir: Path, *, progress: bool = True) -> list[StudyBody]:
    """The bodies a study trains on.

    MAP-Elites runs once; its archive is saved in ``STUDY_DIR/bodies/`` and reloaded on resume,
    so a resumed study trains exactly the bodies it started with.
    """
    if spec.bodies.source == "folder":
        assert spec.bodies.path is not None
        files = sorted(p for p in spec.bodies.path.iterdir() if p.suffix in (".json", ".npz"))
        if not files:
            raise SpecError(f'field "bodies.path": {spec.bodies.path} holds no .json or .npz body files')
        unique: dict[str, StudyBody] = {}
        for path in files:
            body = Body.load(path)
            unique.setdefault(body.key, StudyBody(body, None))
        chosen = sorted(unique.values(), key=lambda b: (compute_metrics(b.body).composite, b.body.text))
    else:
        from morphcomp.map_elites import Archive, MapElitesConfig, run_map_elites

        archive_dir = study_dir / "bodies"
        if (archive_dir / "archive.json").exists():
            archive = Archive.load(archive_dir)
        else:
            archive = run_map_elites(MapElitesConfig.from_dict(spec.bodies.map_elites), progress=progress)
            archive.save(archive_dir)
        chosen = [StudyBody(elite.body, tuple(elite.cell)) for elite in archive.elites]
        chosen.sort(key=lambda b: (compute_metrics(b.body).composite, b.cell))
    return spread_subset(chosen, spec.bodies.max_bodies)


def spread_subset(bodies: list[StudyBody], limit: int | None) -> list[StudyBody]:
    """``limit`` bodies at evenly spaced positions of the list (all of them without a limit)."""
    if limit is None or limit >= len(bodies):
        return bodies
    if limit == 1:
        return [bodies[len(bodies) // 2]]
    step = (len(bodies) - 1) / (limit - 1)
    return [bodies[round(i * step)] for i in range(limit)]


def run_key(body: Body, task: str, algo: str, hidden: tuple[int, ...], seed: int) -> str:
    """The run's id and folder name, e.g. ``7c858ec13f1d-Walker-v0-ppo-256x256-s0``."""
    return f"{body.key}-{task}-{algo}-{controller_name(hidden)}-s{seed}"


def plan_runs(spec: StudySpec, bodies: list[StudyBody]) -> list[RunTask]:
    """Every run of the study: bodies × tasks × controllers × seeds, in a stable order."""
    return [
        RunTask(
            run_key=run_key(sb.body, task, spec.algo, hidden, seed),
            grid=sb.body.grid.tolist(),
            task=task,
            algo=spec.algo,
            preset=spec.preset,
            hidden=hidden,
            timesteps=spec.timesteps,
            seed=seed,
            overrides=dict(spec.overrides),
        )
        for task in spec.tasks
        for hidden in spec.controllers
        for seed in spec.seeds
        for sb in bodies
    ]


def open_study(spec: StudySpec, spec_text: str, study_dir: Path, *, progress: bool = True) -> StudyStore:
    """Creates or reopens the store, refusing a different spec, and records bodies and runs."""
    store = StudyStore(study_dir, create=True)
    try:
        store.init_spec(
            spec_hash=spec.spec_hash,
            spec_text=spec_text,
            spec_json=json.dumps(spec.identity(), sort_keys=True),
            version=__version__,
        )
        bodies = resolve_bodies(spec, study_dir, progress=progress)
        store.check_bodies([sb.body.key for sb in bodies])
        store.add_bodies(
            (sb.body.key, sb.body.text, sb.body.grid.tolist(), None if sb.cell is None else list(sb.cell),
             compute_metrics(sb.body).to_json())
            for sb in bodies
        )  # fmt: skip
        store.add_runs(
            (t.run_key, Body.from_grid(t.grid).key, t.task, t.algo, controller_name(t.hidden), t.seed)
            for t in plan_runs(spec, bodies)
        )
    except BaseException:
        store.close()
        raise
    return store


def batch_runs(tasks: list[RunTask], planned: list[RunTask]) -> list[BatchTask]:
    """The fast backend's batches of ``tasks``: one per task and architecture, every body and seed
    a lane, padded for every body of the ``planned`` group, so that a batch retrained after an
    interruption (the same runs) runs the same arithmetic as the first time."""
    from morphcomp.sim.env import BatchedTask

    groups: dict[tuple[str, tuple[int, ...]], list[RunTask]] = {}
    for task in tasks:
        groups.setdefault((task.task, task.hidden), []).append(task)
    batches = []
    for (task, hidden), runs in groups.items():
        grids = [np.asarray(t.grid) for t in planned if (t.task, t.hidden) == (task, hidden)]
        padding = {k: int(v) for k, v in BatchedTask.padding_for(task, grids)._asdict().items()}
        digest = hashlib.sha256("\n".join(r.run_key for r in runs).encode()).hexdigest()[:12]
        key = f"batch-{task}-{runs[0].algo}-{controller_name(hidden)}-{len(runs)}runs-{digest}"
        batches.append(BatchTask(run_key=key, runs=tuple(runs), padding=padding))
    return batches


def make_executor(spec: ExecutorSpec, worker: Worker = execute_run) -> LocalExecutor | RayExecutor:
    """The executor an :class:`ExecutorSpec` names."""
    if spec.kind == "ray":
        return RayExecutor(address=spec.ray_address, workers=spec.workers, worker=worker)
    return LocalExecutor(workers=spec.workers, worker=worker)


def run_study(
    spec: StudySpec,
    spec_text: str,
    study_dir: Path,
    *,
    executor: ExecutorSpec | None = None,
    progress: bool = True,
    worker: Worker | None = None,
) -> dict[str, int]:
    """Runs (or resumes) a study until every run is done or out of attempts; returns status counts.

    Args:
        spec: the validated spec.
        spec_text: its TOML text, kept in the store for the report.
        study_dir: the study folder; an existing one resumes if its spec is the same.
        executor: how to run; default the spec's own executor section.
        progress: show a progress bar of runs.
        worker: the function each worker runs (tests substitute one that crashes); default
            :func:`~morphcomp.executors.execute_run`, or :func:`~morphcomp.executors.execute_batch`
            for the fast backend, whose unit of work is a batch (:func:`batch_runs`).
    """
    from tqdm import tqdm

    executor = executor or spec.executor
    fast = spec.backend == "fast"
    if worker is None:
        worker = execute_batch if fast else execute_run
    if fast and executor.kind == "local" and executor.workers is None:
        # A batch already uses every core (the simulator's kernel runs its robots in parallel).
        executor = dataclasses.replace(executor, workers=1)
    study_dir = Path(study_dir)
    with open_study(spec, spec_text, study_dir, progress=progress) as store:
        store.recover_interrupted()
        by_key = {t.run_key: t for t in plan_runs(spec, resolve_bodies(spec, study_dir, progress=False))}
        counts = store.counts()
        total = sum(counts.values())
        bar = tqdm(
            total=total,
            initial=counts["done"],
            desc=f"study {spec.name}",
            unit="run",
            disable=not progress,
            dynamic_ncols=True,
        )

        def on_start(task: RunTask) -> None:
            store.mark_running(task.run_key)
            bar.set_postfix_str(_postfix(store), refresh=True)

        def on_outcome(outcome: RunOutcome) -> None:
            if outcome.result is not None:
                store.complete_run(outcome.run_key, outcome.result, outcome.artefacts)
            else:
                store.mark_failed(outcome.run_key, outcome.error or "unknown failure")
            status = (
                "done" if outcome.result is not None and outcome.result.get("status") == "done" else "failed"
            )
            if status == "done":
                bar.update(1)
            else:
                bar.write(f"run {outcome.run_key} failed: {outcome.error}")
            bar.set_postfix_str(_postfix(store), refresh=True)

        def on_batch_start(batch: BatchTask) -> None:
            for task in batch.runs:
                on_start(task)

        def on_batch_outcome(outcome: BatchOutcome | RunOutcome) -> None:
            if isinstance(outcome, BatchOutcome):
                for run in outcome.outcomes:
                    on_outcome(run)
                return
            for task in batches[outcome.run_key].runs:  # the batch's process died: every run fails
                on_outcome(RunOutcome(task.run_key, None, b"", outcome.error))

        try:
            while True:
                todo = [by_key[row.run_key] for row in store.runs_to_start(executor.max_attempts)]
                if not todo:
                    break
                if fast:
                    batches = {batch.run_key: batch for batch in batch_runs(todo, list(by_key.values()))}
                    make_executor(executor, worker).run(
                        list(batches.values()), on_start=on_batch_start, on_outcome=on_batch_outcome
                    )
                else:
                    make_executor(executor, worker).run(todo, on_start=on_start, on_outcome=on_outcome)
        finally:
            bar.close()
        return store.counts()


def _postfix(store: StudyStore) -> str:
    counts = store.counts()
    return f"running={counts['running']} failed={counts['failed']} pending={counts['pending']}"


@dataclass(frozen=True)
class StudyStatus:
    """Counts, an ETA and failures of a study.

    Attributes:
        name: the study's name.
        counts: runs per status.
        mean_run_s: mean wall time of done runs (None before the first).
        eta_s: remaining runs × mean_run_s / workers (fast backend: remaining batches, one per task
            and architecture; None before the first done run).
        workers: the worker count the ETA assumes.
        failures: (run_key, attempts, error) of failed runs.
    """

    name: str
    counts: dict[str, int]
    mean_run_s: float | None
    eta_s: float | None
    workers: int
    failures: list[tuple[str, int, str | None]]


def study_status(study_dir: Path) -> StudyStatus:
    """Reads a study's progress from its store (it may be running at the same time)."""
    with StudyStore(Path(study_dir)) as store:
        spec_json = json.loads(store.get_meta("spec_json") or "{}")
        executor = _recorded_executor(store.get_meta("spec_text") or "")
        counts = store.counts()
        walls = [row["wall_time_s"] for row in store.done_rows() if row["wall_time_s"] is not None]
        failures = [(r.run_key, r.attempts, r.error) for r in store.runs("failed")]
        to_start = store.runs_to_start(executor.max_attempts)
        retryable = len(to_start) - counts["pending"]
        running = store.runs("running")
    mean = sum(walls) / len(walls) if walls else None
    if spec_json.get("backend") == "fast":
        # A batch's runs train together, each taking the batch's whole wall time.
        workers = executor.workers or 1
        remaining = len({(r.task, r.controller) for r in [*to_start, *running]})
    else:
        workers = executor.workers or os.cpu_count() or 1
        remaining = counts["pending"] + counts["running"] + retryable
    eta = None if mean is None else remaining * mean / workers
    return StudyStatus(spec_json.get("name", "?"), counts, mean, eta, workers, failures)


def _recorded_executor(spec_text: str) -> ExecutorSpec:
    """The executor section of the spec the study was started with (defaults if unreadable)."""
    try:
        return _parse_executor(tomllib.loads(spec_text).get("executor", {}))
    except (tomllib.TOMLDecodeError, SpecError):
        return ExecutorSpec()


def export_dataset(study_dir: Path, out: Path) -> int:
    """Writes the dataset (one row per done run) as CSV or Parquet, atomically; returns the rows."""
    out = Path(out)
    if out.suffix not in (".csv", ".parquet"):
        raise MorphcompError(f"cannot export to {out.name}: use a .csv or .parquet file name")
    frame = load_dataset(Path(study_dir))
    buffer = io.BytesIO()
    if out.suffix == ".csv":
        frame.to_csv(buffer, index=False)
    else:
        frame.to_parquet(buffer, index=False)
    try:
        atomic_write_bytes(out, buffer.getvalue())
    except OSError as err:
        raise MorphcompError(f"cannot write {out}: {err.strerror}") from None
    return len(frame)
