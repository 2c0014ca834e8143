"""The search of a co-design: which children to train next, and what their fitness tells the archive.

A child is a body and a controller size (an index into the spec's ladder of architectures). Every
algorithm asks for the children of generation ``g`` with a random generator drawn from the seed
and ``g`` alone, and changes its state only in :meth:`Search.tell`, so replaying the told fitness
of generations 0..g-1 rebuilds the state that asks generation ``g``: a killed co-design resumes
with the same children.

- :class:`MapElitesSearch`: parents uniform over the archive's filled cells; a child enters the
  archive only where it is fitter than the cell's elite (pyribs' ``GridArchive``).
- :class:`GeneticSearch`: EvoGym's GA (examples/run_ga.py): the fittest ``max(2, ceil(P·s))`` of a
  population of P survive, with the survival rate s falling linearly from 60 % to 0 % over the
  budget, and mutants of uniformly chosen survivors fill the population again.
- :class:`RandomSearch`: new random valid bodies and sizes every generation.

Every algorithm tells every trained child to one scoring archive (:class:`ScoringArchive`) over the
same descriptors, so QD-score, coverage and best fitness compare across them at equal env steps.
A child never inherits weights: its controller is trained from scratch, since a body of another
shape has other observation and action sizes (docs/codesign.md).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from morphcomp.bodies.map_elites import MapElitesConfig, bin_index, cells_of, compute_edges
from morphcomp.bodies.metrics import normalized_matrix
from morphcomp.bodies.variation import mutate, sample_bodies
from morphcomp.codesign.spec import SearchSettings
from morphcomp.errors import MorphcompError

GA_SURVIVAL_START = 0.6
"""EvoGym's GA keeps this share of its population at the start; it falls linearly to 0 at the end."""


@dataclass(frozen=True)
class Child:
    """A body (``(H, W)`` int8 material codes) and a controller size (an index into the ladder)."""

    grid: np.ndarray
    size: int


def generation_rng(seed: int, generation: int) -> np.random.Generator:
    """The generator of one generation's choices: from the seed and the generation alone."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1, generation)))


class Descriptors:
    """The cell of a child: its body's bins and its controller size.

    ``tradeoff``: the composite morphological complexity (the mean of the four normalised metrics)
    in ``composite_bins`` quantile bins of a reference sample of random valid bodies, × the size.
    ``paper``: each of the four metrics at 3 quantile levels (as ``morphcomp bodies``) × the size.
    """

    def __init__(self, settings: SearchSettings, n_sizes: int) -> None:
        reference_rng = np.random.default_rng(np.random.SeedSequence(settings.seed, spawn_key=(0,)))
        self.kind = settings.descriptors
        if self.kind == "tradeoff":
            sample = sample_bodies(reference_rng, settings.reference, settings.grid)
            composite = normalized_matrix(sample).mean(axis=1)
            bins = settings.composite_bins
            edges = np.quantile(composite, np.arange(1, bins) / bins)
            counts = np.bincount(bin_index(composite, edges), minlength=bins)
            if np.any(np.diff(edges) <= 0) or not counts.all():
                raise MorphcompError(
                    f"{bins} quantile bins of composite give empty or coinciding bins on {settings.reference} "
                    f"reference bodies: use fewer codesign.composite_bins or a larger codesign.reference"
                )
            self.composite_edges = edges
            self.body_dims: tuple[int, ...] = (bins,)
        else:
            config = MapElitesConfig(
                grid=settings.grid,
                levels=3,
                bins="quantile",
                reference=settings.reference,
                seed=settings.seed,
            )
            self.metric_edges = compute_edges(config, reference_rng)
            self.body_dims = (3, 3, 3, 3)
        self.dims = (*self.body_dims, n_sizes)

    def body_cells(self, grids: np.ndarray) -> np.ndarray:
        """The ``(B, len(body_dims))`` body bins of a ``(B, H, W)`` stack."""
        features = normalized_matrix(grids)
        if self.kind == "tradeoff":
            return bin_index(features.mean(axis=1), self.composite_edges)[:, None]
        return cells_of(features, self.metric_edges)

    def cells(self, children: list[Child]) -> np.ndarray:
        """The ``(B, len(dims))`` cell of each child."""
        grids = np.stack([c.grid for c in children])
        sizes = np.array([[c.size] for c in children])
        return np.concatenate([self.body_cells(grids), sizes], axis=1)


class ScoringArchive:
    """A grid archive over :class:`Descriptors` (pyribs' ``GridArchive``): a cell keeps the fittest
    child told to it; a child that failed (NaN fitness) is never added. Each elite carries its
    child's id (the order it was asked in), by which the store knows its run."""

    def __init__(self, descriptors: Descriptors, *, grid: tuple[int, int], qd_score_offset: float) -> None:
        from ribs.archives import GridArchive

        self.descriptors = descriptors
        self.grid = grid
        dims = list(descriptors.dims)
        # Measures are the cells' centres, so pyribs' binning (with its epsilon) is exact.
        self._archive = GridArchive(
            solution_dim=grid[0] * grid[1] + 1,
            dims=dims,
            ranges=[(0, d) for d in dims],
            solution_dtype=np.int32,
            extra_fields={"child": ((), np.int64)},
            qd_score_offset=qd_score_offset,
        )

    @property
    def cells(self) -> int:
        return int(self._archive.cells)

    def tell(self, children: list[Child], fitness: np.ndarray, child_ids: np.ndarray) -> None:
        fitness = np.asarray(fitness, dtype=float)
        keep = np.isfinite(fitness)
        if not keep.any():
            return
        kept = [c for c, k in zip(children, keep, strict=True) if k]
        solutions = np.stack([np.append(c.grid.ravel(), c.size) for c in kept]).astype(np.int32)
        self._archive.add(
            solutions, fitness[keep], self.descriptors.cells(kept) + 0.5, child=np.asarray(child_ids)[keep]
        )

    def elites(self) -> list[tuple[tuple[int, ...], int, float, Child]]:
        """``(cell, child id, fitness, child)`` of every filled cell, in cell order."""
        data = self._archive.data(["index", "objective", "child", "solution"], return_type="dict")
        order = np.argsort(data["index"])
        out = []
        for i in order:
            solution = data["solution"][i]
            child = Child(grid=solution[:-1].reshape(self.grid).astype(np.int8), size=int(solution[-1]))
            cell = tuple(int(v) for v in np.unravel_index(int(data["index"][i]), self.descriptors.dims))
            out.append((cell, int(data["child"][i]), float(data["objective"][i]), child))
        return out

    def stats(self) -> tuple[float, float, float]:
        """``(coverage, QD-score, best fitness)``; best is NaN while the archive is empty."""
        stats = self._archive.stats
        best = float(stats.obj_max) if stats.num_elites else math.nan
        return float(stats.coverage), float(stats.qd_score), best


def _mutants(
    rng: np.random.Generator, parents: list[Child], settings: SearchSettings, n_sizes: int
) -> list[Child]:
    """One mutant of each parent: its body mutated (valid and changed, as ``morphcomp bodies``; a
    body whose mutation never succeeds is replaced by a random one), its size moved one level up or
    down with probability ``size_mutation`` (inward at the ends of the ladder)."""
    grids, ok = mutate(rng, np.stack([p.grid for p in parents]), settings.mutation_rate)
    if not ok.all():
        grids[~ok] = sample_bodies(rng, int((~ok).sum()), settings.grid)
    children = []
    for parent, grid in zip(parents, grids, strict=True):
        size = parent.size
        if n_sizes > 1 and rng.random() < settings.size_mutation:
            step = 1 if rng.random() < 0.5 else -1
            size = size + step if 0 <= size + step < n_sizes else size - step
        children.append(Child(grid=grid.astype(np.int8), size=int(size)))
    return children


def _random_children(rng: np.random.Generator, n: int, settings: SearchSettings, n_sizes: int) -> list[Child]:
    grids = sample_bodies(rng, n, settings.grid)
    sizes = rng.integers(0, n_sizes, size=n)
    return [Child(grid=g.astype(np.int8), size=int(s)) for g, s in zip(grids, sizes, strict=True)]


class Search(ABC):
    """The interface of every algorithm: ``ask`` the next generation, ``tell`` its fitness."""

    def __init__(self, settings: SearchSettings, n_sizes: int) -> None:
        self.settings = settings
        self.n_sizes = n_sizes
        self.evaluated = 0

    @property
    def remaining(self) -> int:
        return self.settings.evaluations - self.evaluated

    @abstractmethod
    def ask(self, generation: int, archive: ScoringArchive) -> list[Child]:
        """The children of ``generation`` (at most the budget left)."""

    def tell(self, children: list[Child], fitness: np.ndarray) -> None:
        self.evaluated += len(children)


class MapElitesSearch(Search):
    def ask(self, generation: int, archive: ScoringArchive) -> list[Child]:
        rng = generation_rng(self.settings.seed, generation)
        n = min(self.settings.batch_size, self.remaining)
        elites = archive.elites()
        if generation == 0 or not elites:
            return _random_children(rng, n, self.settings, self.n_sizes)
        parents = [elites[i][3] for i in rng.integers(0, len(elites), size=n)]
        return _mutants(rng, parents, self.settings, self.n_sizes)


class RandomSearch(Search):
    def ask(self, generation: int, archive: ScoringArchive) -> list[Child]:
        rng = generation_rng(self.settings.seed, generation)
        return _random_children(
            rng, min(self.settings.batch_size, self.remaining), self.settings, self.n_sizes
        )


def survivor_count(settings: SearchSettings, evaluated: int) -> int:
    """EvoGym's GA survivors after ``evaluated`` evaluations: ``max(2, ceil(P·s))`` with the share
    s falling linearly from :data:`GA_SURVIVAL_START` to 0 over the budget."""
    share = (1 - evaluated / settings.evaluations) * GA_SURVIVAL_START
    return max(2, math.ceil(settings.batch_size * share))


class GeneticSearch(Search):
    def __init__(self, settings: SearchSettings, n_sizes: int) -> None:
        if settings.batch_size < 3:
            raise MorphcompError(
                f"the ga search keeps at least 2 survivors, so its codesign.batch_size must be 3 or more, "
                f"got {settings.batch_size}"
            )
        super().__init__(settings, n_sizes)
        self.population: list[tuple[Child, float]] = []

    def survivors(self) -> list[tuple[Child, float]]:
        """The fittest of the population (failed children, with NaN fitness, rank last; ties keep
        their order), as many as :func:`survivor_count` keeps."""
        ranked = sorted(self.population, key=lambda item: -item[1] if math.isfinite(item[1]) else math.inf)
        return ranked[: survivor_count(self.settings, self.evaluated)]

    def ask(self, generation: int, archive: ScoringArchive) -> list[Child]:
        rng = generation_rng(self.settings.seed, generation)
        if generation == 0:
            return _random_children(
                rng, min(self.settings.batch_size, self.remaining), self.settings, self.n_sizes
            )
        survivors = self.survivors()
        n = min(self.settings.batch_size - len(survivors), self.remaining)
        parents = [survivors[i][0] for i in rng.integers(0, len(survivors), size=n)]
        return _mutants(rng, parents, self.settings, self.n_sizes)

    def tell(self, children: list[Child], fitness: np.ndarray) -> None:
        # The survivors are chosen against the evaluation count before this generation, as in ask.
        survivors = self.survivors()
        super().tell(children, fitness)
        self.population = survivors + [(c, float(f)) for c, f in zip(children, fitness, strict=True)]


SEARCHES: dict[str, type[Search]] = {
    "map-elites": MapElitesSearch,
    "ga": GeneticSearch,
    "random": RandomSearch,
}
