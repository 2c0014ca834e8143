"""Fitness on held-out episodes: the selected policy is scored on seeds that did not select it.

On BidirectionalWalker-v0 a reset seed fixes the goal sequence, so a policy selected and scored on
the same seed is scored on goals it was picked for. These tests train real runs (both backends) on
that task and check that the fitness comes from other seeds, other goals, and that it is what an
episode loop written apart from morphcomp's evaluation code gets on those seeds.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation import evaluate_run
from morphcomp.studies.spec import StudySpec, plan_runs
from morphcomp.training import train
from morphcomp.training.backends import get_backend
from morphcomp.training.fast import train_fast
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.presets import GOAL_TASK_EPISODES, for_task, resolve_config
from morphcomp.training.run_folder import BatchRun, fitness_episodes, load_run, selection_episodes
from tests.conftest import tiny_spec
from tests.run_folders import episode_by_hand

pytestmark = pytest.mark.slow

GOALS = "BidirectionalWalker-v0"
BODY = "33333/30303/30303"
# Two of each keep the test short; the defaults (10 each on this task) are checked apart.
EPISODES = {"eval_episodes": 2, "heldout_episodes": 2, "eval_interval": 128}


def _seeds(first_and_count: tuple[int, int]) -> set[int]:
    first, count = first_and_count
    return set(range(first, first + count))


@pytest.fixture(scope="module")
def fast_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fast") / "run"
    train_fast(runs=[BatchRun(body=Body.from_text(BODY), seed=3, out_dir=out)], task=GOALS, preset="sane",
               hidden=(8, 8), timesteps=256, overrides=EPISODES, progress=False)  # fmt: skip
    return out


def test_a_goal_task_fitness_uses_seeds_disjoint_from_its_selection(fast_run) -> None:
    run = load_run(fast_run)
    selection, held_out = _seeds(selection_episodes(run)), _seeds(fitness_episodes(run))
    assert run["fitness_protocol"] == "held-out"
    assert selection == {3 + 1_000_000, 3 + 1_000_001}
    assert held_out == {3 + 2_000_000, 3 + 2_000_001}
    # ... and those seeds are other goals, not the same goals under other names.
    goals = get_backend("fast").goal_sequence
    assert {tuple(goals(GOALS, s)) for s in selection}.isdisjoint({tuple(goals(GOALS, s)) for s in held_out})


def test_a_fast_run_fitness_is_its_best_policy_on_the_held_out_episodes(fast_run) -> None:
    run = load_run(fast_run)
    best_eval = max(mean for _, mean in run["evals"])
    assert run["best_eval_return"] == best_eval
    policy = PortablePolicy.load(fast_run / "policy_best.npz")
    first, count = fitness_episodes(run)
    by_hand = [episode_by_hand(policy, first + k, "fast", task=GOALS, body=BODY)[0] for k in range(count)]
    assert run["heldout_returns"] == by_hand
    assert run["fitness"] == np.mean(by_hand)
    # morphcomp evaluate reproduces the fitness exactly, on the held-out seeds.
    assert evaluate_run(fast_run) == by_hand
    # The final policy's recorded return is the last evaluation's, on the selection seeds.
    assert np.mean(evaluate_run(fast_run, which="final")) == run["final_return"]


def test_an_evogym_run_fitness_is_its_best_policy_on_the_held_out_episodes(tmp_path) -> None:
    out = tmp_path / "run"
    result = train(body=Body.from_text(BODY), task=GOALS, out_dir=out, preset="sane", hidden=(8, 8),
                   timesteps=256, overrides=EPISODES, progress=False)  # fmt: skip
    run = load_run(out)
    assert _seeds(selection_episodes(run)).isdisjoint(_seeds(fitness_episodes(run)))
    assert result.best_eval_return == max(mean for _, mean in result.evals)
    returns = evaluate_run(out)
    assert returns == result.heldout_returns
    assert result.fitness == np.mean(returns)


def test_best_eval_keeps_the_papers_protocol(tmp_path) -> None:
    out = tmp_path / "run"
    result = train_fast(runs=[BatchRun(body=Body.from_text(BODY), seed=0, out_dir=out)], task=GOALS,
                        preset="sane", hidden=(8, 8), timesteps=128,
                        overrides={"fitness_protocol": "best-eval"}, progress=False)[0]  # fmt: skip
    assert (result.fitness_protocol, result.heldout_seed, result.heldout_returns) == ("best-eval", None, [])
    assert result.settings["eval_episodes"] == 1  # the paper's one episode
    assert result.fitness == result.best_eval_return
    assert evaluate_run(out) == [result.fitness]


def test_each_task_gets_its_default_episodes() -> None:
    def episodes(task: str, **overrides) -> tuple:
        settings = for_task(resolve_config("ppo", "sane", overrides=overrides), task).settings
        return settings.fitness_protocol, settings.eval_episodes, settings.heldout_episodes

    assert episodes(GOALS) == ("held-out", GOAL_TASK_EPISODES, GOAL_TASK_EPISODES) == ("held-out", 10, 10)
    # Deterministic tasks: one episode plays everything there is.
    assert episodes("Walker-v0") == episodes("ObstacleTraverser-v1") == ("held-out", 1, 1)
    assert episodes(GOALS, fitness_protocol="best-eval") == ("best-eval", 1, None)
    assert episodes(GOALS, eval_episodes=3) == ("held-out", 3, 10)


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"fitness_protocol": "mine"}, "fitness_protocol must be one of held-out, best-eval"),
        ({"heldout_episodes": 0}, "heldout_episodes must be a whole number of at least 1"),
        ({"heldout_episodes": 10**6}, "MORPHCOMP_LIMIT_EPISODES"),
        ({"eval_episodes": 1.5}, "needs an integer"),
    ],
)
def test_bad_protocol_settings_are_one_line(overrides, needle) -> None:
    with pytest.raises(MorphcompError, match=needle):
        resolve_config("ppo", "sane", overrides=overrides)


def test_a_run_json_from_before_protocols_is_scored_on_its_evaluation_seeds() -> None:
    old = {"eval_seed": 1_000_000, "settings": {"eval_episodes": 1, "rescale_actions": True}}
    assert fitness_episodes(old) == selection_episodes(old) == (1_000_000, 1)


def _spec(folder: Path, **overrides) -> StudySpec:
    (folder / "bodies").mkdir(exist_ok=True)
    data = tomllib.loads(tiny_spec())
    data["overrides"].update(overrides)
    return StudySpec.from_dict(data, base_dir=folder)


def test_a_study_store_decides_its_runs_protocol(tmp_path) -> None:
    spec = _spec(tmp_path)
    bodies = [Body.from_text(BODY)]
    assert spec.fitness_protocol == "held-out"
    [legacy] = plan_runs(spec, bodies, fitness_protocol="best-eval")
    assert legacy.overrides["fitness_protocol"] == "best-eval"
    # A spec that names its protocol keeps it.
    named = _spec(tmp_path, fitness_protocol="best-eval")
    assert named.fitness_protocol == "best-eval"
    [run] = plan_runs(named, bodies, fitness_protocol="held-out")
    assert run.overrides["fitness_protocol"] == "best-eval"
