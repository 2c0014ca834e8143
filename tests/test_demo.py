"""``morphcomp demo``: its bundled specs, its input checks and its EvoGym summary (the demo itself
trains for minutes and is not run here)."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest

from morphcomp.commands.demo import DEMO_SPECS, best_run_lines, evogym_fitness
from morphcomp.study_spec import StudySpec
from tests.cli_helpers import assert_one_line_error, morphcomp


@pytest.mark.parametrize("backend", sorted(DEMO_SPECS))
def test_each_bundled_demo_trains_walker_on_its_backend_with_two_controller_sizes(backend: str) -> None:
    spec = StudySpec.load(DEMO_SPECS[backend])
    assert spec.backend == backend
    assert "Walker-v0" in spec.tasks
    assert len(spec.controllers) == 2
    assert spec.bodies.max_bodies is not None and spec.bodies.max_bodies >= 3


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


def test_a_run_folder_that_cannot_be_evaluated_gets_nan_and_a_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "runs" / "gone").mkdir(parents=True)
    (value,) = evogym_fitness(tmp_path, ["gone"])
    assert math.isnan(value)
    assert "demo: gone: no EvoGym fitness (" in capsys.readouterr().out
