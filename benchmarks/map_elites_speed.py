"""How fast MAP-Elites builds the default 5×5 archive, against per-body baselines measured in the same run.

Usage::

    .venv/bin/python benchmarks/map_elites_speed.py [--repeats 3]

Prints, for each piece, the time of the vectorised code, the time of a per-body baseline, and the
ratio; then the full default run (100 × 1000 offspring) with its coverage, against the same run done
body by body (extrapolated from a slice). The baselines:

* validity: EvoGym's ``is_connected`` + ``has_actuator`` per grid, and ``scipy.ndimage.label`` per grid
  (as :mod:`morphcomp.bodies.body` validates one body), and a batched numpy flood fill (the other batched
  method considered);
* sampling: EvoGym's ``sample_robot`` per body (Python's ``random``);
* a generation: per child, EvoGym-style mutation with retries, ``Body`` validation and
  ``compute_metrics``.
"""

from __future__ import annotations

import argparse
import random
import time
from collections.abc import Callable

import numpy as np
from evogym.utils import has_actuator, sample_robot
from evogym.utils import is_connected as evogym_is_connected
from scipy import ndimage

from morphcomp.bodies.body import Body, InvalidBodyError
from morphcomp.bodies.map_elites import MapElitesConfig, _streams, cells_of, compute_edges, run_map_elites
from morphcomp.bodies.metrics import METRIC_NAMES, compute_metrics, normalized_matrix
from morphcomp.bodies.variation import SAMPLE_PD, is_valid, mutate, sample_bodies


def best_of(repeats: int, function: Callable[[], object]) -> float:
    """The fastest of ``repeats`` wall-clock timings of ``function()``, in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def flood_fill_connected(grids: np.ndarray) -> np.ndarray:
    """Batched 4-connectivity by repeated dilation from each grid's first voxel (the alternative)."""
    filled = grids != 0
    batch = len(grids)
    flat = filled.reshape(batch, -1)
    start = flat.argmax(axis=1)
    reached = np.zeros_like(flat)
    reached[np.arange(batch), start] = flat[np.arange(batch), start]
    reached = reached.reshape(filled.shape)
    while True:
        grown = reached.copy()
        grown[:, 1:] |= reached[:, :-1]
        grown[:, :-1] |= reached[:, 1:]
        grown[:, :, 1:] |= reached[:, :, :-1]
        grown[:, :, :-1] |= reached[:, :, 1:]
        grown &= filled
        if np.array_equal(grown, reached):
            break
        reached = grown
    return (
        filled.any(axis=(1, 2))
        & (reached == filled).all(axis=(1, 2))
        & np.isin(grids, (3, 4)).any(axis=(1, 2))
    )


def per_grid_label(grids: np.ndarray) -> np.ndarray:
    out = np.zeros(len(grids), dtype=bool)
    for i, grid in enumerate(grids):
        filled = grid != 0
        out[i] = filled.any() and ndimage.label(filled)[1] == 1 and np.isin(grid, (3, 4)).any()
    return out


def per_grid_evogym(grids: np.ndarray) -> np.ndarray:
    return np.array([evogym_is_connected(g) and has_actuator(g) for g in grids.astype(float)])


def scalar_generation(rng: np.random.Generator, parents: np.ndarray, edges: dict[str, np.ndarray]) -> int:
    """One generation body by body: EvoGym-style mutation with retries, Body validation, metrics, cell."""
    placed = 0
    for parent in parents:
        for _ in range(50):
            child = np.where(
                rng.random(parent.shape) < 0.1, rng.choice(5, size=parent.shape, p=SAMPLE_PD), parent
            )
            if np.array_equal(child, parent):
                continue
            try:
                body = Body.from_grid(child)
            except InvalidBodyError:
                continue
            metrics = compute_metrics(body)
            tuple(int(np.searchsorted(edges[n], metrics.normalized[n], side="right")) for n in METRIC_NAMES)
            placed += 1
            break
    return placed


def vector_generation(rng: np.random.Generator, parents: np.ndarray, edges: dict[str, np.ndarray]) -> int:
    children, ok = mutate(rng, parents, 0.1)
    cells_of(normalized_matrix(children[ok]), edges)
    return int(ok.sum())


def report(name: str, ours: float, baseline: float, baseline_name: str) -> None:
    print(
        f"{name:<44} {ours * 1e3:>10.3f} ms   {baseline_name:<28} {baseline * 1e3:>10.3f} ms   x{baseline / ours:>7.1f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timings per measurement; the best is kept")
    args = parser.parse_args()
    repeats = args.repeats
    rng = np.random.default_rng(0)

    print("validity of 10,000 random 5x5 grids (EvoGym's voxel distribution)")
    grids = rng.choice(5, size=(10_000, 5, 5), p=SAMPLE_PD).astype(np.int8)
    expected = per_grid_evogym(grids)
    assert np.array_equal(is_valid(grids), expected) and np.array_equal(flood_fill_connected(grids), expected)
    ours = best_of(repeats, lambda: is_valid(grids))
    report(
        "  batched ndimage.label (morphcomp)",
        ours,
        best_of(repeats, lambda: per_grid_evogym(grids)),
        "EvoGym per grid",
    )
    report("", ours, best_of(repeats, lambda: per_grid_label(grids)), "ndimage.label per grid")
    report("", ours, best_of(repeats, lambda: flood_fill_connected(grids)), "batched numpy flood fill")

    print("sampling valid 5x5 bodies")
    ours = best_of(repeats, lambda: sample_bodies(np.random.default_rng(1), 10_000, (5, 5))) / 10_000
    random.seed(1)
    sample_robot_time = best_of(1, lambda: [sample_robot((5, 5)) for _ in range(1000)]) / 1000
    report("  sample_bodies, per body (of 10,000)", ours, sample_robot_time, "EvoGym sample_robot per body")

    print("one generation: 100 children mutated, validated, scored and binned")
    config = MapElitesConfig()
    edges = compute_edges(config)
    parents = sample_bodies(_streams(0)[1], 100, (5, 5))
    ours = best_of(repeats, lambda: vector_generation(np.random.default_rng(2), parents, edges))
    theirs = best_of(repeats, lambda: scalar_generation(np.random.default_rng(2), parents, edges))
    report("  mutate + normalized_matrix + cells_of", ours, theirs, "body by body")

    print("full default run: 5x5, 3 levels, population 100, 1000 generations, reference 10,000")
    archives = []
    ours = best_of(repeats, lambda: archives.append(run_map_elites(config, progress=False)))
    archive = archives[-1]
    print(
        f"  run_map_elites: {ours:.2f} s, coverage {archive.n_filled}/{config.n_cells}, "
        f"{archive.n_evaluated:,} bodies evaluated, {archive.n_failed} failed mutations"
    )
    # Body-by-body: 1000 generations like the one above, plus the reference sample done per body.
    scalar_run = 1000 * theirs + 10_100 * sample_robot_time
    print(
        f"  body by body (1000 generations as above + 10,100 sample_robot): {scalar_run:.1f} s (estimate), "
        f"x{scalar_run / ours:.1f}"
    )
    print(f"  under a minute on one core: {'yes' if ours < 60 else 'NO'}")


if __name__ == "__main__":
    main()
