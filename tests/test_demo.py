"""``morphcomp demo``: its bundled specs, its input checks and its EvoGym summary (the demo itself
trains for minutes and is not run here)."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest

from morphcomp.commands.demo import DEFAULT_DEMO, add_evogym_fitness, best_run_lines, bundled_demo
from morphcomp.studies.spec import StudySpec
from morphcomp.training.backends import BACKENDS, EVOGYM
from tests.cli_helpers import assert_one_line_error, morphcomp


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_each_backend_has_a_bundled_demo_that_trains_walker_with_two_controller_sizes(backend: str) -> None:
    spec = StudySpec.load(bundled_demo(backend))
    assert spec.backend == backend
    assert "Walker-v0" in spec.tasks
    assert len(spec.controllers) == 2
    assert spec.bodies.max_bodies is not None and spec.bodies.max_bodies >= 3
    # A fast run's fitness is the fast simulator's: the demo reports its EvoGym re-evaluation too.
    assert spec.outcomes.transfer == (backend != EVOGYM)


def test_the_default_demo_is_the_batched_backends() -> None:
    assert bundled_demo(None) == DEFAULT_DEMO
    assert BACKENDS[StudySpec.load(DEFAULT_DEMO).backend].batched


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--spec", "studies/demo.toml", "--backend", "evogym"], "not both"),
        (["--workers", "0"], "--workers must be a positive integer"),
        (["--spec", "no-such-spec.toml"], "no such spec file"),
    ],
)
def test_bad_demo_options_are_one_line_before_any_work(args: list[str], needle: str, tmp_path: Path) -> None:
    result = morphcomp("demo", *args, "--out", str(tmp_path / "study"), cwd=Path(__file__).parents[1])
    assert_one_line_error(result, needle)
    assert not (tmp_path / "study").exists()


def test_the_best_run_is_the_best_in_evogym_not_in_the_fast_simulator() -> None:
    frame = pd.DataFrame(
        {
            "task": ["Walker-v0"] * 3,
            "body": ["333", "444", "343"],
            "controller": ["16x16", "64x64", "64x64"],
            "seed": [0, 1, 0],
            "fitness": [3.0, 2.0, 1.0],
            "evogym_fitness": [0.5, 1.9, math.nan],
        }
    )
    (line,) = best_run_lines(frame, fast=True)
    assert line == "Walker-v0: best run in real EvoGym 1.900 (fast simulator 2.000): body 444, 64x64, seed 1"


def test_a_task_without_evogym_fitness_says_so() -> None:
    frame = pd.DataFrame(
        {"task": ["Walker-v0"], "body": ["333"], "controller": ["16x16"], "seed": [0], "fitness": [1.0]}
    )
    frame["evogym_fitness"] = math.nan
    assert best_run_lines(frame, fast=True) == ["Walker-v0: no run has an EvoGym fitness"]


def test_each_run_without_an_evogym_fitness_gets_a_line_with_its_reason() -> None:
    frame = pd.DataFrame(
        {
            "run_key": ["a", "b", "c"],
            "fitness": [1.0, 2.0, 3.0],
            "evogym_fitness": [0.9, math.nan, math.nan],
            "transfer_error": ["", "EvoGym diverged at step 12", math.nan],
        }
    )
    lines = add_evogym_fitness(frame, fast=True)
    assert lines == [
        "b: no EvoGym fitness (EvoGym diverged at step 12)",
        "c: no EvoGym fitness (its transfer outcome is not computed)",
    ]
    assert frame["evogym_fitness"].tolist()[0] == 0.9


def test_evogym_runs_keep_their_fitness_and_a_fast_spec_without_transfer_says_so() -> None:
    evogym = pd.DataFrame({"run_key": ["a"], "fitness": [1.5]})
    assert add_evogym_fitness(evogym, fast=False) == []
    assert evogym["evogym_fitness"].tolist() == [1.5]
    fast = pd.DataFrame({"run_key": ["a"], "fitness": [1.5]})
    assert add_evogym_fitness(fast, fast=True) == [
        "no run was re-evaluated in EvoGym: the spec has no [outcomes] transfer = true"
    ]
    assert math.isnan(fast["evogym_fitness"].iloc[0])
