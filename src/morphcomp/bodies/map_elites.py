"""MAP-Elites over the four morphology metrics: a reproducible archive of diverse valid bodies.

This is Algorithm 1 of the paper with its "place the offspring if the cell is empty" rule: a cell keeps
the first valid body that reaches it (the first ``per_cell`` distinct bodies when ``per_cell > 1``).
The feature space is the four normalised metrics of :mod:`morphcomp.bodies.metrics`, each cut into ``levels``
bins by edges ``e_1 < … < e_{levels-1}``; a value ``v`` goes to bin ``#{k : v >= e_k}``.

Everything is vectorised over batches of grids (sampling, mutation, validity, metrics, binning) and
driven by one seeded :class:`numpy.random.Generator`, so the default 5×5 run (100 × 1000 offspring)
takes seconds and the same seed gives the same archive. ``docs/map_elites.md`` explains the choices.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from morphcomp import __version__, limits
from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import METRIC_NAMES, MorphologyMetrics, compute_metrics, normalized_matrix
from morphcomp.bodies.variation import config_error, mutate, parse_grid, positive_int, sample_bodies
from morphcomp.errors import MorphcompError
from morphcomp.fileio import atomic_write_text, staged_folder

BinMode = Literal["quantile", "range", "fixed"]
BIN_MODES: tuple[BinMode, ...] = ("quantile", "range", "fixed")


_ARCHIVE_FILE = "archive.json"
# The figures morphcomp.plots.archive.draw_archive_figures adds to a saved folder (heatmap, gallery):
# named here, in the module that owns the folder's layout, so Archive.save knows them as its own.
ARCHIVE_FIGURES = ("archive.png", "gallery.png")


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


def _parse_edges(edges: Any, levels: int) -> dict[str, list[float]]:
    if not isinstance(edges, Mapping):
        raise config_error("edges", f"expected a table of metric name -> edge list, got {edges!r}")
    unknown = sorted(set(edges) - set(METRIC_NAMES))
    if unknown:
        raise config_error(
            "edges", f"unknown metric {unknown[0]!r}: the metrics are {', '.join(METRIC_NAMES)}"
        )
    missing = [name for name in METRIC_NAMES if name not in edges]
    if missing:
        raise config_error("edges", f"no edges for {', '.join(missing)}: fixed bins need all four metrics")
    parsed = {}
    for name in METRIC_NAMES:
        values = edges[name]
        if isinstance(values, np.ndarray):
            values = values.tolist()
        if not isinstance(values, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in values
        ):
            raise config_error("edges", f"{name}: expected a list of numbers, got {values!r}")
        floats = [float(v) for v in values]
        if len(floats) != levels - 1:
            raise config_error(
                "edges", f"{name}: {levels} levels need {levels - 1} edges, got {len(floats)} ({floats})"
            )
        if not all(math.isfinite(v) for v in floats):
            raise config_error("edges", f"{name}: edges must be finite numbers, got {floats}")
        if any(b <= a for a, b in itertools.pairwise(floats)):
            raise config_error("edges", f"{name}: edges must be strictly increasing, got {floats}")
        parsed[name] = floats
    return parsed


@dataclass(frozen=True, kw_only=True)
class MapElitesConfig:
    """Settings of one MAP-Elites run; validated on construction.

    Args:
        grid: body shape (H, W).
        levels: bins per metric; the archive has ``levels ** 4`` cells.
        bins: how the bin edges are chosen: ``quantile`` (quantiles of the reference sample),
            ``range`` (equal width over the reference sample's min–max) or ``fixed`` (``edges``).
        edges: for ``fixed``: ``levels - 1`` strictly increasing edges per metric, on normalised values.
        population: size of the random initial population, and offspring per generation.
        generations: number of generations; ``generations × population`` offspring in all.
        mutation_rate: probability that a voxel is redrawn when a parent is mutated.
        per_cell: bodies kept per cell, the first ``per_cell`` distinct ones that reach it.
        reference: number of random valid bodies whose metrics give the ``quantile``/``range`` edges.
        seed: seed of the run's random generator.
    """

    grid: tuple[int, int] = (5, 5)
    levels: int = 3
    bins: BinMode = "quantile"
    edges: dict[str, list[float]] | None = None
    population: int = 100
    generations: int = 1000
    mutation_rate: float = 0.1
    per_cell: int = 1
    reference: int = 10000
    seed: int = 0

    def __post_init__(self) -> None:
        set_field = object.__setattr__
        set_field(self, "grid", parse_grid(self.grid))
        set_field(self, "levels", positive_int("levels", self.levels, limit=limits.LEVELS))
        if self.bins not in BIN_MODES:
            raise config_error("bins", f"unknown mode {self.bins!r}: choose one of {', '.join(BIN_MODES)}")
        if self.bins == "fixed":
            if self.edges is None:
                raise config_error("edges", "bins 'fixed' needs edges for all four metrics")
            set_field(self, "edges", _parse_edges(self.edges, self.levels))
        elif self.edges is not None:
            raise config_error(
                "edges", f"edges are given but bins is {self.bins!r}: set bins to 'fixed' to use them"
            )
        set_field(self, "population", positive_int("population", self.population, limit=limits.POPULATION))
        set_field(
            self,
            "generations",
            positive_int("generations", self.generations, minimum=0, limit=limits.GENERATIONS),
        )
        rate = self.mutation_rate
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < rate <= 1:
            raise config_error("mutation_rate", f"must be a probability in (0, 1], got {rate!r}")
        set_field(self, "mutation_rate", float(rate))
        set_field(self, "per_cell", positive_int("per_cell", self.per_cell, limit=limits.PER_CELL))
        minimum_reference = 0 if self.bins == "fixed" else 2
        set_field(
            self,
            "reference",
            positive_int("reference", self.reference, minimum=minimum_reference, limit=limits.REFERENCE),
        )
        set_field(self, "seed", positive_int("seed", self.seed, minimum=0))

    @property
    def n_cells(self) -> int:
        """Number of cells, ``levels ** 4``."""
        return self.levels ** len(METRIC_NAMES)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MapElitesConfig:
        """Builds a config from a mapping with the field names as keys (``grid`` may be ``"5x5"``).

        Raises:
            MorphcompError: naming the unknown key or the bad field.
        """
        if not isinstance(data, Mapping):
            raise MorphcompError(f"map-elites settings must be a table, got {type(data).__name__}")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise config_error(unknown[0], f"unknown setting; the settings are {', '.join(sorted(known))}")
        return cls(**dict(data))

    def to_dict(self) -> dict[str, Any]:
        """The settings as plain JSON/TOML values; ``from_dict(to_dict())`` gives an equal config."""
        return {
            "grid": list(self.grid),
            "levels": self.levels,
            "bins": self.bins,
            "edges": None if self.edges is None else {k: list(v) for k, v in self.edges.items()},
            "population": self.population,
            "generations": self.generations,
            "mutation_rate": self.mutation_rate,
            "per_cell": self.per_cell,
            "reference": self.reference,
            "seed": self.seed,
        }


# --------------------------------------------------------------------------------------------------
# Vectorised building blocks
# --------------------------------------------------------------------------------------------------


def bin_index(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The bin of each value: ``#{k : v >= e_k}`` for increasing edges ``e``, so 0..len(edges).

    A value exactly on an edge goes to the bin above it.

    Raises:
        ValueError: if a value is NaN (a metric of an invalid body).
    """
    values = np.asarray(values, dtype=float)
    if np.isnan(values).any():
        raise ValueError("cannot bin NaN metric values (an empty body or one without actuators)")
    return np.searchsorted(np.asarray(edges, dtype=float), values, side="right")


def cells_of(features: np.ndarray, edges: Mapping[str, np.ndarray]) -> np.ndarray:
    """The ``(B, 4)`` cell indices of a ``(B, 4)`` matrix of normalised metrics (METRIC_NAMES order)."""
    return np.stack([bin_index(features[:, i], edges[name]) for i, name in enumerate(METRIC_NAMES)], axis=1)


def compute_edges(config: MapElitesConfig, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """The bin edges of each metric for ``config``: fixed, or from a seeded reference sample.

    Raises:
        MorphcompError: if the reference sample cannot give strictly increasing edges (too few
            distinct values for this many levels).
    """
    if config.bins == "fixed":
        assert config.edges is not None  # checked by MapElitesConfig
        return {name: np.array(config.edges[name], dtype=float) for name in METRIC_NAMES}
    if rng is None:
        rng = _streams(config.seed)[0]
    features = normalized_matrix(sample_bodies(rng, config.reference, config.grid))
    fractions = np.arange(1, config.levels) / config.levels
    edges = {}
    for i, name in enumerate(METRIC_NAMES):
        column = features[:, i]
        if config.bins == "quantile":
            cut = np.quantile(column, fractions)
            # Each quantile bin must hold part of the sample; it does not when one value covers more
            # than a level's share of it (the edges then coincide, or one sits at the minimum).
            counts = np.bincount(bin_index(column, cut), minlength=config.levels)
            degenerate = bool(np.any(np.diff(cut) <= 0) or not counts.all())
        else:
            low, high = column.min(), column.max()
            cut = low + (high - low) * fractions
            degenerate = high <= low
        if config.levels > 1 and degenerate:
            raise MorphcompError(
                f"{config.bins} edges of {name} give empty or coinciding bins ({cut.tolist()}): "
                f"{len(np.unique(column))} distinct values in {config.reference} reference bodies of "
                f"{config.grid[0]}x{config.grid[1]}; use fewer levels, another --bins or fixed --edges"
            )
        edges[name] = cut.astype(float)
    return edges


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    # Separate streams for the reference sample and the search, so changing `reference` changes the
    # edges but not the random choices of the search itself.
    reference, search = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(reference), np.random.default_rng(search)


# --------------------------------------------------------------------------------------------------
# The archive
# --------------------------------------------------------------------------------------------------

Cell = tuple[int, int, int, int]


@dataclass(frozen=True)
class Elite:
    """One body in the archive.

    Attributes:
        cell: bin of heterogeneity, connectivity, symmetry and actuator distribution.
        slot: order of arrival in its cell (0 for the first; ``per_cell > 1`` gives more).
        body: the validated body.
        metrics: its morphology metrics.
    """

    cell: Cell
    slot: int
    body: Body
    metrics: MorphologyMetrics

    @property
    def name(self) -> str:
        """File stem of the body: the cell as ``"h-c-s-a"``, with ``_slot`` when a cell has several."""
        return "-".join(str(i) for i in self.cell) + (f"_{self.slot}" if self.slot else "")


@dataclass(frozen=True, eq=False)
class Archive:
    """The result of :func:`run_map_elites`.

    Attributes:
        config: the settings of the run.
        edges: bin edges of each normalised metric, keyed by metric name.
        elites: the bodies, sorted by cell then slot.
        n_evaluated: bodies whose cell was computed: the initial population plus the offspring.
        n_failed: offspring dropped because no valid, changed mutation was found in MUTATION_TRIES.
    """

    config: MapElitesConfig
    edges: dict[str, np.ndarray]
    elites: list[Elite]
    n_evaluated: int
    n_failed: int = 0
    _cells: frozenset[Cell] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_cells", frozenset(e.cell for e in self.elites))

    @property
    def n_filled(self) -> int:
        """Number of cells holding at least one body."""
        return len(self._cells)

    @property
    def coverage(self) -> float:
        """Filled cells as a fraction of all ``levels ** 4`` cells."""
        return self.n_filled / self.config.n_cells

    @property
    def n_offspring(self) -> int:
        """Offspring evaluated (n_evaluated less the initial population)."""
        return self.n_evaluated - self.config.population

    def cell_of(self, metrics: MorphologyMetrics) -> Cell:
        """The cell that ``metrics`` fall in under this archive's edges."""
        features = np.array([[metrics.normalized[name] for name in METRIC_NAMES]])
        return tuple(int(i) for i in cells_of(features, self.edges)[0])  # type: ignore[return-value]

    def to_json(self) -> dict[str, Any]:
        """The ``archive.json`` object: settings, edges, counts, and every elite with its metrics."""
        return {
            "levels": self.config.levels,
            "bins": self.config.bins,
            "edges": {name: self.edges[name].tolist() for name in METRIC_NAMES},
            "seed": self.config.seed,
            "config": self.config.to_dict(),
            "morphcomp": __version__,
            "cells_filled": self.n_filled,
            "cells_total": self.config.n_cells,
            "n_evaluated": self.n_evaluated,
            "n_failed": self.n_failed,
            "elites": [
                {
                    "cell": list(elite.cell),
                    "slot": elite.slot,
                    "key": elite.body.key,
                    "file": f"bodies/{elite.name}.json",
                    "grid": elite.body.grid.tolist(),
                    "metrics": elite.metrics.to_json(),
                }
                for elite in self.elites
            ],
        }

    def save(
        self,
        directory: str | os.PathLike[str],
        *,
        extras: Callable[[Archive, Path], object] | None = None,
    ) -> Path:
        """Writes the archive's data: ``archive.json`` and ``bodies/<cell>.json``.

        The folder is built beside ``directory`` and renamed into place, so a reader sees either the
        previous archive or the complete new one. An existing folder is replaced only if it is empty
        or holds an archive written by this method (with or without its :data:`ARCHIVE_FIGURES`).

        Args:
            directory: the archive folder.
            extras: called as ``extras(archive, folder)`` on the staged folder before it is renamed
                into place, to add files that must appear together with the data, e.g.
                ``morphcomp.plots.archive.draw_archive_figures``.

        Raises:
            MorphcompError: if ``directory`` exists and holds anything else.
        """
        target = Path(directory)
        if target.exists():
            if not target.is_dir():
                raise MorphcompError(f"{target} exists and is not a folder; choose another output folder")
            contents = {p.name for p in target.iterdir()}
            if contents and not (
                _ARCHIVE_FILE in contents and contents <= {_ARCHIVE_FILE, "bodies", *ARCHIVE_FIGURES}
            ):
                raise MorphcompError(
                    f"{target} is not empty and holds no archive ({', '.join(sorted(contents)[:3])}…); "
                    "choose a new or empty output folder"
                )
        with staged_folder(target, "bodies") as staging:
            for elite in self.elites:
                elite.body.save(staging / "bodies" / f"{elite.name}.json")
            atomic_write_text(staging / _ARCHIVE_FILE, json.dumps(self.to_json(), indent=1) + "\n")
            if extras is not None:
                extras(self, staging)
        return target

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> Archive:
        """Reads an archive folder written by :meth:`save` (its ``archive.json``).

        Metrics are recomputed from each grid and each elite's cell is checked against the stored edges.

        Raises:
            MorphcompError: if the file is missing, unreadable, or inconsistent.
        """
        path = Path(directory) / _ARCHIVE_FILE
        try:
            data = json.loads(path.read_text())
            config = MapElitesConfig.from_dict(data["config"])
            edges = {name: np.array(data["edges"][name], dtype=float) for name in METRIC_NAMES}
            records = data["elites"]
            n_evaluated, n_failed = int(data["n_evaluated"]), int(data.get("n_failed", 0))
        except MorphcompError as err:
            raise MorphcompError(f"{path}: {err}") from None
        except OSError as err:
            raise MorphcompError(f"{path}: cannot read the archive ({err.strerror or err})") from None
        except (ValueError, KeyError, TypeError) as err:
            raise MorphcompError(f"{path}: not an archive written by morphcomp bodies ({err!r})") from None
        archive = cls(config=config, edges=edges, elites=[], n_evaluated=n_evaluated, n_failed=n_failed)
        elites = []
        for record in records:
            try:
                body = Body.from_grid(record["grid"])
                cell = tuple(int(i) for i in record["cell"])
                slot = int(record.get("slot", 0))
            except (MorphcompError, KeyError, TypeError, ValueError) as err:
                raise MorphcompError(f"{path}: bad elite entry ({err})") from None
            metrics = compute_metrics(body)
            if archive.cell_of(metrics) != cell:
                raise MorphcompError(
                    f"{path}: elite {body.text} is stored in cell {list(cell)} but its metrics give "
                    f"{list(archive.cell_of(metrics))}; the file was edited or is corrupt"
                )
            elites.append(Elite(cell=cell, slot=slot, body=body, metrics=metrics))  # type: ignore[arg-type]
        return cls(config=config, edges=edges, elites=elites, n_evaluated=n_evaluated, n_failed=n_failed)


class _EliteTable:
    """The elites of a run in progress: cells -> up to ``per_cell`` distinct grids, first come first kept.

    The kept grids also sit in one array, in order of arrival, so parents are drawn with one index.
    """

    def __init__(self, per_cell: int, capacity: int, shape: tuple[int, int]) -> None:
        self.per_cell = per_cell
        self.grids = np.zeros((capacity, *shape), dtype=np.int8)
        self.cells: list[Cell] = []
        self.slots: list[int] = []
        self.members: dict[Cell, set[bytes]] = {}

    def __len__(self) -> int:
        return len(self.cells)

    def offer(self, grids: np.ndarray, cells: np.ndarray) -> None:
        for grid, cell_row in zip(grids, cells.tolist(), strict=True):
            cell = tuple(cell_row)
            members = self.members.setdefault(cell, set())  # type: ignore[arg-type]
            if len(members) >= self.per_cell:
                continue
            key = grid.tobytes()
            if key in members:
                continue
            self.grids[len(self.cells)] = grid
            self.cells.append(cell)  # type: ignore[arg-type]
            self.slots.append(len(members))
            members.add(key)

    @property
    def n_filled(self) -> int:
        return sum(1 for members in self.members.values() if members)


def run_map_elites(config: MapElitesConfig, *, progress: bool = True) -> Archive:
    """Runs MAP-Elites with first-come semantics and returns the archive.

    1. Edges: fixed, or quantiles / equal-width bins of ``config.reference`` random valid bodies.
    2. ``config.population`` random valid bodies are offered to the archive, in order.
    3. Each of ``config.generations`` generations mutates ``config.population`` parents drawn
       uniformly from the bodies in the archive and offers the children in order.

    Args:
        config: the settings.
        progress: show a tqdm progress bar (on stderr) with the coverage.

    Returns:
        The archive; the same config gives the same archive.
    """
    reference_rng, rng = _streams(config.seed)
    edges = compute_edges(config, reference_rng)
    capacity = min(config.n_cells * config.per_cell, config.population * (config.generations + 1))
    table = _EliteTable(config.per_cell, capacity, config.grid)

    def offer(grids: np.ndarray) -> None:
        table.offer(grids, cells_of(normalized_matrix(grids), edges))

    initial = sample_bodies(rng, config.population, config.grid)
    offer(initial)
    n_evaluated, n_failed = len(initial), 0

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.generations, desc="map-elites", unit="gen", leave=True)
    try:
        for _ in range(config.generations):
            parents = table.grids[rng.integers(len(table), size=config.population)]
            children, ok = mutate(rng, parents, config.mutation_rate)
            offer(children[ok])
            n_evaluated += int(ok.sum())
            n_failed += int((~ok).sum())
            if bar is not None:
                bar.update()
                bar.set_postfix_str(f"coverage {table.n_filled}/{config.n_cells}", refresh=False)
    finally:
        if bar is not None:
            bar.close()

    elites = []
    for index in sorted(range(len(table)), key=lambda i: (table.cells[i], table.slots[i])):
        body = Body.from_grid(table.grids[index])
        metrics = compute_metrics(body)
        elites.append(Elite(cell=table.cells[index], slot=table.slots[index], body=body, metrics=metrics))
    archive = Archive(config=config, edges=edges, elites=elites, n_evaluated=n_evaluated, n_failed=n_failed)
    for elite in elites:
        # The batched metrics that placed the body and the per-body ones stored with it must agree,
        # or a value on an edge could land in another cell on reload.
        if archive.cell_of(elite.metrics) != elite.cell:
            raise AssertionError(f"cell mismatch for {elite.body.text}: {elite.cell}")
    return archive
