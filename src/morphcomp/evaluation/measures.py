"""The pure pieces of the outcomes, each tested against values computed by hand:
:func:`actuation_effort`, :func:`cost_of_transport` (with :func:`cost_of_transport_reason`),
:func:`control_energy`, :func:`robot_mass`, :func:`robustness_ratio`, and :func:`actuator_work`,
which re-simulates a recorded fast-simulator trajectory step by step on the JAX physics to
integrate the actuators' power over every substep; and what every outcome shares: an episode to
play (:class:`EpisodeLane`, :class:`EpisodeRecord`) and a run's policy (:func:`load_run_policy`)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from morphcomp import limits
from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.replay import (
    POLICY_KINDS,
    load_policy,
    trained_on,
)
from morphcomp.sim import constants as c
from morphcomp.training.backends import TrainingBackend, get_backend
from morphcomp.training.run_folder import load_run

UNSTABLE_PENALTY = -3.0
"""EvoGym's reward for the step on which the simulation becomes unstable (it then ends the episode)."""


NO_WORK_IN_EVOGYM = (
    "EvoGym exposes no spring forces; evaluate in the fast simulator (--backend fast) to measure work"
)


ENERGY_COLUMNS = (
    "effort",
    "work",
    "work_measured_by",
    "mass",
    "distance",
    "cost_of_transport",
    "cost_of_transport_defined",
    "cost_of_transport_reason",
    "control_energy",
    "energy_return",
    "energy_steps",
    "energy_episodes",
    "energy_simulator",
    "energy_policy",
)
"""The keys of :meth:`EnergyOutcomes.to_dict`, in order."""


def actuation_effort(actions: Any) -> float:
    """Σ over steps and actuators of ``|a − 1|``, the actions as the simulator applies them.

    An action is a target length ratio (1 is the rest length), so this is how far, summed over the
    episode, the controller drove its actuators away from rest. Actions are clipped to EvoGym's
    [0.6, 1.6] first, as both simulators clip them.

    Args:
        actions: ``(steps, actuators)`` actions in EvoGym's action space.
    """
    applied = np.clip(np.asarray(actions, dtype=np.float64), c.ACTION_LOW, c.ACTION_HIGH)
    return float(np.abs(applied - 1.0).sum())


def robot_mass(body: Body) -> float:
    """The robot's mass: its number of point masses times EvoGym's point mass (1.0).

    Points are voxel corners, placed as EvoGym places them (:mod:`morphcomp.sim.model`).
    """
    from morphcomp.sim.model import build_object, full_connectivity

    grid = body.grid
    return build_object("robot", grid, full_connectivity(grid), (0, 0)).n_points * c.POINT_MASS


def cost_of_transport_reason(work: float, mass: float, distance: float) -> str:
    """Why the cost of transport of these values is undefined, or ``""`` where it is defined."""
    if not math.isfinite(work):
        return "no work measured"
    if not (math.isfinite(mass) and mass > 0):
        return f"mass {mass!r} is not positive"
    if not math.isfinite(distance):
        return "no distance measured"
    if distance <= 0:
        return f"the robot did not move forward (distance {distance:.6g} m)"
    return ""


def cost_of_transport(work: float, mass: float, distance: float, *, gravity: float = c.GRAVITY) -> float:
    """``work / (mass × gravity × distance)``, dimensionless; NaN where it is undefined.

    Undefined (see :func:`cost_of_transport_reason`) when the robot did not move forward (the
    ratio would be infinite or negative) or a value is missing: NaN then, never a made-up number.

    Args:
        work: mechanical work of the actuators (J, EvoGym's units).
        mass: the robot's mass (EvoGym's unit point masses).
        distance: centre-of-mass x displacement (m).
        gravity: EvoGym's gravitational acceleration, 110 (m/s²).
    """
    if cost_of_transport_reason(work, mass, distance):
        return math.nan
    return work / (mass * gravity * distance)


def control_energy(flops_per_step: int, steps: float) -> float:
    """The controller's cost of an episode: FLOPs of one actor forward pass × steps (one per step)."""
    return float(flops_per_step) * float(steps)


def robustness_ratio(mean: float, baseline: float) -> float:
    """``mean / baseline``, the fraction of the unperturbed return kept; NaN unless ``baseline > 0``.

    A fraction kept only reads as one against a positive return (as ``evaluate``'s transfer ratio).
    """
    return mean / baseline if baseline > 0 else math.nan


def actuator_work(task: Any, states: Any, actions: Any) -> tuple[np.ndarray, bool]:
    """The actuators' mechanical work in each recorded env step, on the fast simulator's physics.

    Every step is simulated again from its recorded start state with its action, substep by
    substep, on :mod:`morphcomp.sim.batched` (the JAX physics; the recorded trajectory may come
    from the Numba kernel, whose states it reproduces to rounding). In each substep, for every
    spring an actuator drives, the power is ``|F · v|``: the spring's tension
    ``k (ℓ − r)`` (``r`` the substep's rest length) times the rate ``dℓ/dt`` at which its ends
    separate, which is the power the spring puts into its two end points. Work is the sum of those
    powers times the substep ``dt``; substeps after an instability, which EvoGym does not run,
    add nothing. The steps run vmapped, :data:`_WORK_CHUNK` at a time (one compilation per body).

    Args:
        task: a one-body :class:`morphcomp.sim.env.BatchedTask`.
        states: a :class:`morphcomp.sim.batched.State` of ``(steps, points, 2)`` arrays, each the
            state at the start of a step.
        actions: ``(steps, padded actuators)`` actions, before clipping.

    Returns:
        ``(work per step, overflow)``; ``overflow`` says a contact buffer of the JAX physics was too
        small on some step, so that step's work is not exact.
    """
    import jax

    kernel = _work_kernel(task.terrain.first_column, task.terrain.window, task.max_contacts)
    params, terrain = task.body(0).body, tuple(task.terrain)[:-2]
    actions = np.asarray(actions, dtype=np.float64)
    steps = actions.shape[0]
    # Every chunk has the same shape, so the kernel compiles once; the last one is padded with
    # copies of the first step, whose results are dropped.
    chunks = -(-steps // _WORK_CHUNK)
    index = np.arange(chunks * _WORK_CHUNK)
    index[steps:] = 0
    works, overflow = [], False
    for k in range(chunks):
        take = index[k * _WORK_CHUNK : (k + 1) * _WORK_CHUNK]
        chunk_states = jax.tree.map(lambda x, take=take: np.asarray(x)[take], states)
        work, over = kernel(params, terrain, chunk_states, actions[take])
        valid = min(_WORK_CHUNK, steps - k * _WORK_CHUNK)
        works.append(np.asarray(work, dtype=np.float64)[:valid])
        overflow = overflow or bool(np.asarray(over)[:valid].any())
    return np.concatenate(works), overflow


_WORK_CHUNK = 50
"""Env steps per call of the work kernel."""


@functools.cache
def _work_kernel(first_column: int, window: int, max_contacts: int) -> Callable[..., Any]:
    """The jitted work of a batch of steps, ``(params, terrain arrays, states, actions)``."""
    import jax
    import jax.numpy as jnp

    from morphcomp.sim import batched as bt

    def step_work(params: bt.BodyParams, arrays: tuple, state: bt.State, action: jax.Array) -> tuple:
        terrain = bt.TerrainParams(*arrays, first_column=first_column, window=window)
        driven = params.drive_count > 0
        goal = bt.goal_lengths(params, jnp.clip(action, c.ACTION_LOW, c.ACTION_HIGH))

        def substep(_: int, carry: tuple) -> tuple:
            current, unstable, work, overflow = carry
            q = current.pos[params.edge_a] - current.pos[params.edge_b]
            length = jnp.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
            rest = length + (goal - length) * c.ACTUATOR_CONVERGENCE  # as bt.substep sets it
            dv = current.vel[params.edge_a] - current.vel[params.edge_b]
            rate = (q[:, 0] * dv[:, 0] + q[:, 1] * dv[:, 1]) / jnp.where(driven, length, 1.0)
            power = jnp.where(driven, jnp.abs(params.edge_k * (length - rest) * rate), 0.0).sum()
            new, now_unstable, now_overflow = bt.substep(params, terrain, current, goal, max_contacts)
            new = jax.tree.map(lambda old, x: jnp.where(unstable, old, x), current, new)
            work = work + jnp.where(unstable, 0.0, power * c.DT)
            return new, unstable | now_unstable, work, overflow | (now_overflow & ~unstable)

        false = jnp.zeros((), bool)
        zero = jnp.zeros((), params.edge_k.dtype)
        _, _, work, overflow = jax.lax.fori_loop(0, c.SUBSTEPS, substep, (state, false, zero, false))
        return work, overflow

    return jax.jit(jax.vmap(step_work, in_axes=(None, None, 0, 0)))


def episode_count(episodes: Any) -> int:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise MorphcompError(f"episodes must be a whole number of at least 1, got {str(episodes)[:40]}")
    limits.EPISODES.check(episodes, "episodes")
    return episodes


def load_run_policy(
    run_dir: Path, which: str, simulator: str | None
) -> tuple[dict[str, Any], Any, TrainingBackend]:
    """run.json, the ``which`` policy and the backend whose simulator plays (the run's own for None)."""
    if which not in POLICY_KINDS:
        raise MorphcompError(f"unknown policy {which!r}: use one of {', '.join(POLICY_KINDS)}")
    backend = None if simulator is None else get_backend(simulator, what="simulator")
    run = load_run(run_dir)
    model = load_policy(run_dir, run, which)
    return run, model, backend or trained_on(run_dir, run)


@dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode as :func:`energy_outcomes` measures it.

    Args:
        total_return: every step's reward summed.
        length: steps.
        actions: ``(length, act_dim)`` actions as applied (clipped to [0.6, 1.6]).
        distance: centre-of-mass x displacement (m).
        work: the actuators' mechanical work (J), NaN where not measured.
    """

    total_return: float
    length: int
    actions: np.ndarray
    distance: float
    work: float


PERTURBATION_CODES = {"action": 0, "obs": 1, "push": 2, "stiffness": 3}


@dataclass(frozen=True, kw_only=True)
class EpisodeLane:
    """One episode to play: its reset seed and its perturbation (none for a baseline episode)."""

    reset_seed: int
    baseline: bool = False
    kind: str | None = None  # a key of PERTURBATION_CODES; None is no perturbation
    sigma: float = 0.0  # action or observation noise (kinds action and obs)
    push_step: int = -1
    push_velocity: float = 0.0
    stiffness: float = 1.0
    rng: np.random.Generator | None = None  # draws the noise of kinds action and obs
