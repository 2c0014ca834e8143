"""Synthetic studies with known answers, shared by the analysis, report, plots, publish and
store tests: bodies of a 5x5 archive, actor FLOPs counted by hand, and a dataset whose fitness
is a known plane in composite and log2 FLOPs (plus noise where asked)."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pandas as pd

from morphcomp.bodies.body import ACTUATORS, Body, InvalidBodyError
from morphcomp.bodies.metrics import METRIC_NAMES, normalized_matrix, raw_metrics
from tests.conftest import _grow_connected

# --------------------------------------------------------------------------------------------------
# A study-like dataset


# EvoGym observation sizes: a constant plus 2 per point mass (docs in shared/notes/evogym.md).
TASK_OBS_CONSTANT = {"Walker-v0": 2, "BidirectionalWalker-v0": 5, "ObstacleTraverser-v1": 14}


PAPER_COEFFICIENTS = {
    "Walker-v0": (-7.169022, 0.605433, 0.581487),
    "BidirectionalWalker-v0": (0.512562, 0.194687, 0.084043),
    "ObstacleTraverser-v1": (-1.829218, 0.127625, 0.141235),
}


CONTROLLERS = ((32, 32), (64, 64), (256, 256))


def point_masses(grid: np.ndarray) -> int:
    """Distinct voxel corners of the filled cells: EvoGym's point masses."""
    corners = {(r + dr, c + dc) for r, c in np.argwhere(grid != 0) for dr in (0, 1) for dc in (0, 1)}
    return len(corners)


def actor_flops(obs_dim: int, hidden: tuple[int, ...], act_dim: int) -> int:
    """2 · Σ I·O over the actor's linear layers (shared/notes/flops.md)."""
    sizes = (obs_dim, *hidden, act_dim)
    return 2 * sum(a * b for a, b in itertools.pairwise(sizes))


def random_body(rng: np.random.Generator, side: int) -> Body | None:
    """A random connected body with an actuator; sizes and material mixes vary widely, so the
    metrics span their ranges (one material only, or a few voxels, now and then)."""
    mask = _grow_connected(rng, side, side, int(rng.integers(1, side * side + 1)))
    materials = rng.choice([1, 2, 3, 4], size=int(rng.integers(1, 5)), replace=False)
    grid = np.where(mask, rng.choice(materials, size=(side, side)), 0)
    if rng.random() < 0.3:  # mirror the left half onto the right: symmetric bodies
        grid[:, side - side // 2 :] = grid[:, : side // 2][:, ::-1]
        grid = np.where(mask | mask[:, ::-1], np.where(grid == 0, rng.choice(materials), grid), 0)
    cells = np.argwhere(grid != 0)
    r, c = cells[rng.integers(len(cells))]
    grid[r, c] = rng.choice(ACTUATORS)
    try:
        return Body.from_grid(grid)
    except InvalidBodyError:  # mirroring can disconnect a body
        return None


def archive_bodies(count: int, seed: int = 0) -> tuple[Body, ...]:
    """The first ``count`` bodies of :func:`archive_of` (at most 81)."""
    return archive_of(seed)[:count]


@functools.cache
def archive_of(seed: int, count: int = 81, side: int = 5, pool: int = 2000) -> tuple[Body, ...]:
    """``count`` bodies chosen like a MAP-Elites archive: one per filled cell of 3 levels per metric
    (pyribs' equal bins over [0, 1]), topped up with further random bodies if fewer cells fill."""
    rng = np.random.default_rng(seed)
    candidates = [b for b in (random_body(rng, side) for _ in range(pool)) if b is not None]
    levels = np.minimum(2, np.floor(normalized_matrix(np.stack([b.grid for b in candidates])) * 3))
    cells: dict[tuple[int, ...], Body] = {}
    extra: dict[str, Body] = {}
    for body, cell in zip(candidates, map(tuple, levels.astype(int)), strict=True):
        if cell not in cells:
            cells[cell] = body
        elif len(extra) < count:
            extra.setdefault(body.key, body)
    chosen = {b.key: b for b in cells.values()}
    for key, body in extra.items():
        if len(chosen) >= count:
            break
        chosen.setdefault(key, body)
    return tuple(chosen.values())[:count]


def synthetic_study(
    *,
    n_bodies: int = 81,
    tasks: tuple[str, ...] = tuple(PAPER_COEFFICIENTS),
    controllers: tuple[tuple[int, ...], ...] = CONTROLLERS,
    seeds: tuple[int, ...] = (0,),
    noise: float = 1.0,
    coefficients: dict[str, tuple[float, float, float]] | None = None,
    eval_every: int = 100_000,
    timesteps: int = 1_000_000,
    rng_seed: int = 0,
    body_seed: int = 0,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A study-like dataset (docs/architecture.md columns) and its learning curves.

    Real random 5x5 bodies with their real metrics and EvoGym observation/action sizes, MAP-Elites
    levels as pyribs' 3 equal bins over [0, 1], actor FLOPs of each controller, and fitness
    ``β0 + β1·composite + β2·log2_flops + noise·N(0, 1)`` with the paper's coefficients by default.
    """
    rng = np.random.default_rng(rng_seed)
    coefficients = coefficients or PAPER_COEFFICIENTS
    bodies = archive_bodies(n_bodies, body_seed)
    grids = np.stack([b.grid for b in bodies])
    raw = raw_metrics(grids)
    norm = normalized_matrix(grids)
    rows, curves = [], []
    steps = np.arange(0, timesteps + 1, eval_every)
    for task in tasks:
        b0, b1, b2 = coefficients[task]
        for i, body in enumerate(bodies):
            obs_dim = TASK_OBS_CONSTANT.get(task, 2) + 2 * point_masses(body.grid)
            act_dim = body.n_actuators
            for hidden in controllers:
                flops = actor_flops(obs_dim, hidden, act_dim)
                for seed in seeds:
                    composite = float(norm[i].mean())
                    fitness = b0 + b1 * composite + b2 * np.log2(flops) + noise * rng.normal()
                    controller = "x".join(map(str, hidden))
                    run_key = f"{body.key}-{task}-ppo-{controller}-s{seed}"
                    start = fitness - abs(fitness) - 1.0
                    curve = start + (fitness - start) * (1 - np.exp(-steps / (0.25 * timesteps)))
                    curve = curve - np.abs(rng.normal(0, 0.05 + 0.1 * noise, len(steps)))
                    best = int(rng.integers(len(steps) // 2, len(steps)))
                    curve[best] = fitness
                    curve = np.minimum(curve, fitness)
                    rows.append(
                        {
                            "run_key": run_key,
                            "task": task,
                            "algo": "ppo",
                            "preset": "paper",
                            "controller": controller,
                            "seed": seed,
                            "timesteps": timesteps,
                            "body_key": body.key,
                            "body": body.text,
                            **{name: float(raw[name][i]) for name in METRIC_NAMES},
                            **{f"{name}_norm": float(norm[i, j]) for j, name in enumerate(METRIC_NAMES)},
                            "composite": composite,
                            **{
                                f"{name}_level": int(min(2, np.floor(norm[i, j] * 3)))
                                for j, name in enumerate(METRIC_NAMES)
                            },
                            "obs_dim": obs_dim,
                            "act_dim": act_dim,
                            "flops": flops,
                            "log2_flops": float(np.log2(flops)),
                            "fitness": fitness,
                            "final_return": float(curve[-1]),
                        }
                    )
                    curves += [
                        {
                            "run_key": run_key,
                            "task": task,
                            "controller": controller,
                            "body_key": body.key,
                            "seed": seed,
                            "timestep": int(t),
                            "mean_return": float(v),
                        }
                        for t, v in zip(steps, curve, strict=True)
                    ]
    return pd.DataFrame(rows), pd.DataFrame(curves)


def cluster_robust_by_hand(design: np.ndarray, y: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """CR1 standard errors, written out: (X'X)⁻¹ (Σ_g X_g' u_g u_g' X_g) (X'X)⁻¹ · G/(G-1) · (N-1)/(N-K)."""
    n, k = design.shape
    bread = np.linalg.inv(design.T @ design)
    beta = bread @ design.T @ y
    residuals = y - design @ beta
    meat = np.zeros((k, k))
    for g in np.unique(groups):
        score = design[groups == g].T @ residuals[groups == g]
        meat += np.outer(score, score)
    count = len(np.unique(groups))
    return np.sqrt(np.diag(bread @ meat @ bread) * count / (count - 1) * (n - 1) / (n - k))
