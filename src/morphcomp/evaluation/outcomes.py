"""Outcomes of a trained run beyond its fitness: what the behaviour costs, and how well it holds up.

Two groups, each computed from a run folder by one function that a study stage can call per run,
and each returned as a frozen dataclass whose ``to_dict`` gives flat, stable columns:

- :func:`energy_outcomes` -> :class:`EnergyOutcomes`: actuation effort, the actuators'
  mechanical work, cost of transport and control energy, measured on the run's deterministic
  evaluation episodes (the ones its fitness is measured on);
- :func:`robustness_outcomes` -> :class:`RobustnessOutcomes`: the mean return under seeded
  perturbations (action noise, observation noise, a push, spring stiffness), divided by the
  unperturbed return and also as the raw mean.

The pure pieces, each tested against values computed by hand, are in
:mod:`morphcomp.evaluation.measures`; the episode players of both simulators in
:mod:`morphcomp.evaluation.players`.
docs/outcomes.md defines every outcome, its units and the simulator that measures it.

EvoGym exposes neither spring forces nor a velocity setter, so an EvoGym evaluation has no work
(and so no cost of transport), no push and no stiffness perturbation; those fields are NaN with a
reason. Evaluating an EvoGym-trained run in a simulator with episode lanes (the fast backend's,
``simulator`` being that backend's name) measures them there, as a transfer check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.measures import (
    NO_WORK_IN_EVOGYM,
    PERTURBATION_CODES,
    EpisodeLane,
    actuation_effort,
    control_energy,
    cost_of_transport,
    cost_of_transport_reason,
    episode_count,
    load_run_policy,
    robot_mass,
    robustness_ratio,
)
from morphcomp.evaluation.players import evogym_play, evogym_records, lane_player
from morphcomp.evaluation.replay import (
    evaluate_run,
    one_torch_thread,
    recorded_episodes,
    trained_on,
)
from morphcomp.tasks import has_random_goals
from morphcomp.training.backends import EVOGYM
from morphcomp.training.run_folder import check_seed, load_run
from morphcomp.training.spec import flops

# --- pure outcome functions ------------------------------------------------------------------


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
            selection's; :func:`~morphcomp.evaluation.replay.recorded_episodes`).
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
    episodes = episode_count(recorded_episodes(run, "best")[1])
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
            (:func:`~morphcomp.evaluation.replay.recorded_episodes`).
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
    run, model, backend = load_run_policy(run_dir, which, simulator)
    simulator = backend.name
    first_seed, recorded = recorded_episodes(run, which)
    count = episode_count(recorded if episodes is None else episodes)
    seeds = [first_seed + k for k in range(count)]
    player = lane_player(run_dir, run, backend)
    with one_torch_thread():
        if player is not None:
            records = player.record(model, seeds, rescale=run["settings"]["rescale_actions"])
        else:
            records = evogym_records(run_dir, run, model, seeds)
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
        work_reason="" if measured else _work_reason(player is not None),
        mass=mass,
        distance=distance,
        cost_of_transport=cost_of_transport(work, mass, distance),
        cost_of_transport_reason=cost_of_transport_reason(work, mass, distance),
        flops=per_step,
        control_energy=control_energy(per_step, steps),
    )


def _work_reason(played_in_lanes: bool) -> str:
    if not played_in_lanes:
        return NO_WORK_IN_EVOGYM
    return "the JAX physics overflowed its contact slots on some step, so the work is not exact"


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


_LANES_ONLY = {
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


def _lanes(
    kind: str, level: float, *, seed: int, episodes: int, reset_seeds: list[int], max_steps: int
) -> list[EpisodeLane]:
    """The ``episodes`` perturbed episodes of one perturbation.

    Episode ``j`` draws from its own generator, keyed by the seed, the perturbation and ``j``, so
    it is the same whatever else is played; it resets like evaluation episode ``j mod E`` (E the
    run's evaluation episodes), so it sees the goals the baseline saw.
    """
    lanes = []
    for j in range(episodes):
        rng = np.random.default_rng(
            np.random.SeedSequence(seed, spawn_key=(PERTURBATION_CODES[kind], round(level * 1e6), j))
        )
        reset_seed = reset_seeds[j % len(reset_seeds)]
        if kind in ("action", "obs"):
            lanes.append(EpisodeLane(reset_seed=reset_seed, kind=kind, sigma=level, rng=rng))
        elif kind == "push":
            step = int(rng.integers(max_steps // 4, max(3 * max_steps // 4, max_steps // 4 + 1)))
            direction = 1.0 if rng.random() < 0.5 else -1.0
            lanes.append(
                EpisodeLane(reset_seed=reset_seed, kind=kind, push_step=step, push_velocity=direction * level)
            )
        else:
            scale = float(rng.uniform(1 - level, 1 + level))
            lanes.append(EpisodeLane(reset_seed=reset_seed, kind=kind, stiffness=scale))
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
    fitness's: :func:`~morphcomp.evaluation.replay.recorded_episodes`),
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
    episodes = episode_count(episodes)
    run, model, backend = load_run_policy(run_dir, which, simulator)
    simulator = backend.name
    first_seed, recorded = recorded_episodes(run, which)
    reset_seeds = [first_seed + k for k in range(episode_count(recorded))]
    rescale = run["settings"]["rescale_actions"]
    player = lane_player(run_dir, run, backend)
    baseline_lanes = [EpisodeLane(reset_seed=s, baseline=True) for s in reset_seeds]
    plan: list[tuple[str, str, float, list[EpisodeLane]]] = []
    unavailable: dict[str, str] = {}
    for column, kind, level in perturbations.kinds():
        if player is None and kind in _LANES_ONLY:
            unavailable[column] = _LANES_ONLY[kind]
            lanes = []
        else:
            # Only a simulator with lanes pushes, so only it needs the episode length.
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
            returns = evogym_play(run_dir, run, model, every_lane)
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


# --- shared ----------------------------------------------------------------------------------
