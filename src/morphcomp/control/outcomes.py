"""Outcomes of a trained run beyond its fitness: what the behaviour costs, and how well it holds up.

Two groups, each computed from a run folder by one function that a study stage can call per run,
and each returned as a frozen dataclass whose ``to_dict`` gives flat, stable columns:

- :func:`energy_outcomes` -> :class:`EnergyOutcomes`: actuation effort, the actuators'
  mechanical work, cost of transport and control energy, measured on the run's deterministic
  evaluation episodes (the ones its fitness is measured on);
- :func:`robustness_outcomes` -> :class:`RobustnessOutcomes`: the mean return under seeded
  perturbations (action noise, observation noise, a push, spring stiffness), divided by the
  unperturbed return and also as the raw mean.

The pure pieces, each tested against values computed by hand: :func:`actuation_effort`,
:func:`cost_of_transport` (with :func:`cost_of_transport_reason`), :func:`control_energy`,
:func:`robot_mass`, :func:`robustness_ratio`, and :func:`actuator_work`, which re-simulates a
recorded fast-simulator trajectory step by step on the JAX physics to integrate the actuators'
power over every substep.
docs/outcomes.md defines every outcome, its units and the simulator that measures it.

EvoGym exposes neither spring forces nor a velocity setter, so an EvoGym evaluation has no work
(and so no cost of transport), no push and no stiffness perturbation; those fields are NaN with a
reason. Evaluating an EvoGym-trained run in the fast simulator (``simulator="fast"``) measures them
there, as a transfer check.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from morphcomp import limits
from morphcomp.body import Body
from morphcomp.control.episodes import NonFiniteObservation, run_episode
from morphcomp.control.evaluation import (
    POLICY_KINDS,
    evaluate_run,
    load_policy,
    one_torch_thread,
    recorded_episodes,
    run_env,
    trained_on,
)
from morphcomp.control.run_folder import check_seed, load_run
from morphcomp.control.spec import flops
from morphcomp.errors import MorphcompError
from morphcomp.sim import constants as c
from morphcomp.tasks import has_random_goals

EVOGYM = "evogym"
FAST = "fast"
SIMULATORS = (EVOGYM, FAST)
"""Where outcomes are measured: real EvoGym, or :mod:`morphcomp.sim` (the fast simulator)."""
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


# --- pure outcome functions ------------------------------------------------------------------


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


# --- transfer --------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class TransferOutcomes:
    """The run's best policy re-evaluated in real EvoGym (its deterministic evaluation episodes).

    Args:
        fitness: the run's fitness in the simulator it was trained in (run.json's ``fitness``).
        evogym_fitness: the mean return of the same episodes in EvoGym (a task with random goals
            plays the goals the run was evaluated on); for an EvoGym-trained run this is its
            fitness again, exactly.
        evogym_own_goals_fitness: the same, but with EvoGym's own goal draws for those seeds: a
            test of goal following, not of the goals the fitness was selected on. Where the task
            has no random goals, or the run trained in EvoGym, these are the same episodes and it
            equals ``evogym_fitness``.
        episodes: episodes played: those of the run's fitness (held-out, or under ``best-eval`` the
            selection's; :func:`~morphcomp.control.evaluation.recorded_episodes`).
    """

    fitness: float
    evogym_fitness: float
    evogym_own_goals_fitness: float
    episodes: int

    def to_dict(self) -> dict[str, float | int]:
        """``evogym_fitness``, ``transfer_ratio`` (EvoGym over trained-in fitness: NaN unless that
        fitness is positive, as :func:`robustness_ratio`), ``evogym_own_goals_fitness``, its ratio
        ``transfer_own_goals_ratio``, and ``transfer_episodes``."""
        return {
            "evogym_fitness": self.evogym_fitness,
            "transfer_ratio": robustness_ratio(self.evogym_fitness, self.fitness),
            "evogym_own_goals_fitness": self.evogym_own_goals_fitness,
            "transfer_own_goals_ratio": robustness_ratio(self.evogym_own_goals_fitness, self.fitness),
            "transfer_episodes": self.episodes,
        }


def transfer_outcomes(run_dir: Path) -> TransferOutcomes:
    """Re-evaluates a run's best policy in real EvoGym, over the run's own evaluation episodes.

    Raises:
        MorphcompError: an unreadable run folder, or an episode that diverged.
    """
    run = load_run(Path(run_dir))
    episodes = _episode_count(recorded_episodes(run, "best")[1])
    returns = evaluate_run(Path(run_dir), which="best", simulator=EVOGYM)
    own_goals = returns
    if has_random_goals(run["task"]) and trained_on(Path(run_dir), run).name != EVOGYM:
        own_goals = evaluate_run(Path(run_dir), which="best", simulator=EVOGYM, replay_goals=False)
    return TransferOutcomes(
        fitness=float(run["fitness"]),
        evogym_fitness=float(np.mean(returns)),
        evogym_own_goals_fitness=float(np.mean(own_goals)),
        episodes=episodes,
    )


# --- energy ----------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class EnergyOutcomes:
    """What the run's deterministic evaluation episodes cost; each value a mean per episode.

    Args:
        simulator: where the episodes ran (``evogym`` or ``fast``).
        policy: ``best`` (the policy the fitness was measured with) or ``final``.
        episodes: episodes played: by default those of the policy's recorded return
            (:func:`~morphcomp.control.evaluation.recorded_episodes`).
        mean_return: their mean return; the run's fitness for ``best`` in the run's own simulator.
        steps: mean episode length.
        effort: :func:`actuation_effort` (dimensionless: target length ratios summed).
        work: :func:`actuator_work` summed over the episode (J); NaN where not measured.
        work_measured_by: the simulator that measured ``work``, or ``""`` (then ``work_reason``).
        work_reason: why ``work`` is NaN, or ``""``.
        mass: :func:`robot_mass`.
        distance: centre-of-mass x displacement from reset to the episode's end (m).
        cost_of_transport: :func:`cost_of_transport` of the mean work and mean distance.
        cost_of_transport_reason: why it is NaN, or ``""``.
        flops: FLOPs of one actor forward pass (run.json's ``flops``).
        control_energy: :func:`control_energy` (FLOPs per episode).
    """

    simulator: str
    policy: str
    episodes: int
    mean_return: float
    steps: float
    effort: float
    work: float
    work_measured_by: str
    work_reason: str
    mass: float
    distance: float
    cost_of_transport: float
    cost_of_transport_reason: str
    flops: int
    control_energy: float

    def to_dict(self) -> dict[str, float | int | str | bool]:
        """The flat columns of :data:`ENERGY_COLUMNS` (NaN where a value is undefined)."""
        return {
            "effort": self.effort,
            "work": self.work,
            "work_measured_by": self.work_measured_by,
            "mass": self.mass,
            "distance": self.distance,
            "cost_of_transport": self.cost_of_transport,
            "cost_of_transport_defined": not self.cost_of_transport_reason,
            "cost_of_transport_reason": self.cost_of_transport_reason,
            "control_energy": self.control_energy,
            "energy_return": self.mean_return,
            "energy_steps": self.steps,
            "energy_episodes": self.episodes,
            "energy_simulator": self.simulator,
            "energy_policy": self.policy,
        }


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


def energy_outcomes(
    run_dir: Path, *, which: str = "best", episodes: int | None = None, simulator: str | None = None
) -> EnergyOutcomes:
    """The energy outcomes of a saved run, on its deterministic evaluation episodes.

    Args:
        run_dir: a run folder.
        which: ``best`` (default: the policy of the run's fitness) or ``final``.
        episodes: episodes to play; None is the count of the policy's recorded return, so that the episodes
            are exactly those of its fitness.
        simulator: ``evogym``, ``fast``, or None for the one the run was trained on.

    Raises:
        MorphcompError: bad arguments, an unreadable run folder, or a diverged simulation.
    """
    run_dir = Path(run_dir)
    run, model, simulator = _load(run_dir, which, simulator)
    first_seed, recorded = recorded_episodes(run, which)
    count = _episode_count(recorded if episodes is None else episodes)
    seeds = [first_seed + k for k in range(count)]
    with one_torch_thread():
        if simulator == FAST:
            player = _FastPlayer(run, own=trained_on(run_dir, run).name == FAST)
            records = player.record(model, seeds, rescale=run["settings"]["rescale_actions"])
        else:
            records = _evogym_records(run_dir, run, model, seeds)
    body = Body.from_json(run["body"])
    work = float(np.mean([r.work for r in records]))
    distance = float(np.mean([r.distance for r in records]))
    mass = robot_mass(body)
    steps = float(np.mean([r.length for r in records]))
    per_step = flops(run["obs_dim"], run["act_dim"], tuple(run["hidden"]))
    measured = math.isfinite(work)
    return EnergyOutcomes(
        simulator=simulator,
        policy=which,
        episodes=count,
        mean_return=float(np.mean([r.total_return for r in records])),
        steps=steps,
        effort=float(np.mean([actuation_effort(r.actions) for r in records])),
        work=work,
        work_measured_by=simulator if measured else "",
        work_reason="" if measured else _work_reason(simulator),
        mass=mass,
        distance=distance,
        cost_of_transport=cost_of_transport(work, mass, distance),
        cost_of_transport_reason=cost_of_transport_reason(work, mass, distance),
        flops=per_step,
        control_energy=control_energy(per_step, steps),
    )


def _work_reason(simulator: str) -> str:
    if simulator == EVOGYM:
        return NO_WORK_IN_EVOGYM
    return "the JAX physics overflowed its contact slots on some step, so the work is not exact"


class _Recorder(gym.Wrapper):
    """Records the actions EvoGym applies and the robot's centre of mass at reset and at the end."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self.actions: list[np.ndarray] = []
        self.com_start = self._com_x()
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self.actions.append(np.clip(np.asarray(action, dtype=np.float64), c.ACTION_LOW, c.ACTION_HIGH))
        return self.env.step(action)

    def _com_x(self) -> float:
        # EvoGym's own centre of mass (the mean of the robot's points, in metres), which its rewards use.
        return float(self.env.unwrapped.get_pos_com_obs("robot")[0])

    def record(self, episode: Any) -> EpisodeRecord:
        """The episode just played, from its :class:`~morphcomp.control.episodes.Episode`."""
        return EpisodeRecord(
            total_return=episode.total_return,
            length=episode.length,
            actions=np.array(self.actions).reshape(len(self.actions), -1),
            distance=self._com_x() - self.com_start,
            work=math.nan,
        )


def _evogym_records(run_dir: Path, run: dict[str, Any], model: Any, seeds: list[int]) -> list[EpisodeRecord]:
    recorders: list[_Recorder] = []

    def around(inner: gym.Env) -> gym.Env:
        recorders.append(_Recorder(inner))
        return recorders[-1]

    env = run_env(run, simulator=EVOGYM, around_simulator=around)
    try:
        records = []
        for seed in seeds:
            episode = run_episode(model, env, seed=seed)
            records.append(recorders[0].record(episode))
        return records
    except NonFiniteObservation as err:
        raise MorphcompError(f"{run_dir}: measuring the energy outcomes failed: {err}") from None
    finally:
        env.close()


# --- robustness ------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Perturbations:
    """The perturbations of :func:`robustness_outcomes`, each played in ``episodes`` episodes.

    Args:
        action_sigmas: std of Gaussian noise added to every action component on every step, as a
            fraction of the action range (EvoGym's [0.6, 1.6], a range of 1); the simulator clips.
        obs_sigmas: std of Gaussian noise added to every observation component the policy sees
            (observation units: metres, m/s, radians).
        push_speed: a horizontal velocity kick (m/s) given to every point of the robot once, at a
            step drawn uniformly from the middle half of the episode, in a direction (±x) drawn
            too; 0 turns it off. Fast simulator only (EvoGym has no velocity setter).
        stiffness_spread: every spring's stiffness is scaled by one factor per episode, drawn
            uniformly from ``[1 − spread, 1 + spread]``. Fast simulator only (EvoGym's stiffness
            is compiled in). Point masses are a constant of both simulators and are not perturbed.
    """

    action_sigmas: tuple[float, ...] = (0.05, 0.1)
    obs_sigmas: tuple[float, ...] = (0.01, 0.05)
    push_speed: float = 1.0
    stiffness_spread: float = 0.1

    def __post_init__(self) -> None:
        for name in ("action_sigmas", "obs_sigmas"):
            values = tuple(getattr(self, name))
            if not all(isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in values):
                raise MorphcompError(f"{name} must be finite numbers >= 0, got {list(values)}")
            if len(set(values)) != len(values):
                raise MorphcompError(f"{name} lists a level twice: {list(values)}")
            object.__setattr__(self, name, tuple(float(v) for v in values))
        if not (math.isfinite(self.push_speed) and self.push_speed >= 0):
            raise MorphcompError(f"push_speed must be a finite speed >= 0 (m/s), got {self.push_speed}")
        if not (math.isfinite(self.stiffness_spread) and 0 <= self.stiffness_spread < 1):
            raise MorphcompError(f"stiffness_spread must be in [0, 1), got {self.stiffness_spread}")

    def kinds(self) -> list[tuple[str, str, float]]:
        """``(column, kind, level)`` of every perturbation, in column order."""
        return [
            *((f"robustness_action_{s:g}", "action", s) for s in self.action_sigmas),
            *((f"robustness_obs_{s:g}", "obs", s) for s in self.obs_sigmas),
            ("robustness_push", "push", self.push_speed),
            ("robustness_stiffness", "stiffness", self.stiffness_spread),
        ]


_KIND_CODES = {"action": 0, "obs": 1, "push": 2, "stiffness": 3}
_FAST_ONLY = {
    "push": "EvoGym has no velocity setter (EvoSim can only translate objects); use --backend fast",
    "stiffness": "EvoGym's spring constants are compiled into its simulator; use --backend fast",
}


def robustness_columns(perturbations: Perturbations | None = None) -> list[str]:
    """The keys of :meth:`RobustnessOutcomes.to_dict` for these perturbations (default: the defaults)."""
    names = [name for name, _, _ in (perturbations or Perturbations()).kinds()]
    per_kind = [column for name in names for column in (name, f"{name}_mean")]
    return [
        *per_kind,
        "robustness_baseline",
        "robustness_episodes",
        "robustness_seed",
        "robustness_simulator",
    ]


@dataclass(frozen=True, kw_only=True)
class PerturbationOutcome:
    """One perturbation's episodes.

    Args:
        column: its column, e.g. ``robustness_action_0.1``.
        kind: ``action``, ``obs``, ``push`` or ``stiffness``.
        level: the sigma, push speed (m/s) or stiffness spread.
        returns: each perturbed episode's return (empty where not available).
        mean: their mean, the raw outcome; NaN where not available.
        ratio: ``mean / baseline``; NaN where not available or the baseline is not positive.
        reason: why ``mean`` or ``ratio`` is NaN, or ``""``.
    """

    column: str
    kind: str
    level: float
    returns: tuple[float, ...]
    mean: float
    ratio: float
    reason: str


@dataclass(frozen=True, kw_only=True)
class RobustnessOutcomes:
    """How the run's return holds up under each perturbation.

    Args:
        simulator: where the episodes ran.
        policy: ``best`` or ``final``.
        episodes: perturbed episodes per perturbation (K).
        seed: the seed every perturbation is drawn from.
        baseline: the unperturbed mean return (over the run's evaluation episodes), computed in
            the same call as the perturbed ones.
        baseline_returns: each unperturbed episode's return.
        results: one :class:`PerturbationOutcome` per perturbation, in column order.
    """

    simulator: str
    policy: str
    episodes: int
    seed: int
    baseline: float
    baseline_returns: tuple[float, ...]
    results: tuple[PerturbationOutcome, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, float | int | str]:
        """Flat columns (:func:`robustness_columns`): each perturbation's ratio and raw ``_mean``."""
        data: dict[str, float | int | str] = {}
        for result in self.results:
            data[result.column] = result.ratio
            data[f"{result.column}_mean"] = result.mean
        data["robustness_baseline"] = self.baseline
        data["robustness_episodes"] = self.episodes
        data["robustness_seed"] = self.seed
        data["robustness_simulator"] = self.simulator
        return data


@dataclass(frozen=True, kw_only=True)
class _Lane:
    """One episode to play: its reset seed and its perturbation (none for a baseline episode)."""

    reset_seed: int
    baseline: bool = False
    kind: str | None = None  # a key of _KIND_CODES; None is no perturbation
    sigma: float = 0.0  # action or observation noise (kinds action and obs)
    push_step: int = -1
    push_velocity: float = 0.0
    stiffness: float = 1.0
    rng: np.random.Generator | None = None  # draws the noise of kinds action and obs


def _lanes(
    kind: str, level: float, *, seed: int, episodes: int, reset_seeds: list[int], max_steps: int
) -> list[_Lane]:
    """The ``episodes`` perturbed episodes of one perturbation.

    Episode ``j`` draws from its own generator, keyed by the seed, the perturbation and ``j``, so
    it is the same whatever else is played; it resets like evaluation episode ``j mod E`` (E the
    run's evaluation episodes), so it sees the goals the baseline saw.
    """
    lanes = []
    for j in range(episodes):
        rng = np.random.default_rng(
            np.random.SeedSequence(seed, spawn_key=(_KIND_CODES[kind], round(level * 1e6), j))
        )
        reset_seed = reset_seeds[j % len(reset_seeds)]
        if kind in ("action", "obs"):
            lanes.append(_Lane(reset_seed=reset_seed, kind=kind, sigma=level, rng=rng))
        elif kind == "push":
            step = int(rng.integers(max_steps // 4, max(3 * max_steps // 4, max_steps // 4 + 1)))
            direction = 1.0 if rng.random() < 0.5 else -1.0
            lanes.append(
                _Lane(reset_seed=reset_seed, kind=kind, push_step=step, push_velocity=direction * level)
            )
        else:
            scale = float(rng.uniform(1 - level, 1 + level))
            lanes.append(_Lane(reset_seed=reset_seed, kind=kind, stiffness=scale))
    return lanes


def robustness_outcomes(
    run_dir: Path,
    *,
    episodes: int = 10,
    seed: int = 0,
    which: str = "best",
    simulator: str | None = None,
    perturbations: Perturbations | None = None,
) -> RobustnessOutcomes:
    """The robustness outcomes of a saved run: K seeded perturbed episodes per perturbation.

    The baseline is the episodes of the policy's recorded return, unperturbed (for ``best``, the
    fitness's: :func:`~morphcomp.control.evaluation.recorded_episodes`),
    played by the same code as the perturbed ones, so a zero perturbation reproduces it bit for
    bit. In EvoGym the episodes run one after another; in the fast simulator every episode, the
    baseline's included, is a lane of one vmapped step per env step (the baseline then equals the
    run's fitness to rounding: XLA's code for a batch moves last bits). Deterministic under
    ``seed``.

    Args:
        run_dir: a run folder.
        episodes: K, perturbed episodes per perturbation.
        seed: seeds every noise, push and stiffness draw (a non-negative integer below 2**32).
        which: ``best`` or ``final``.
        simulator: ``evogym``, ``fast``, or None for the one the run was trained on.
        perturbations: the perturbations; None plays :class:`Perturbations`' defaults.

    Raises:
        MorphcompError: bad arguments, an unreadable run folder, or a diverged baseline.
    """
    run_dir = Path(run_dir)
    perturbations = Perturbations() if perturbations is None else perturbations
    check_seed(seed)
    episodes = _episode_count(episodes)
    run, model, simulator = _load(run_dir, which, simulator)
    first_seed, recorded = recorded_episodes(run, which)
    reset_seeds = [first_seed + k for k in range(_episode_count(recorded))]
    rescale = run["settings"]["rescale_actions"]
    player = _FastPlayer(run, own=trained_on(run_dir, run).name == FAST) if simulator == FAST else None
    baseline_lanes = [_Lane(reset_seed=s, baseline=True) for s in reset_seeds]
    plan: list[tuple[str, str, float, list[_Lane]]] = []
    unavailable: dict[str, str] = {}
    for column, kind, level in perturbations.kinds():
        if simulator == EVOGYM and kind in _FAST_ONLY:
            unavailable[column] = _FAST_ONLY[kind]
            lanes = []
        else:
            # Only the fast simulator pushes, so only it needs the episode length.
            max_steps = player.max_steps if player is not None else 0
            lanes = _lanes(
                kind, level, seed=seed, episodes=episodes, reset_seeds=reset_seeds, max_steps=max_steps
            )
        plan.append((column, kind, level, lanes))
    every_lane = baseline_lanes + [lane for *_, lanes in plan for lane in lanes]
    with one_torch_thread():
        if player is not None:
            returns = player.play(model, every_lane, rescale=rescale)
        else:
            returns = _evogym_play(run_dir, run, model, every_lane)
    if any(r is None for r in returns[: len(baseline_lanes)]):
        raise MorphcompError(f"{run_dir}: the unperturbed episode diverged (non-finite observation)")
    baseline_returns = tuple(float(r) for r in returns[: len(baseline_lanes)])
    baseline = float(np.mean(baseline_returns))
    results, start = [], len(baseline_lanes)
    for column, kind, level, lanes in plan:
        played = tuple(float(r) for r in returns[start : start + len(lanes)])
        start += len(lanes)
        results.append(_perturbation_outcome(column, kind, level, played, baseline, unavailable.get(column)))
    return RobustnessOutcomes(
        simulator=simulator,
        policy=which,
        episodes=episodes,
        seed=seed,
        baseline=baseline,
        baseline_returns=baseline_returns,
        results=tuple(results),
    )


def _perturbation_outcome(
    column: str, kind: str, level: float, returns: tuple[float, ...], baseline: float, unavailable: str | None
) -> PerturbationOutcome:
    if unavailable is not None:
        return PerturbationOutcome(
            column=column,
            kind=kind,
            level=level,
            returns=(),
            mean=math.nan,
            ratio=math.nan,
            reason=unavailable,
        )
    mean = float(np.mean(returns))
    positive = baseline > 0
    return PerturbationOutcome(
        column=column,
        kind=kind,
        level=level,
        returns=returns,
        mean=mean,
        ratio=robustness_ratio(mean, baseline),
        reason="" if positive else f"the unperturbed return {baseline:.6g} is not positive",
    )


class _Noise(gym.Wrapper):
    """Adds a lane's Gaussian noise to EvoGym's actions (before it clips them) and observations."""

    lane: _Lane | None = None
    total = 0.0  # the finite rewards of the episode so far, for one that diverges

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        return self._observed(obs), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        lane = self.lane
        if lane is not None and lane.kind == "action":
            noise = lane.rng.standard_normal(np.shape(action))
            action = (
                np.asarray(action, dtype=np.float64) + lane.sigma * (c.ACTION_HIGH - c.ACTION_LOW) * noise
            )
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.total += float(reward) if math.isfinite(float(reward)) else 0.0
        return self._observed(obs), reward, terminated, truncated, info

    def _observed(self, obs: Any) -> Any:
        lane = self.lane
        if lane is not None and lane.kind == "obs":
            return obs + lane.sigma * lane.rng.standard_normal(np.shape(obs))
        return obs


def _evogym_play(run_dir: Path, run: dict[str, Any], model: Any, lanes: list[_Lane]) -> list[float | None]:
    """Each lane's return in EvoGym, one episode after another (None for a diverged baseline)."""
    noises: list[_Noise] = []

    def around(inner: gym.Env) -> gym.Env:
        noises.append(_Noise(inner))
        return noises[-1]

    env = run_env(run, simulator=EVOGYM, around_simulator=around)
    returns: list[float | None] = []
    try:
        for lane in lanes:
            noises[0].lane, noises[0].total = lane, 0.0
            try:
                returns.append(run_episode(model, env, seed=lane.reset_seed).total_return)
            except NonFiniteObservation:
                # A perturbed simulation that blows up ends as an unstable one does in EvoGym.
                returns.append(None if lane.baseline else noises[0].total + UNSTABLE_PENALTY)
    finally:
        env.close()
    return returns


class _FastPlayer:
    """Episodes of a policy on the fast simulator, every episode a lane of one vmapped step.

    Each lane runs the policy on its own observation, exactly as the fast backend's evaluation
    does; a single lane is bit-identical to :class:`~morphcomp.sim.gym.FastEnv` and so to the
    run's fitness.

    Args:
        run: the run's run.json.
        own: the run was trained on the fast backend (its ``sim_padding`` is then used, so that the
            simulator runs the arithmetic of its training).
    """

    def __init__(self, run: dict[str, Any], *, own: bool) -> None:
        from morphcomp.sim.padding import Padding
        from morphcomp.sim.tasks import TASKS as FAST_TASKS

        task = run["task"]
        if task not in FAST_TASKS:
            raise MorphcompError(
                f"the fast simulator has no task {task!r} (it has {', '.join(FAST_TASKS)}): use simulator evogym"
            )
        padding = None
        if own and run.get("sim_padding") is not None:
            try:
                padding = Padding(**{name: int(run["sim_padding"][name]) for name in Padding._fields})
            except (KeyError, TypeError, ValueError):
                raise MorphcompError(
                    f"run.json's sim_padding {run['sim_padding']!r} is not a padding; train the run again"
                ) from None
        self.sim, self._reset, self._step = _fast_functions(task, Body.from_json(run["body"]).text, padding)
        self.obs_dim, self.act_dim = int(self.sim.obs_dims[0]), int(self.sim.act_dims[0])
        if (self.obs_dim, self.act_dim) != (run["obs_dim"], run["act_dim"]):
            raise MorphcompError(
                f"run.json's body and task give observations ({self.obs_dim},) and actions ({self.act_dim},), "
                f"its obs_dim and act_dim say ({run['obs_dim']},) and ({run['act_dim']},): the run folder "
                "was edited; train the run again"
            )
        self.max_steps = int(self.sim.spec.max_steps)

    def _to_env(self, rescale: bool) -> Callable[[np.ndarray], np.ndarray] | None:
        if not rescale:
            return None
        from gymnasium.spaces import Box
        from gymnasium.wrappers.utils import rescale_box

        box = Box(c.ACTION_LOW, c.ACTION_HIGH, shape=(self.act_dim,), dtype=np.float64)
        return rescale_box(box, -1.0, 1.0)[2]  # the function gymnasium's RescaleAction applies

    def play(
        self, model: Any, lanes: Sequence[_Lane], *, rescale: bool, trajectory: list | None = None
    ) -> list[float | None]:
        """Each lane's return; None for a baseline lane (no noise) whose simulation diverged.

        Args:
            model: the policy (``predict(obs, deterministic=True)``).
            lanes: the episodes.
            rescale: the policy acts in [-1, 1].
            trajectory: for a single lane, filled with ``(state at the step's start, padded action)``
                of every step, and the final state last.
        """
        import jax
        import jax.numpy as jnp

        from morphcomp.sim.gym import next_reset_key

        n = len(lanes)
        to_env = self._to_env(rescale)
        params = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), self.sim.params)
        if any(lane.kind == "stiffness" for lane in lanes):
            scales = np.array([lane.stiffness for lane in lanes])
            body = params.body._replace(edge_k=params.body.edge_k * jnp.asarray(scales)[:, None])
            params = params._replace(body=body)
        keys = jnp.stack([next_reset_key(jax.random.key(lane.reset_seed))[1] for lane in lanes])
        state, obs = self._reset(keys, params)
        actions = np.zeros((n, self.sim.padding.actuators))
        totals = [0.0] * n
        done = [False] * n
        diverged = [False] * n
        point_mask = np.asarray(self.sim.params.body.point_mask[0])
        t = 0
        while not all(done):
            seen = np.asarray(obs)
            for i, lane in enumerate(lanes):
                if done[i]:
                    continue
                observation = seen[i, : self.obs_dim]
                if lane.kind == "obs":
                    observation = observation + lane.sigma * lane.rng.standard_normal(self.obs_dim)
                action, _ = model.predict(observation, deterministic=True)
                action = action if to_env is None else to_env(action)
                if lane.kind == "action":
                    noise = lane.rng.standard_normal(self.act_dim)
                    action = action + lane.sigma * (c.ACTION_HIGH - c.ACTION_LOW) * noise
                actions[i, : self.act_dim] = action
            state = self._pushed(state, lanes, t, point_mask)
            if trajectory is not None:
                trajectory.append((state.phys, actions.copy()))
            state, obs, reward, _, info = self._step(state, jnp.asarray(actions))
            rewards = np.asarray(reward)
            ended = np.asarray(info["terminated"]) | np.asarray(info["truncated"])
            seen = np.asarray(obs)
            for i in range(n):
                if done[i]:
                    continue
                value = float(rewards[i])
                if not (np.all(np.isfinite(seen[i, : self.obs_dim])) and math.isfinite(value)):
                    done[i] = diverged[i] = True
                    continue
                totals[i] += value
                done[i] = bool(ended[i])
            t += 1
        if trajectory is not None:
            trajectory.append(state.phys)
        # A perturbed simulation that blows up ends as an unstable one does in EvoGym.
        return [
            (None if lane.baseline else total + UNSTABLE_PENALTY) if bad else total
            for lane, total, bad in zip(lanes, totals, diverged, strict=True)
        ]

    def _pushed(self, state: Any, lanes: Sequence[_Lane], t: int, point_mask: np.ndarray) -> Any:
        """``state`` with the kick of every lane whose push is due at step ``t`` added to its points."""
        due = [lane.kind == "push" and lane.push_step == t for lane in lanes]
        if not any(due):
            return state
        kick = np.array([lane.push_velocity if now else 0.0 for lane, now in zip(lanes, due, strict=True)])
        import jax.numpy as jnp

        # Only the robot's real points move; a padded point must stay at rest.
        dv = np.zeros(state.phys.vel.shape)
        dv[:, :, 0] = kick[:, None] * point_mask[None, :]
        phys = state.phys._replace(
            vel=state.phys.vel + jnp.asarray(dv), vel_true=state.phys.vel_true + jnp.asarray(dv)
        )
        return state._replace(phys=phys)

    def record(self, model: Any, seeds: list[int], *, rescale: bool) -> list[EpisodeRecord]:
        """The unperturbed episodes reset with ``seeds``, one lane at a time, with their work."""
        import jax

        records = []
        for seed in seeds:
            trajectory: list = []
            lane = _Lane(reset_seed=seed, baseline=True)
            total = self.play(model, [lane], rescale=rescale, trajectory=trajectory)[0]
            if total is None:
                raise MorphcompError("measuring the energy outcomes failed: the simulation diverged")
            final = trajectory.pop()
            states = jax.tree.map(lambda *xs: np.concatenate(xs), *(s for s, _ in trajectory))
            actions = np.concatenate([a for _, a in trajectory])
            work, overflow = actuator_work(self.sim, states, actions)
            mask = np.asarray(self.sim.params.body.point_mask[0])
            com = [float(np.asarray(s.pos)[0, mask, 0].mean()) for s in (trajectory[0][0], final)]
            records.append(
                EpisodeRecord(
                    total_return=total,
                    length=len(trajectory),
                    actions=np.clip(actions[:, : self.act_dim], c.ACTION_LOW, c.ACTION_HIGH),
                    distance=com[1] - com[0],
                    work=math.nan if overflow else float(work.sum()),
                )
            )
        return records


_COMPILED: dict[tuple, tuple[Any, Callable, Callable]] = {}
"""Per task and simulator shapes: the task whose pure functions were jitted, and the jitted ones."""


def _fast_functions(task: str, body_text: str, padding: Any) -> tuple[Any, Callable, Callable]:
    """A one-body fast-simulator task and its jitted, vmapped reset and step.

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


# --- shared ----------------------------------------------------------------------------------


def _episode_count(episodes: Any) -> int:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise MorphcompError(f"episodes must be a whole number of at least 1, got {str(episodes)[:40]}")
    limits.EPISODES.check(episodes, "episodes")
    return episodes


def _load(run_dir: Path, which: str, simulator: str | None) -> tuple[dict[str, Any], Any, str]:
    """run.json, the ``which`` policy and the simulator to play in (the run's own for None)."""
    if which not in POLICY_KINDS:
        raise MorphcompError(f"unknown policy {which!r}: use one of {', '.join(POLICY_KINDS)}")
    if simulator is not None and simulator not in SIMULATORS:
        raise MorphcompError(f"unknown simulator {simulator!r}: use one of {', '.join(SIMULATORS)}")
    run = load_run(run_dir)
    model = load_policy(run_dir, run, which)
    return run, model, simulator or trained_on(run_dir, run).name
