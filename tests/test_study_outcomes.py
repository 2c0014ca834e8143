"""Outcomes in a study: the spec's [outcomes] table, the store's outcomes table, the outcome stage
resuming after SIGKILL, the exported columns, and the analysis and report of outcome columns."""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from morphcomp.analysis.regression import analyze, pareto_front
from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import compute_metrics
from morphcomp.cli import main
from morphcomp.dataset.rows import dataset_columns
from morphcomp.dataset.validated import prepare_dataset
from morphcomp.evaluation.measures import ENERGY_COLUMNS
from morphcomp.evaluation.outcomes import energy_outcomes, robustness_columns
from morphcomp.report.inputs import ReportInputs
from morphcomp.report.writer import write_report
from morphcomp.studies.driver import make_executor, training_executor
from morphcomp.studies.outcome_stage import RUNS_PER_BATCHED_JOB, run_outcome_stage
from morphcomp.studies.spec import ExecutorSpec, OutcomesSpec, SpecError, StudySpec
from morphcomp.studies.store import StudyStore
from morphcomp.studies.workers import GroupOutcome, OutcomeJob, OutcomeResults, compute_outcomes
from morphcomp.training.backends import get_backend
from morphcomp.training.run_folder import pack_run_dir
from tests.analysis_helpers import synthetic_study
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.conftest import tiny_spec
from tests.run_folders import study_fingerprints

ROOT = Path(__file__).resolve().parents[1]
SPEC = tiny_spec(
    name="outcomes",
    extra="""
[outcomes]
energy = true
robustness = true
transfer = true
episodes = 1
seed = 3
""",
)


def _spec_dict(**outcomes: object) -> dict:
    data = {"name": "s", "tasks": ["Walker-v0"], "controllers": [[8]], "preset": "sane",
            "bodies": {"source": "map_elites"}}  # fmt: skip
    if outcomes:
        data["outcomes"] = outcomes
    return data


# --- the spec ----------------------------------------------------------------------------------


def test_outcomes_in_the_spec_and_its_identity() -> None:
    plain = StudySpec.from_dict(_spec_dict())
    assert plain.outcomes.groups == () and "outcomes" not in plain.identity()  # the old hash stays
    both = StudySpec.from_dict(_spec_dict(energy=True, robustness=True, episodes=4, seed=9))
    assert both.outcomes.groups == ("energy", "robustness")
    assert both.identity()["outcomes"] == {"energy": True, "robustness": True, "episodes": 4, "seed": 9}
    assert both.spec_hash != plain.spec_hash
    assert StudySpec.from_dict(_spec_dict(energy=True)).outcomes.groups == ("energy",)
    moved = StudySpec.from_dict(_spec_dict(transfer=True))
    assert moved.outcomes.groups == ("transfer",)
    assert moved.identity()["outcomes"] == {"energy": False, "robustness": False, "transfer": True}


@pytest.mark.parametrize(
    ("outcomes", "needle"),
    [
        ({"energy": "yes"}, 'field "outcomes.energy" must be true or false'),
        ({"energy": True, "episodes": 3}, 'field "outcomes.episodes" sets the robustness outcomes'),
        ({"robustness": True, "episodes": 0}, 'field "outcomes.episodes" must be a positive integer'),
        ({"robustness": True, "seed": 2**32}, 'field "outcomes.seed" must be an integer in 0..2**32-1'),
        ({"work": True}, "section \"outcomes\": unknown field(s) ['work']"),
    ],
)
def test_bad_outcomes_tables_are_one_line(outcomes, needle) -> None:
    with pytest.raises(SpecError) as caught:
        StudySpec.from_dict(_spec_dict(**outcomes))
    assert needle in str(caught.value) and "\n" not in str(caught.value)


def test_an_outcomes_value_that_is_not_a_table_is_one_line(tmp_path) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text('name = "s"\ntasks = ["Walker-v0"]\ncontrollers = [[8]]\noutcomes = 1\n'
                    '[bodies]\nsource = "map_elites"\n')  # fmt: skip
    assert_one_line_error(
        morphcomp("study", "run", str(spec), "--out", str(tmp_path / "o")), 'section "outcomes"'
    )


# --- the store ---------------------------------------------------------------------------------


def _store_with_done_runs(study: Path, keys: list[str]) -> StudyStore:
    store = StudyStore(study, create=True)
    body = Body.from_text("34")
    store.add_bodies([(body.key, body.text, body.grid.tolist(), None, compute_metrics(body).to_json())])
    store.add_runs((key, body.key, "Walker-v0", "ppo", "8", seed) for seed, key in enumerate(keys))
    result = {"status": "done", "fitness": 1.0, "final_return": 1.0, "obs_dim": 1, "act_dim": 1, "flops": 2,
              "log2_flops": 1.0, "timesteps": 1, "wall_time_s": 1.0, "env_steps_per_s": 1.0,
              "unstable_count": 0, "evals": []}  # fmt: skip
    folder = study.parent / "folder"
    folder.mkdir(exist_ok=True)
    (folder / "run.json").write_text("{}")
    for key in keys:
        store.complete_run(key, result, pack_run_dir(folder))
    return store


def test_the_store_computes_each_outcome_once_and_retries_a_failed_one(tmp_path) -> None:
    with _store_with_done_runs(tmp_path / "s", ["a", "b"]) as store:
        groups = ("energy", "robustness")
        assert store.outcomes_to_compute(groups, 2) == [("a", "energy"), ("a", "robustness"),
                                                       ("b", "energy"), ("b", "robustness")]  # fmt: skip
        store.record_outcome(
            "a", "energy", values={"effort": 2.5, "work": math.nan}, error=None, wall_time_s=1.0
        )
        store.record_outcome("a", "robustness", values=None, error="Boom: x at y.py:1", wall_time_s=None)
        assert store.outcomes_to_compute(groups, 2) == [
            ("a", "robustness"),
            ("b", "energy"),
            ("b", "robustness"),
        ]
        store.record_outcome("a", "robustness", values=None, error="Boom: x at y.py:1", wall_time_s=None)
        assert ("a", "robustness") not in store.outcomes_to_compute(groups, 2)  # out of attempts
        rows = {(r["run_key"], r["outcome_group"]): r for r in store.outcome_rows()}
        assert rows["a", "robustness"]["attempts"] == 2 and rows["a", "energy"]["attempts"] == 1
        assert json.loads(rows["a", "energy"]["values_json"]) == {"effort": 2.5, "work": None}  # strict JSON
    frame = pd.read_csv(_export(tmp_path / "s", tmp_path / "data.csv"))
    assert list(frame.columns) == dataset_columns(["effort", "work", "energy_error", "robustness_error"])
    a, b = frame.iloc[0], frame.iloc[1]
    assert a["effort"] == 2.5 and math.isnan(a["work"]) and a["robustness_error"] == "Boom: x at y.py:1"
    assert math.isnan(b["effort"])  # b has no outcomes yet


@pytest.mark.parametrize(("batched", "sizes"), [(True, [4, 4, 2]), (False, [1] * 10)])
def test_the_outcome_stage_splits_a_batch_into_jobs_of_a_few_runs(tmp_path, batched, sizes) -> None:
    # Ten done runs of one task and controller (one training batch): a batched backend's stage
    # sends them in jobs of up to RUNS_PER_BATCHED_JOB, so that a kill loses at most that many
    # runs' outcomes and the workers share the batch; each run once, in run order.
    keys = [f"r{i}" for i in range(10)]
    jobs: list[OutcomeJob] = []
    progress: list[tuple[int, int]] = []

    def schedule(tasks, *, on_start, on_outcome) -> None:
        for job in tasks:
            on_start(job)
            jobs.append(job)
            on_outcome(OutcomeResults(tuple(
                GroupOutcome(run.run_key, group, {"evogym_fitness": 1.0}, None, 0.5)
                for run in job.runs for group in run.groups
            )))  # fmt: skip

    with _store_with_done_runs(tmp_path / "s", keys) as store:
        run_outcome_stage(
            store,
            OutcomesSpec(transfer=True),
            schedule=schedule,
            max_attempts=1,
            batched=batched,
            on_progress=lambda done, total: progress.append((done, total)),
        )
        assert [len(job.runs) for job in jobs] == sizes and max(sizes) <= RUNS_PER_BATCHED_JOB
        assert [run.run_key for job in jobs for run in job.runs] == keys
        assert all(run.groups == ("transfer",) for job in jobs for run in job.runs)
        assert store.outcomes_to_compute(("transfer",), 1) == []  # every job's groups committed
    # The bar's count: none refused as the stage starts, then each job's groups.
    assert progress == [(0, 10), *[(sum(sizes[: i + 1]), 10) for i in range(len(sizes))]]


def test_training_runs_one_fast_batch_at_a_time_and_the_outcome_stage_one_job_per_core() -> None:
    fast, evogym = get_backend("fast"), get_backend("evogym")
    assert training_executor(ExecutorSpec(), fast).workers == 1  # a fast batch uses every core
    assert training_executor(ExecutorSpec(), evogym).workers is None  # one run per core
    assert training_executor(ExecutorSpec(workers=3), fast).workers == 3  # the spec's own wins
    assert training_executor(ExecutorSpec(kind="ray"), fast).workers is None
    # The outcome stage gets the spec's executor, whose LocalExecutor has a worker per core.
    assert make_executor(ExecutorSpec(), compute_outcomes).workers == os.cpu_count()


def test_a_store_older_than_the_outcomes_table_reads_and_gains_it(tmp_path) -> None:
    _store_with_done_runs(tmp_path / "s", ["a"]).close()
    with sqlite3.connect(tmp_path / "s" / "study.sqlite") as db:
        db.execute("DROP TABLE outcomes")
    with StudyStore(tmp_path / "s") as reader:
        assert reader.outcome_rows() == []
    assert list(pd.read_csv(_export(tmp_path / "s", tmp_path / "d.csv")).columns) == dataset_columns()
    with StudyStore(tmp_path / "s", create=True) as store:
        assert store.outcomes_to_compute(("energy",), 1) == [("a", "energy")]


def _export(study: Path, out: Path) -> Path:
    result = morphcomp("study", "export", str(study), "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


# --- the outcome stage, killed and resumed -----------------------------------------------------


def _outcome_rows(study: Path) -> dict[tuple[str, str], tuple]:
    with sqlite3.connect(study / "study.sqlite") as db:
        rows = db.execute(
            "SELECT run_key, outcome_group, status, attempts, computed_at, values_json FROM outcomes"
        ).fetchall()
    return {(key, group): tuple(rest) for key, group, *rest in rows}


def _done_runs(study: Path) -> dict[str, tuple[int, float]]:
    with sqlite3.connect(study / "study.sqlite") as db:
        rows = db.execute("SELECT run_key, attempts, finished_at FROM runs WHERE status = 'done'").fetchall()
    return {key: (attempts, finished) for key, attempts, finished in rows}


def _same(stored: dict, computed: dict) -> bool:
    """The stored columns (NaN as null) are the computed ones, bit for bit."""
    return stored.keys() == computed.keys() and all(
        (stored[k] is None and isinstance(v, float) and math.isnan(v)) or stored[k] == v
        for k, v in computed.items()
    )


@pytest.mark.slow
def test_a_study_killed_in_its_outcome_stage_resumes_with_nothing_recomputed_or_lost(
    tmp_path, capsys
) -> None:
    # One small run: the kill comes after its energy group commits and before its robustness
    # group (computed in the same worker) does.
    (tmp_path / "bodies").mkdir()
    Body.from_text("34").save(tmp_path / "bodies" / "b.json")
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    study = tmp_path / "study"
    killed = subprocess.run(
        [sys.executable, "-c", "import sys; from tests.study_workers import study_run_dying_after_the_first_outcome as "
         "run; run(sys.argv[1:])", str(spec), "--out", str(study), "--no-progress"],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    trained, folders = _done_runs(study), study_fingerprints(study)
    (run_key,) = trained  # the kill came in the outcome stage, after training
    before = _outcome_rows(study)
    assert list(before) == [(run_key, "energy")] and before[run_key, "energy"][:2] == ("done", 1)

    result = morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress")
    assert result.returncode == 0, result.stderr
    after = _outcome_rows(study)
    assert {key: after[key] for key in before} == before  # the committed group was not computed again
    assert sorted(after) == [(run_key, "energy"), (run_key, "robustness"), (run_key, "transfer")]
    assert all(row[:2] == ("done", 1) for row in after.values())  # each computed once, none failed
    assert _done_runs(study) == trained and study_fingerprints(study) == folders  # no run trained again

    # Nothing lost: the group committed before the kill is what the outcome function gives on the
    # committed folder, bit for bit; and every group measured the episodes of its run's fitness.
    assert _same(
        json.loads(after[run_key, "energy"][-1]), energy_outcomes(study / "runs" / run_key).to_dict()
    )
    frame = pd.read_csv(_export(study, tmp_path / "data.csv"))
    outcome_columns = [*ENERGY_COLUMNS, "energy_error", *robustness_columns(), "robustness_error",
                       "evogym_fitness", "transfer_ratio", "evogym_own_goals_fitness", "transfer_own_goals_ratio",
                       "transfer_episodes", "transfer_error"]  # fmt: skip
    assert list(frame.columns) == dataset_columns(outcome_columns)
    # In EvoGym both groups replay the fitness episodes exactly (docs/outcomes.md).
    assert (frame["energy_return"] == frame["fitness"]).all()
    assert (frame["robustness_baseline"] == frame["fitness"]).all()
    assert (frame["evogym_fitness"] == frame["fitness"]).all()
    assert frame["robustness_action_0.1_mean"].notna().all() and frame["robustness_push"].isna().all()
    capsys.readouterr()
    assert main(["analyze", str(study), "--outcome", "effort"]) == 0
    assert "Regression per task (OLS): effort ~ composite + log2_flops" in capsys.readouterr().out


@pytest.mark.slow
def test_outcomes_only_computes_the_done_runs_outcomes_and_trains_nothing(tmp_path) -> None:
    # Two bodies, two runs: the driver dies once the first is done, before the outcome stage.
    (tmp_path / "bodies").mkdir()
    for name, text in (("a", "34"), ("b", "333/303")):
        Body.from_text(text).save(tmp_path / "bodies" / f"{name}.json")
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.split("[outcomes]")[0] + "[outcomes]\ntransfer = true\n")
    study = tmp_path / "study"
    killed = subprocess.run(
        [sys.executable, "-c", "import sys; from tests.study_workers import study_run_dying_after_the_first_done_run as "
         "run; run(sys.argv[1:])", str(spec), "--out", str(study), "--no-progress"],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    (first,) = trained = _done_runs(study)
    folders = study_fingerprints(study)
    assert _outcome_rows(study) == {}

    only = morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress", "--outcomes-only")
    assert only.returncode == 0, only.stderr
    assert "1 done, 0 failed, 1 not run" in only.stdout
    assert _done_runs(study) == trained and study_fingerprints(study) == folders  # nothing trained
    outcomes = _outcome_rows(study)
    assert list(outcomes) == [(first, "transfer")] and outcomes[first, "transfer"][:2] == ("done", 1)

    # The study then trains the other run, and computes only that run's outcome.
    rest = morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress")
    assert rest.returncode == 0, rest.stderr
    after = _outcome_rows(study)
    assert len(_done_runs(study)) == 2 and len(after) == 2
    assert after[first, "transfer"] == outcomes[first, "transfer"]  # not computed again


# --- analysis and report of outcome columns ----------------------------------------------------


def test_the_pareto_front_of_a_hand_made_example() -> None:
    # (cost, fitness): A is cheapest; B is fitter at more cost; C costs more than B for less fitness
    # (dominated by B); D ties B exactly (both stay); E is fittest; F has no cost; G is beaten by A.
    frame = pd.DataFrame(
        {
            "name": ["A", "B", "C", "D", "E", "F", "G"],
            "cost": [1.0, 2.0, 3.0, 2.0, 5.0, np.nan, 1.5],
            "fitness": [0.5, 2.0, 1.5, 2.0, 3.0, 9.0, 0.5],
        }
    )
    front = pareto_front(frame, cost="cost")
    assert list(front["name"]) == ["A", "B", "D", "E"]
    assert pareto_front(frame.iloc[[2, 6]], cost="cost")["name"].tolist() == ["G", "C"]


def _with_outcomes(runs: pd.DataFrame) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    runs = runs.copy()
    runs["effort"] = rng.uniform(100, 200, len(runs))
    runs["cost_of_transport"] = np.where(np.arange(len(runs)) % 5 == 0, np.nan, rng.uniform(1, 3, len(runs)))
    runs["cost_of_transport_reason"] = np.where(
        runs["cost_of_transport"].isna(), "the robot did not move forward", ""
    )
    runs["control_energy"] = runs["flops"] * 500
    runs["robustness_action_0.1"] = rng.uniform(0.5, 1.0, len(runs))
    runs["robustness_action_0.1_mean"] = runs["robustness_action_0.1"] * runs["fitness"]
    runs["robustness_push"] = np.nan
    return runs


def _analyze(capsys, *args: str) -> tuple[int, str, str]:
    """``morphcomp analyze ARGS`` in this process: (exit status, stdout, stderr)."""
    capsys.readouterr()
    status = main(["analyze", *args])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_analyze_fits_any_outcome_and_drops_its_nan_rows(tmp_path, capsys) -> None:
    runs, _ = synthetic_study()
    data = tmp_path / "data.csv"
    _with_outcomes(runs).to_csv(data, index=False)
    status, out, err = _analyze(capsys, str(data), "--outcome", "cost_of_transport")
    assert status == 0, err
    dropped = len(runs[::5])
    assert (f"note: cost_of_transport: dropped {dropped} of {len(runs)} rows where it is undefined (NaN), "
            "most often because the robot did not move forward") in out  # fmt: skip
    assert "cost_of_transport ~ composite + log2_flops" in out and "  paper" not in out
    dataset = prepare_dataset(_with_outcomes(runs), source="t")
    fit = analyze(dataset, outcome="robustness_action_0.1").regression["Walker-v0"]
    assert fit.response == "robustness_action_0.1" and fit.n == (runs["task"] == "Walker-v0").sum()
    status, _, err = _analyze(capsys, str(data), "--outcome", "work")
    assert status == 2 and len(err.strip().splitlines()) == 1
    assert "unknown outcome 'work' (a study computes it with [outcomes] energy = true in its spec)" in err
    assert "fitness, final_return, effort, cost_of_transport, control_energy, robustness_action_0.1," in err
    status, _, err = _analyze(capsys, str(data), "--outcome", "robustness_push")
    assert status == 2 and "no run has a value of 'robustness_push' (every one is NaN)" in err


def test_the_report_shows_the_pareto_fronts_and_robustness(tmp_path) -> None:
    runs, _ = synthetic_study()
    runs = runs[runs["task"] == "Walker-v0"]
    with_outcomes = ReportInputs(dataset=prepare_dataset(_with_outcomes(runs), source="t"), title="t")
    files = write_report(with_outcomes, tmp_path / "with", render_gifs=False)
    markdown = files.markdown.read_text()
    assert "## Outcomes beyond fitness: cost and robustness" in markdown
    assert (tmp_path / "with" / "figures" / "pareto-Walker-v0.png").is_file()
    assert (tmp_path / "with" / "figures" / "robustness-Walker-v0.png").is_file()
    front = pareto_front(with_outcomes.dataset.task_frame("Walker-v0"), cost="cost_of_transport")
    assert len(front) >= 2
    for _, run in front.iterrows():  # the front's table, row by row, from the lowest cost up
        row = (
            f"| {run['body']} | {run['controller']} | {run['fitness']:.4g} | {run['cost_of_transport']:.4g} |"
        )
        assert row in markdown
