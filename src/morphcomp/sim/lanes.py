"""One body's task on the batched simulator, its reset and step jitted and vmapped over episode
lanes (:func:`episode_lanes`): what plays many evaluation episodes of one policy at once, each lane
its own seed or perturbation."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from morphcomp.bodies.body import Body

_COMPILED: dict[tuple, tuple[Any, Callable, Callable]] = {}
"""Per task and simulator shapes: the task whose pure functions were jitted, and the jitted ones."""


def episode_lanes(task: str, body_text: str, padding: Any) -> tuple[Any, Callable, Callable]:
    """A one-body task and its jitted reset and step, vmapped over episode lanes.

    The jitted functions are shared by every body of the same task and shapes in this process (a
    study worker's batch of runs, both outcome groups of a run, the calls of a test), so XLA
    compiles each batch shape once rather than per call. That is exact because the task's pure
    functions read a body only from the parameters passed to them; what they do read of the
    task (its spec, terrain, padding and physics) is compared before they are shared.
    """
    import jax

    from morphcomp.sim.env import BatchedTask

    sim = BatchedTask.build(task, [Body.from_text(body_text).grid], padding=padding)
    key = (task, sim.padding, sim.backend, sim.max_contacts)
    compiled = _COMPILED.get(key)
    if compiled is None or not _same_world(compiled[0], sim):
        compiled = (sim, jax.jit(jax.vmap(sim.reset)), jax.jit(jax.vmap(sim.step)))
        _COMPILED[key] = compiled
    return sim, compiled[1], compiled[2]


def _same_world(a: Any, b: Any) -> bool:
    """Whether two one-body tasks' pure functions compute the same (their non-body fields agree)."""
    import jax

    leaves = [jax.tree.leaves(x) for x in (a.terrain, a.host_terrain, b.terrain, b.host_terrain)]
    first, second = leaves[0] + leaves[1], leaves[2] + leaves[3]
    return (
        a.spec == b.spec
        and len(first) == len(second)
        and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(first, second, strict=True))
    )
