"""Energy and robustness outcomes (morphcomp.evaluation.outcomes) and ``evaluate --energy/--robustness``.

The pure outcome functions are checked against values computed by hand; the actuators' work
against an independent NumPy integration on the reference physics; the episode-level outcomes on
a real, briefly trained SB3 run in real EvoGym and on its fast-backend copy (its actor as a
PortablePolicy) in the real fast simulator.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.cli import main
from morphcomp.errors import MorphcompError
from morphcomp.evaluation import evaluate_run
from morphcomp.evaluation.measures import (
    ENERGY_COLUMNS,
    NO_WORK_IN_EVOGYM,
    actuation_effort,
    actuator_work,
    control_energy,
    cost_of_transport,
    cost_of_transport_reason,
    robot_mass,
    robustness_ratio,
)
from morphcomp.evaluation.outcomes import (
    Perturbations,
    energy_outcomes,
    robustness_columns,
    robustness_outcomes,
    transfer_outcomes,
)
from morphcomp.evaluation.replay import load_policy
from morphcomp.sim import constants as c
from morphcomp.tasks import make_env
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import PORTABLE_POLICY_FILES, load_run
from tests.run_folders import episode_by_hand, sb3_run_with_fast_copy

TASK = "Walker-v0"
BODY = "33/34"  # 9 points, 4 actuators: short episodes


@dataclasses.dataclass(frozen=True)
class Runs:
    sb3: Path
    fast: Path
    fitness: float  # the SB3 run's, in EvoGym
    fast_fitness: float  # the fast copy's, in the fast simulator


def _runs(root: Path, *, body: str, task: str, overrides: dict | None = None) -> Runs:
    """An SB3 run and its fast copy, whose run.json records the fitness the fast simulator gives it."""
    result, sb3, fast = sb3_run_with_fast_copy(root, body=body, task=task, overrides=overrides)
    copy = dataclasses.replace(result, backend="fast", run_dir=str(fast))
    (fast / "run.json").write_text(json.dumps(copy.to_json()))
    [fast_fitness] = evaluate_run(fast)
    copy = dataclasses.replace(copy, fitness=fast_fitness, final_return=fast_fitness)
    (fast / "run.json").write_text(json.dumps(copy.to_json()))
    return Runs(sb3=sb3, fast=fast, fitness=result.fitness, fast_fitness=fast_fitness)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    return _runs(tmp_path_factory.mktemp("outcomes"), body=BODY, task=TASK)


# --- by hand ---------------------------------------------------------------------------------


def test_effort_of_a_fixed_action_sequence() -> None:
    # |1-1| + |1.6-1| + |0.6-1| + |1.2-1| + |clip(2.0)-1| + |clip(0.0)-1| = 0 + .6 + .4 + .2 + .6 + .4
    actions = [[1.0, 1.6], [0.6, 1.2], [2.0, 0.0]]
    assert actuation_effort(actions) == pytest.approx(2.2, abs=1e-12)
    assert actuation_effort(np.ones((500, 4))) == 0.0


def test_cost_of_transport_of_known_work_mass_and_distance() -> None:
    # 990 J / (9 × 110 m/s² × 0.5 m) = 2
    assert cost_of_transport(990.0, 9.0, 0.5) == pytest.approx(2.0, abs=1e-9)
    assert cost_of_transport(1.0, 2.0, 0.25, gravity=2.0) == pytest.approx(1.0, abs=1e-9)
    assert cost_of_transport_reason(990.0, 9.0, 0.5) == ""


@pytest.mark.parametrize(
    ("work", "mass", "distance", "needle"),
    [
        (990.0, 9.0, 0.0, "did not move forward"),
        (990.0, 9.0, -0.3, "did not move forward"),
        (math.nan, 9.0, 0.5, "no work measured"),
        (990.0, 0.0, 0.5, "not positive"),
    ],
)
def test_cost_of_transport_is_nan_with_a_reason_where_undefined(work, mass, distance, needle) -> None:
    assert math.isnan(cost_of_transport(work, mass, distance))
    assert needle in cost_of_transport_reason(work, mass, distance)


def test_control_energy_mass_and_ratio_by_hand() -> None:
    assert control_energy(181_760, 500) == 90_880_000.0
    assert robot_mass(Body.from_text("33/34")) == 9.0  # a 2×2 block: 3 × 3 corners
    assert robot_mass(Body.from_text("333")) == 8.0  # a 3×1 row: 4 × 2 corners
    assert robustness_ratio(0.5, 2.0) == 0.25
    assert math.isnan(robustness_ratio(0.5, 0.0)) and math.isnan(robustness_ratio(0.5, -1.0))


def test_actuator_work_matches_an_independent_numpy_integration() -> None:
    """Ten env steps of the NumPy reference physics, |k (l - r) dl/dt| dt summed by hand per substep,
    against actuator_work re-simulating the same steps from the same states on the JAX physics."""
    from morphcomp.sim import batched as bt
    from morphcomp.sim.env import BatchedTask
    from morphcomp.sim.reference import ReferenceSim
    from morphcomp.sim.tasks import task_world

    grid = Body.from_text(BODY).grid
    ref = ReferenceSim(task_world(TASK, grid))
    sim = BatchedTask.build(TASK, [grid])
    assert sim.padding.points == ref.n  # one body: no padded points, so the states carry over as they are
    rng = np.random.default_rng(7)
    actions = rng.uniform(0.5, 1.7, (10, sim.padding.actuators))  # some outside the box: clipped
    driven = ref.drive_count > 0
    state, starts, expected = ref.initial_state(), [], []
    for action in actions:
        starts.append(state)
        goal = ref.goal_lengths(np.clip(action, c.ACTION_LOW, c.ACTION_HIGH))
        work = 0.0
        for _ in range(c.SUBSTEPS):
            q = state.pos[ref.edge_a] - state.pos[ref.edge_b]
            length = np.hypot(q[:, 0], q[:, 1])
            rest = length + (goal - length) * c.ACTUATOR_CONVERGENCE
            dv = state.vel[ref.edge_a] - state.vel[ref.edge_b]
            rate = (q * dv).sum(axis=1) / length
            work += float(np.abs(ref.edge_k * (length - rest) * rate)[driven].sum()) * c.DT
            state, unstable = ref.substep(state, goal)
            assert not unstable
        expected.append(work)
    states = bt.State(*(np.stack([getattr(s, f) for s in starts]) for f in ("pos", "vel", "vel_true")))
    work, overflow = actuator_work(sim, states, actions)
    assert not overflow
    assert min(expected) > 0
    np.testing.assert_allclose(work, expected, rtol=1e-9)


def test_bodies_of_one_shape_share_the_compiled_simulator_exactly() -> None:
    """A study worker plays a batch's bodies on one compiled reset and step: body B on the functions
    compiled for body A gives what B's own compiled functions give, bit for bit."""
    import jax
    import jax.numpy as jnp

    from morphcomp.sim.env import BatchedTask
    from morphcomp.sim.gym import next_reset_key
    from morphcomp.sim.lanes import episode_lanes

    first, reset, step = episode_lanes(TASK, BODY, None)
    other, shared_reset, shared_step = episode_lanes(TASK, "34/43", first.padding)
    assert (shared_reset, shared_step) == (reset, step)
    own = BatchedTask.build(TASK, [Body.from_text("34/43").grid], padding=first.padding)
    own_reset, own_step = jax.jit(jax.vmap(own.reset)), jax.jit(jax.vmap(own.step))
    keys = jnp.stack([next_reset_key(jax.random.key(0))[1]])
    actions = np.random.default_rng(3).uniform(0.6, 1.6, (20, 1, first.padding.actuators))
    trajectories = []
    for play_reset, play_step in ((reset, step), (own_reset, own_step)):
        state, obs = play_reset(keys, other.params)
        seen = [np.asarray(obs)]
        for action in actions:
            state, obs, reward, _, _ = play_step(state, jnp.asarray(action))
            seen += [np.asarray(obs), np.asarray(reward)]
        trajectories.append(seen)
    assert all(np.array_equal(a, b) for a, b in zip(*trajectories, strict=True))


# --- on real runs ----------------------------------------------------------------------------


def _evogym_episode_by_hand(runs: Runs) -> tuple[float, float, np.ndarray]:
    """The SB3 run's evaluation episode played apart from morphcomp's evaluation code:
    (return, centre-of-mass displacement, clipped actions)."""
    run = load_run(runs.sb3)
    model = load_policy(runs.sb3, run, "best")
    inner = make_env(TASK, Body.from_text(BODY), seed=run["eval_seed"])
    env = gym.wrappers.RescaleAction(inner, -1.0, 1.0)
    try:
        obs, _ = env.reset(seed=run["eval_seed"])
        start = float(np.mean(inner.unwrapped._sim.object_pos_at_time(0, "robot")[0]) * 0.1)
        total, actions = 0.0, []
        while True:
            action, _ = model.predict(obs, deterministic=True)
            actions.append(np.clip(env.action(action), c.ACTION_LOW, c.ACTION_HIGH))
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            if terminated or truncated:
                sim = inner.unwrapped._sim
                end = float(np.mean(sim.object_pos_at_time(sim.get_time(), "robot")[0]) * 0.1)
                return total, end - start, np.array(actions)
    finally:
        env.close()


def test_energy_outcomes_in_evogym_are_those_of_the_fitness_episode(runs) -> None:
    energy = energy_outcomes(runs.sb3)
    total, distance, actions = _evogym_episode_by_hand(runs)
    assert energy.mean_return == runs.fitness == total  # the very episode of the run's fitness
    assert (energy.simulator, energy.policy, energy.episodes, energy.steps) == ("evogym", "best", 1, 500.0)
    assert energy.effort == pytest.approx(actuation_effort(actions), abs=1e-9)
    assert energy.distance == pytest.approx(distance, abs=1e-9)
    assert energy.mass == 9.0
    run = load_run(runs.sb3)
    assert energy.control_energy == run["flops"] * 500
    # EvoGym measures no work, so the cost of transport is undefined and says why.
    assert (
        math.isnan(energy.work) and energy.work_measured_by == "" and energy.work_reason == NO_WORK_IN_EVOGYM
    )
    assert math.isnan(energy.cost_of_transport) and energy.cost_of_transport_reason == "no work measured"
    data = energy.to_dict()
    assert tuple(data) == ENERGY_COLUMNS
    assert data["cost_of_transport_defined"] is False


def test_energy_outcomes_in_the_fast_simulator_measure_work(runs) -> None:
    energy = energy_outcomes(runs.fast)
    assert energy.mean_return == runs.fast_fitness  # bit for bit: the run's fitness episode
    assert energy.work_measured_by == "fast" and energy.work > 0
    if energy.distance > 0:
        assert energy.cost_of_transport == pytest.approx(
            energy.work / (9.0 * 110.0 * energy.distance), rel=1e-12
        )
    else:
        assert (
            math.isnan(energy.cost_of_transport) and "did not move forward" in energy.cost_of_transport_reason
        )
    # The same policy in EvoGym drives its actuators alike (the simulators agree to rounding at first).
    assert energy.effort == pytest.approx(energy_outcomes(runs.fast, simulator="evogym").effort, rel=1e-3)


_SMALL = Perturbations(action_sigmas=(0.1,), obs_sigmas=(0.05,), push_speed=2.0, stiffness_spread=0.1)
_ZERO = Perturbations(action_sigmas=(0.0,), obs_sigmas=(0.0,), push_speed=0.0, stiffness_spread=0.0)


# 1 baseline + 4 perturbations x 3 episodes: the 13 lanes of `evaluate --robustness --episodes 2`
# (6 default perturbations x 2 + 1), so that XLA compiles that batch once for this whole file.
_EPISODES = 3


def test_fast_robustness_zero_perturbation_is_exact_and_the_rest_is_deterministic(runs) -> None:
    zero = robustness_outcomes(runs.fast, episodes=_EPISODES, perturbations=_ZERO)
    [baseline] = zero.baseline_returns
    # Every perturbation at zero goes through the perturbed code and reproduces the baseline exactly.
    assert all(r.returns == (baseline,) * _EPISODES for r in zero.results)
    # The baseline is a lane of a batch, whose XLA code moves last bits: the fitness to rounding.
    assert baseline == pytest.approx(runs.fast_fitness, abs=1e-9)
    first = robustness_outcomes(runs.fast, episodes=_EPISODES, seed=5, perturbations=_SMALL)
    again = robustness_outcomes(runs.fast, episodes=_EPISODES, seed=5, perturbations=_SMALL)
    other = robustness_outcomes(runs.fast, episodes=_EPISODES, seed=6, perturbations=_SMALL)
    assert [r.returns for r in first.results] == [r.returns for r in again.results]
    assert first.baseline_returns == zero.baseline_returns
    for result, different in zip(first.results, other.results, strict=True):
        assert len(result.returns) == _EPISODES
        assert result.mean == pytest.approx(np.mean(result.returns), abs=1e-15)
        assert result.returns != different.returns  # every perturbation draws from the seed
        assert result.returns != (baseline,) * _EPISODES  # and perturbs the episode
        assert result.ratio == robustness_ratio(result.mean, first.baseline) or math.isnan(result.ratio)
    assert list(first.to_dict()) == robustness_columns(_SMALL)


def test_evogym_robustness_is_exact_at_zero_and_has_no_push(runs) -> None:
    zero = robustness_outcomes(runs.sb3, episodes=1, perturbations=_ZERO)
    assert zero.baseline_returns == (runs.fitness,)
    by_kind = {r.kind: r for r in zero.results}
    assert by_kind["action"].returns == by_kind["obs"].returns == (runs.fitness,)
    for kind in ("push", "stiffness"):
        assert by_kind[kind].returns == () and math.isnan(by_kind[kind].mean)
        assert "EvoGym" in by_kind[kind].reason and "--backend fast" in by_kind[kind].reason
    noisy = Perturbations(action_sigmas=(0.1,), obs_sigmas=())
    first, again = (robustness_outcomes(runs.sb3, episodes=1, seed=1, perturbations=noisy) for _ in range(2))
    assert first.results[0].returns == again.results[0].returns != (runs.fitness,)


def test_default_columns_are_stable() -> None:
    assert robustness_columns() == [
        "robustness_action_0.05",
        "robustness_action_0.05_mean",
        "robustness_action_0.1",
        "robustness_action_0.1_mean",
        "robustness_obs_0.01",
        "robustness_obs_0.01_mean",
        "robustness_obs_0.05",
        "robustness_obs_0.05_mean",
        "robustness_push",
        "robustness_push_mean",
        "robustness_stiffness",
        "robustness_stiffness_mean",
        "robustness_baseline",
        "robustness_episodes",
        "robustness_seed",
        "robustness_simulator",
    ]


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"action_sigmas": (-0.1,)}, "action_sigmas must be finite numbers >= 0"),
        ({"obs_sigmas": (0.1, 0.1)}, "lists a level twice"),
        ({"push_speed": math.inf}, "push_speed must be"),
        ({"stiffness_spread": 1.0}, "stiffness_spread must be in [0, 1)"),
    ],
)
def test_bad_perturbations_are_refused(kwargs, needle) -> None:
    with pytest.raises(MorphcompError, match=needle.replace("[", r"\[").replace(")", r"\)")):
        Perturbations(**kwargs)


# --- the command -----------------------------------------------------------------------------


def _evaluate(capsys, *args: str) -> str:
    """``morphcomp evaluate ARGS`` in this process (so it reuses the simulators compiled above); stdout."""
    capsys.readouterr()
    assert main(["evaluate", *args]) == 0
    return capsys.readouterr().out


def test_evaluate_energy_json(runs, capsys) -> None:
    energy = json.loads(_evaluate(capsys, str(runs.sb3), "--energy", "--json"))["energy"]
    assert energy["energy_return"] == runs.fitness
    assert energy["work"] is None and energy["cost_of_transport"] is None  # JSON has no NaN
    assert energy["cost_of_transport_reason"] == "no work measured"


def test_evaluate_robustness_prints_a_table(runs, capsys) -> None:
    out = _evaluate(capsys, str(runs.fast), "--robustness", "--episodes", "2", "--seed", "2")
    lines = out.strip().splitlines()
    assert lines[0].startswith("robustness of the best policy in fast, 2 episode(s) per perturbation, seed 2")
    assert [line.split()[0] for line in lines[2:]] == robustness_columns()[:-4:2]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--energy", "--episodes", "0"], "--episodes needs a whole number of at least 1, got '0'"),
        (["--robustness", "--seed", "x"], "--seed needs a whole number of at least 0, got 'x'"),
        (["--robustness", "--seed", str(2**32)], "seed must be a non-negative integer below 2**32"),
        (["--energy", "--seed", "1"], "--seed seeds the perturbations of --robustness"),
    ],
)
def test_evaluate_outcomes_bad_input_is_one_line(runs, capsys, args, needle) -> None:
    _assert_one_line_error(capsys, [str(runs.sb3), *args], needle)


def test_evaluate_outcomes_of_a_missing_run_is_one_line(tmp_path, capsys) -> None:
    _assert_one_line_error(capsys, [str(tmp_path / "nothing"), "--energy"], "run.json")


def _assert_one_line_error(capsys, args: list[str], needle: str) -> None:
    """``morphcomp evaluate ARGS`` in this process fails with exit status 2 and one line naming ``needle``."""
    capsys.readouterr()
    assert main(["evaluate", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("morphcomp evaluate: error: ")
    assert len(captured.err.strip().splitlines()) == 1 and needle in captured.err


def test_transfer_outcomes_replay_the_fitness_episode_in_evogym(runs) -> None:
    # An EvoGym-trained run's re-evaluation is its fitness episode again, bit for bit.
    own = transfer_outcomes(runs.sb3)
    assert own.evogym_fitness == runs.fitness and own.fitness == runs.fitness and own.episodes == 1
    # The fast copy holds the same policy, played by its NumPy forward pass: in EvoGym it scores what
    # a hand-written episode of it scores, bit for bit (not quite what SB3's torch forward pass
    # scored: their last bits differ, and a chaotic gait can amplify them, by 3.6e-3 on the AMD
    # EPYC), and its ratio is that over its fast-simulator fitness (NaN unless that is positive).
    moved = transfer_outcomes(runs.fast).to_dict()
    best = PortablePolicy.load(runs.fast / PORTABLE_POLICY_FILES["best"])
    by_hand, _ = episode_by_hand(best, load_run(runs.fast)["eval_seed"], "evogym", task=TASK, body=BODY)
    assert moved["evogym_fitness"] == by_hand
    expected = moved["evogym_fitness"] / runs.fast_fitness if runs.fast_fitness > 0 else math.nan
    assert moved["transfer_ratio"] == pytest.approx(expected, nan_ok=True)
    assert moved["transfer_episodes"] == 1


def _evogym_return_with_goals(policy: PortablePolicy, seed: int, goals: list[int], *, body: str) -> float:
    """BidirectionalWalker-v0's episode by hand in EvoGym's own env (not morphcomp's wrapper), with
    its goal draw replaced by ``goals``."""
    import evogym.envs  # noqa: F401  (registers the ids)
    from evogym.envs.multi_goal import WalkToX

    inner = gym.make("BidirectionalWalker-v0", body=Body.from_text(body).grid.astype(np.float64))
    base = inner.unwrapped
    base.set_random_goals = lambda *_: base.init_reward_goals([WalkToX(g) for g in goals])
    env = gym.wrappers.RescaleAction(inner, -1.0, 1.0)
    obs, _ = env.reset(seed=seed)
    assert [goal.x_goal for goal in base.goals] == goals
    total = 0.0
    while True:
        obs, reward, terminated, truncated, _ = env.step(np.clip(policy.mean_action(obs), -1.0, 1.0))
        total += float(reward)
        if terminated or truncated:
            env.close()
            return total


def test_a_fast_runs_transfer_replays_the_fast_simulators_goals_in_evogym(tmp_path) -> None:
    # The same seed draws other goals in EvoGym (Python's random) than in the fast simulator (a JAX
    # key): the transfer check must play the goals the run's fitness was measured on.
    from morphcomp.sim.gym import FastEnv
    from morphcomp.training.backends import BACKENDS

    body = "33333/30303"
    # One goal sequence (the paper's protocol), so that one episode by hand is the whole fitness.
    runs = _runs(
        tmp_path, body=body, task="BidirectionalWalker-v0", overrides={"fitness_protocol": "best-eval"}
    )
    seed = load_run(runs.fast)["eval_seed"]
    goals = BACKENDS["fast"].goal_sequence("BidirectionalWalker-v0", seed)
    fast = FastEnv("BidirectionalWalker-v0", Body.from_text(body))
    fast.reset(seed=seed)
    assert goals == [int(g) for g in fast._state.goals[: int(fast._state.n_goals)]]
    evogym_goals = make_env("BidirectionalWalker-v0", Body.from_text(body), seed=seed)
    evogym_goals.reset(seed=seed)
    assert [g.x_goal for g in evogym_goals.unwrapped.goals] != goals
    evogym_goals.close()

    best = PortablePolicy.load(runs.fast / PORTABLE_POLICY_FILES["best"])
    moved = transfer_outcomes(runs.fast)
    assert moved.evogym_fitness == _evogym_return_with_goals(best, seed, goals, body=body)
    assert evaluate_run(runs.fast, simulator="evogym") == [moved.evogym_fitness]
    # Beside it, the same policy on EvoGym's own goal draw for that seed: a test of following goals.
    own_goals = make_env("BidirectionalWalker-v0", Body.from_text(body), seed=seed)
    own_goals.reset(seed=seed)
    evogym_draw = [g.x_goal for g in own_goals.unwrapped.goals]
    own_goals.close()
    assert moved.evogym_own_goals_fitness == _evogym_return_with_goals(best, seed, evogym_draw, body=body)
    as_columns = moved.to_dict()
    assert as_columns["transfer_own_goals_ratio"] == pytest.approx(
        robustness_ratio(moved.evogym_own_goals_fitness, moved.fitness), nan_ok=True
    )
    # An EvoGym run plays EvoGym's own goals, as it was trained and evaluated: the two are one.
    own = transfer_outcomes(runs.sb3)
    assert own.evogym_fitness == runs.fitness == own.evogym_own_goals_fitness


def test_evogym_replays_given_goals_and_refuses_a_later_reset_without_a_seed() -> None:
    body = Body.from_text("33333/30303")
    env = make_env("BidirectionalWalker-v0", body, seed=7, goals_for_seed=lambda s: [20 + s, 45, 21, 49])
    obs, _ = env.reset()  # the first reset may omit its seed: the constructor's
    assert [g.x_goal for g in env.unwrapped.goals] == [27, 45, 21, 49]
    assert obs[-2] == pytest.approx(2.7)  # the observed goal x, in metres
    env.reset(seed=3)
    assert [g.x_goal for g in env.unwrapped.goals] == [23, 45, 21, 49]
    with pytest.raises(MorphcompError, match=r"needs reset\(seed=\.\.\.\) for every episode"):
        env.reset()
    env.close()
