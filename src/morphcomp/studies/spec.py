"""Study specs: one TOML file describes the whole grid of runs (bodies × tasks × controllers × seeds).

This module reads and validates a spec and plans its runs (:func:`plan_runs`); running them is
:mod:`morphcomp.studies.driver`'s.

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
    checkpoint_every_s = 300 # fast backend: a batch saves its state this often (wall seconds)

    [outcomes]               # optional: outcomes beyond fitness, computed for each done run
    energy = true            # effort, work, cost of transport, control energy (docs/outcomes.md)
    robustness = true        # return under seeded perturbations
    episodes = 10            # robustness: perturbed episodes per perturbation
    seed = 0                 # robustness: seeds the perturbations

The executor section says how to run, not what to run, so it is not part of the spec's identity
(:attr:`StudySpec.spec_hash`): a study started locally may be resumed on Ray.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import os
import reprlib
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from morphcomp import limits
from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.training.backends import BACKENDS, EVOGYM, get_backend

_Spec = TypeVar("_Spec")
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
    "outcomes",
}
OUTCOME_GROUPS = ("energy", "robustness", "transfer")
"""The outcome groups a spec's ``[outcomes]`` table can enable, in the order they are computed."""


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
        checkpoint_every_s: wall seconds between a fast batch's checkpoints (see
            :mod:`morphcomp.training.batch_checkpoint`); they change no result.
    """

    kind: ExecutorKind = "local"
    workers: int | None = None
    ray_address: str | None = None
    max_attempts: int = 3
    checkpoint_every_s: float = 300.0


@dataclass(frozen=True, kw_only=True)
class OutcomesSpec:
    """Which outcomes beyond fitness a study computes for each done run (docs/outcomes.md).

    Args:
        energy: :func:`morphcomp.evaluation.outcomes.energy_outcomes` on the run's evaluation episodes.
        robustness: :func:`morphcomp.evaluation.outcomes.robustness_outcomes` with its default
            perturbations.
        transfer: :func:`morphcomp.evaluation.outcomes.transfer_outcomes`: the best policy re-evaluated
            in real EvoGym (``evogym_fitness``), for runs trained on the fast backend.
        episodes: the robustness outcomes' perturbed episodes per perturbation.
        seed: the seed of the robustness outcomes' perturbations.
    """

    energy: bool = False
    robustness: bool = False
    transfer: bool = False
    episodes: int = 10
    seed: int = 0

    @property
    def groups(self) -> tuple[str, ...]:
        """The enabled groups, in :data:`OUTCOME_GROUPS` order."""
        return tuple(g for g in OUTCOME_GROUPS if getattr(self, g))

    def identity(self) -> dict[str, Any]:
        """What decides the outcomes' values (the robustness settings only where it is enabled)."""
        out: dict[str, Any] = {"energy": self.energy, "robustness": self.robustness}
        if self.robustness:
            out.update(episodes=self.episodes, seed=self.seed)
        if self.transfer:  # only where enabled, so that specs from before the group keep their hash
            out["transfer"] = True
        return out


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
    backend: str = EVOGYM
    executor: ExecutorSpec = field(default_factory=ExecutorSpec)
    outcomes: OutcomesSpec = field(default_factory=OutcomesSpec)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> StudySpec:
        """Reads and validates a TOML spec file."""
        return load_spec_file(Path(path), cls.from_dict)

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
            backend=_parse_str(data, "backend", EVOGYM),
            executor=parse_executor(data.get("executor", {})),
            outcomes=_parse_outcomes(data.get("outcomes", {})),
        )
        _check_training_fields(spec)
        return spec

    @property
    def fitness_protocol(self) -> str:
        """The fitness protocol the spec asks for: its override, or the presets' default."""
        from morphcomp.training.presets import HELD_OUT

        return str(self.overrides.get("fitness_protocol", HELD_OUT))

    def identity(self) -> dict[str, Any]:
        """Everything that decides which runs exist and what they compute (no executor).

        The outcomes appear only where some are enabled, so a spec without them keeps the hash
        it had before outcomes existed.
        """
        identity = {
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
        if self.outcomes.groups:
            identity["outcomes"] = self.outcomes.identity()
        return identity

    @property
    def spec_hash(self) -> str:
        """SHA-256 of :meth:`identity` as canonical JSON: a reformatted file keeps its hash."""
        canonical = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()


def load_spec_file(path: Path, parse: Callable[..., _Spec]) -> _Spec:
    """``parse(table, base_dir=...)`` of a spec file's TOML, every error prefixed with the file's path."""
    data = read_spec_file(path)
    try:
        return parse(data, base_dir=path.parent)
    except SpecError as err:
        raise SpecError(f"{path}: {err}") from None


def read_spec_file(path: Path) -> dict[str, Any]:
    """A spec file's TOML as a table; every way it can fail to read is one :class:`SpecError` line."""
    try:
        return tomllib.loads(path.read_text())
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
    from morphcomp.training.spec import validate_hidden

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
    try:
        limits.SEEDS.check(len(value), 'field "seeds": the number of seeds')
    except MorphcompError as err:
        raise SpecError(str(err)) from None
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
        from morphcomp.bodies.map_elites import MapElitesConfig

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


def parse_executor(value: Any) -> ExecutorSpec:
    """Validates a spec's ``[executor]`` table (also read back from a stored spec's text)."""
    if not isinstance(value, dict):
        raise SpecError('section "executor" must be a table')
    _reject_unknown_fields(
        "executor", value, {"kind", "workers", "ray_address", "max_attempts", "checkpoint_every_s"}
    )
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
        checkpoint_every_s=_parse_checkpoint_interval(value.get("checkpoint_every_s", 300.0)),
    )


def _parse_outcomes(value: Any) -> OutcomesSpec:
    if not isinstance(value, dict):
        raise SpecError('section "outcomes" must be a table such as energy = true, robustness = true')
    _reject_unknown_fields("outcomes", value, {*OUTCOME_GROUPS, "episodes", "seed"})
    for group in OUTCOME_GROUPS:
        if not isinstance(value.get(group, False), bool):
            raise SpecError(f'field "outcomes.{group}" must be true or false, got {_shown(value[group])}')
    robustness = value.get("robustness", False)
    for key in ("episodes", "seed"):
        if key in value and not robustness:
            raise SpecError(
                f'field "outcomes.{key}" sets the robustness outcomes\' {key}: add robustness = true, '
                f"or remove {key}"
            )
    seed = value.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise SpecError(f'field "outcomes.seed" must be an integer in 0..2**32-1, got {_shown(seed)}')
    return OutcomesSpec(
        energy=value.get("energy", False),
        robustness=robustness,
        transfer=value.get("transfer", False),
        episodes=_parse_positive_int(value, "episodes", 10, section="outcomes") or 10,
        seed=seed,
    )


def _parse_checkpoint_interval(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < float("inf"):
        raise SpecError(
            f'field "executor.checkpoint_every_s" must be a positive number of seconds, got {value!r}'
        )
    return float(value)


def _check_training_fields(spec: StudySpec) -> None:
    """Checks tasks, algo, preset and overrides with the training code's own validation."""
    from morphcomp.tasks import resolve_task
    from morphcomp.training import resolve_config

    for task in spec.tasks:
        try:
            resolve_task(task)
        except MorphcompError as err:
            raise SpecError(f'field "tasks": {err}') from None
    try:
        config = resolve_config(spec.algo, spec.preset, timesteps=spec.timesteps, overrides=spec.overrides)
    except MorphcompError as err:
        raise SpecError(f"training options: {err}") from None
    if spec.backend not in BACKENDS:
        raise SpecError(f'field "backend" must be one of {list(BACKENDS)}, got {spec.backend!r}')
    try:
        get_backend(spec.backend).check_spec(spec, config)
    except MorphcompError as err:
        raise SpecError(str(err)) from None


@dataclass(frozen=True, kw_only=True)
class RunPlan:
    """Everything a worker needs to train one run; picklable and small.

    Args:
        run_key: the run's id in the store.
        grid: the body's material codes.
        task: EvoGym task id.
        algo, preset: training algorithm and hyperparameter preset.
        hidden: the controller's hidden sizes.
        timesteps: training budget; None for the preset's.
        seed: the run's seed.
        overrides: hyperparameter overrides.
    """

    run_key: str
    grid: list[list[int]]
    task: str
    algo: str
    preset: str
    hidden: tuple[int, ...]
    timesteps: int | None
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict)


def run_key(body: Body, task: str, algo: str, hidden: tuple[int, ...], seed: int) -> str:
    """The run's id and folder name, e.g. ``7c858ec13f1d-Walker-v0-ppo-256x256-s0``."""
    return f"{body.key}-{task}-{algo}-{controller_name(hidden)}-s{seed}"


def plan_runs(spec: StudySpec, bodies: list[Body], *, fitness_protocol: str | None = None) -> list[RunPlan]:
    """Every run of the study: bodies × tasks × controllers × seeds, in a stable order.

    ``fitness_protocol`` is the store's (:meth:`morphcomp.studies.store.StudyStore.init_spec`), given to
    every run whose spec does not set one; None leaves the runs the preset's default.

    Raises:
        SpecError: more runs than :data:`morphcomp.limits.RUNS`, before any is planned.
    """
    count = len(spec.tasks) * len(spec.controllers) * len(spec.seeds) * len(bodies)
    try:
        limits.RUNS.check(count, "the study's runs (bodies × tasks × controllers × seeds)")
    except MorphcompError as err:
        raise SpecError(str(err)) from None
    overrides = dict(spec.overrides)
    if fitness_protocol is not None:
        overrides.setdefault("fitness_protocol", fitness_protocol)
    return [
        RunPlan(
            run_key=run_key(body, task, spec.algo, hidden, seed),
            grid=body.grid.tolist(),
            task=task,
            algo=spec.algo,
            preset=spec.preset,
            hidden=hidden,
            timesteps=spec.timesteps,
            seed=seed,
            overrides=dict(overrides),
        )
        for task in spec.tasks
        for hidden in spec.controllers
        for seed in spec.seeds
        for body in bodies
    ]
