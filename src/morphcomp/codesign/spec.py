"""A co-design spec: a study spec's training fields (one task, the ladder of controller sizes, a
batched backend, the executor and outcomes) and a ``[codesign]`` table for the search.

studies/codesign-demo.toml is a whole spec. The search is its ``[codesign]`` table, for example

```toml
[codesign]
algorithm = "map-elites"          # or "ga" (EvoGym's GA) or "random"
descriptors = "tradeoff"          # composite bins x controller size; or "paper"
evaluations = 64                  # children trained in all: the budget is evaluations x timesteps
batch_size = 16                   # children per generation (and the initial population)
```

docs/codesign.md gives every field.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from morphcomp import limits
from morphcomp.bodies.variation import parse_grid
from morphcomp.errors import MorphcompError
from morphcomp.studies.spec import SpecError, StudySpec, load_spec_file
from morphcomp.training.backends import BACKENDS, get_backend

Algorithm = Literal["map-elites", "ga", "random"]
ALGORITHMS: tuple[Algorithm, ...] = ("map-elites", "ga", "random")
Descriptors = Literal["tradeoff", "paper"]
DESCRIPTORS: tuple[Descriptors, ...] = ("tradeoff", "paper")


@dataclass(frozen=True, kw_only=True)
class SearchSettings:
    """The ``[codesign]`` table.

    Args:
        algorithm: ``map-elites`` (a child replaces its cell's elite only if fitter), ``ga`` (EvoGym's
            genetic algorithm: survivors from 60 % of the population falling to 0 %, the rest
            mutated from them) or ``random`` (new random bodies and sizes each generation).
        descriptors: ``tradeoff`` (composite morphology in ``composite_bins`` quantile bins × the
            controller size) or ``paper`` (the four metrics at 3 quantile levels × the size).
        evaluations: children trained in all, the initial population included.
        batch_size: children per generation, and the initial population's size.
        mutation_rate: each voxel's probability of being redrawn in a body mutation.
        size_mutation: the probability that a child's controller is one size up or down its
            parent's (the ladder of ``controllers``).
        composite_bins: the tradeoff descriptors' composite bins.
        grid: the body shape.
        reference: random valid bodies whose quantiles give the bin edges.
        seed: the search's seed: the same spec and seed give the same archive.
        qd_score_offset: subtracted from every elite's fitness in the QD-score.
        retrain_top_k: the best elites retrained at ``retrain_timesteps`` after the search (0: none).
        retrain_timesteps: the retraining budget.
    """

    algorithm: Algorithm = "map-elites"
    descriptors: Descriptors = "tradeoff"
    evaluations: int
    batch_size: int = 16
    mutation_rate: float = 0.1
    size_mutation: float = 0.5
    composite_bins: int = 9
    grid: tuple[int, int] = (5, 5)
    reference: int = 10_000
    seed: int = 0
    qd_score_offset: float = 0.0
    retrain_top_k: int = 5
    retrain_timesteps: int = 1_000_000


_FIELDS = {
    "algorithm", "descriptors", "evaluations", "batch_size", "mutation_rate", "size_mutation",
    "composite_bins", "grid", "reference", "seed", "qd_score_offset", "retrain_top_k", "retrain_timesteps",
}  # fmt: skip


def _integer(table: dict[str, Any], key: str, default: int | None, *, minimum: int = 1) -> int:
    value = table.get(key, default)
    if value is None:
        raise SpecError(f'field "codesign.{key}" is required: a positive integer')
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SpecError(f'field "codesign.{key}" must be an integer of at least {minimum}, got {value!r:.40}')
    return value


def _fraction(table: dict[str, Any], key: str, default: float, *, zero: bool) -> float:
    value = table.get(key, default)
    low_ok = (lambda v: v >= 0) if zero else (lambda v: v > 0)
    if isinstance(value, bool) or not isinstance(value, int | float) or not (low_ok(value) and value <= 1):
        bound = "[0, 1]" if zero else "(0, 1]"
        raise SpecError(f'field "codesign.{key}" must be a number in {bound}, got {value!r:.40}')
    return float(value)


def _choice(table: dict[str, Any], key: str, default: str, choices: tuple[str, ...]) -> Any:
    value = table.get(key, default)
    if value not in choices:
        raise SpecError(f'field "codesign.{key}" must be one of {list(choices)}, got {value!r:.40}')
    return value


def parse_search(table: Any) -> SearchSettings:
    """Validates a ``[codesign]`` table; every problem is one :class:`SpecError` line."""
    if not isinstance(table, dict):
        raise SpecError('section "codesign" is required: a table with at least evaluations = N')
    unknown = sorted(set(table) - _FIELDS)
    if unknown:
        raise SpecError(f'section "codesign": unknown field(s) {unknown}; known: {sorted(_FIELDS)}')
    try:
        grid = parse_grid(table.get("grid", "5x5"))
    except MorphcompError as err:
        raise SpecError(f'field "codesign.grid": {err}') from None
    offset = table.get("qd_score_offset", 0.0)
    if isinstance(offset, bool) or not isinstance(offset, int | float) or not abs(offset) < 1e12:
        raise SpecError(f'field "codesign.qd_score_offset" must be a finite number, got {offset!r:.40}')
    seed = _integer(table, "seed", 0, minimum=0)
    if seed >= 2**32:
        raise SpecError(f'field "codesign.seed" must be an integer in 0..2**32-1, got {seed}')
    settings = SearchSettings(
        algorithm=_choice(table, "algorithm", "map-elites", ALGORITHMS),
        descriptors=_choice(table, "descriptors", "tradeoff", DESCRIPTORS),
        evaluations=_integer(table, "evaluations", None),
        batch_size=_integer(table, "batch_size", 16, minimum=2),
        mutation_rate=_fraction(table, "mutation_rate", 0.1, zero=False),
        size_mutation=_fraction(table, "size_mutation", 0.5, zero=True),
        composite_bins=_integer(table, "composite_bins", 9),
        grid=grid,
        reference=_integer(table, "reference", 10_000, minimum=2),
        seed=seed,
        qd_score_offset=float(offset),
        retrain_top_k=_integer(table, "retrain_top_k", 5, minimum=0),
        retrain_timesteps=_integer(table, "retrain_timesteps", 1_000_000),
    )
    for limit, value, what in (
        (limits.RUNS, settings.evaluations + settings.retrain_top_k, 'field "codesign.evaluations" (with retrain_top_k)'),
        (limits.POPULATION, settings.batch_size, 'field "codesign.batch_size"'),
        (limits.LEVELS, settings.composite_bins, 'field "codesign.composite_bins"'),
        (limits.REFERENCE, settings.reference, 'field "codesign.reference"'),
    ):  # fmt: skip
        try:
            limit.check(value, what)
        except MorphcompError as err:
            raise SpecError(str(err)) from None
    if settings.evaluations < settings.batch_size:
        raise SpecError(
            f'field "codesign.evaluations" ({settings.evaluations}) is less than one generation '
            f"(batch_size {settings.batch_size}): raise evaluations or lower batch_size"
        )
    return settings


@dataclass(frozen=True, kw_only=True)
class CodesignSpec:
    """A validated co-design spec: the training of every child (``study``, a study spec without
    bodies of its own) and the search (``search``)."""

    study: StudySpec
    search: SearchSettings

    @property
    def name(self) -> str:
        return self.study.name

    @property
    def task(self) -> str:
        return self.study.tasks[0]

    @property
    def sizes(self) -> tuple[tuple[int, ...], ...]:
        """The controller ladder, smallest first as the spec lists it."""
        return self.study.controllers

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CodesignSpec:
        """Reads and validates a co-design TOML file."""
        return load_spec_file(Path(path), cls.from_dict)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, base_dir: Path = Path(".")) -> CodesignSpec:
        if not isinstance(data, dict):
            raise SpecError(f"a co-design spec must be a table of fields, got {type(data).__name__}")
        data = dict(data)
        search = parse_search(data.pop("codesign", None))
        if "bodies" in data:
            raise SpecError('a co-design spec has no "bodies" section: the search makes its bodies')
        # The study's own checks validate every training field; its bodies are the search's.
        data["bodies"] = {"source": "map_elites"}
        study = StudySpec.from_dict(data, base_dir=base_dir)
        if len(study.tasks) != 1:
            raise SpecError(f'field "tasks": a co-design searches one task, got {list(study.tasks)}')
        if not get_backend(study.backend).batched:
            batched = ", ".join(f'"{name}"' for name, backend in BACKENDS.items() if backend.batched)
            raise SpecError(f'field "backend" must be {batched}: a generation trains its children as batches')
        if study.seeds != (0,):
            raise SpecError('field "seeds" is not used by a co-design: set codesign.seed instead')
        return cls(study=study, search=search)

    def identity(self) -> dict[str, Any]:
        """What decides the search's children and results (no executor)."""
        study = self.study.identity()
        study.pop("bodies")
        return {"study": study, "codesign": {**asdict(self.search), "grid": list(self.search.grid)}}

    @property
    def spec_hash(self) -> str:
        canonical = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()
