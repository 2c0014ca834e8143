"""morphcomp.codesign: the spec, the search (descriptors, archive, MAP-Elites, EvoGym's GA, random)
against values by hand and a synthetic fitness, and real co-designs on the fast backend: one that
runs through (with its retrained elite re-evaluated in EvoGym, and its report), and one SIGKILLed
mid-generation and resumed, which must give the same archive."""

from __future__ import annotations

import json
import math
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from morphcomp.bodies.metrics import normalized_matrix
from morphcomp.codesign.driver import generations_needed, run_codesign
from morphcomp.codesign.search import (
    SEARCHES,
    Child,
    Descriptors,
    GeneticSearch,
    ScoringArchive,
    survivor_count,
)
from morphcomp.codesign.spec import ALGORITHMS, CodesignSpec, SearchSettings
from morphcomp.commands.codesign import ALGORITHM_CHOICES
from morphcomp.sim.tasks import finish_line_return
from morphcomp.studies.spec import SpecError
from tests.cli_helpers import assert_one_line_error, morphcomp

REPO = Path(__file__).resolve().parents[1]

TINY = """
name = "codesign-tiny"
tasks = ["Walker-v0"]
controllers = [[8, 8]]
preset = "sane"
backend = "fast"
timesteps = 1024

[overrides]
learning_rate = 1e-3

[codesign]
algorithm = "map-elites"
evaluations = 6
batch_size = 3
composite_bins = 3
reference = 500
retrain_top_k = 1
retrain_timesteps = 1024

[executor]
max_attempts = 1
"""


def _settings(**changes: object) -> SearchSettings:
    values = dict(evaluations=40, batch_size=8, composite_bins=3, reference=500, seed=3)
    values.update(changes)
    return SearchSettings(**values)  # type: ignore[arg-type]


def _synthetic_fitness(children: list[Child]) -> np.ndarray:
    """A fitness known without training: actuator voxels plus the size, NaN for a body with 4 (a
    child that failed)."""
    actuators = np.array([np.isin(c.grid, (3, 4)).sum() for c in children], dtype=float)
    fitness = actuators + 0.5 * np.array([c.size for c in children])
    fitness[actuators == 4] = math.nan
    return fitness


def _search(algorithm: str, settings: SearchSettings, n_sizes: int = 3) -> tuple[list, ScoringArchive]:
    settings = SearchSettings(**{**settings.__dict__, "algorithm": algorithm})
    archive = ScoringArchive(Descriptors(settings, n_sizes), grid=settings.grid, qd_score_offset=0.0)
    search = SEARCHES[algorithm](settings, n_sizes)
    asked = []
    generation = 0
    while search.remaining > 0:
        children = search.ask(generation, archive)
        fitness = _synthetic_fitness(children)
        archive.tell(children, fitness, np.arange(search.evaluated, search.evaluated + len(children)))
        search.tell(children, fitness)
        asked.append([(c.grid.tobytes(), c.size) for c in children])
        generation += 1
    return asked, archive


# --- the spec -------------------------------------------------------------------------------------


def test_the_clis_algorithm_choices_are_the_specs() -> None:
    assert ALGORITHM_CHOICES == ALGORITHMS


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"codesign": None}, 'section "codesign" is required'),
        ({"codesign": {"evaluations": 4, "colour": 1}}, "unknown field(s) ['colour']"),
        ({"codesign": {"evaluations": 4, "algorithm": "cma"}}, 'field "codesign.algorithm" must be one of'),
        ({"codesign": {"evaluations": 2, "batch_size": 3}}, "is less than one generation"),
        ({"codesign": {"evaluations": 4, "mutation_rate": 0}}, 'field "codesign.mutation_rate" must be a number in (0, 1]'),
        ({"codesign": {"evaluations": 10**9}}, "over the limit"),
        ({"backend": "evogym"}, 'field "backend" must be "fast": a generation trains'),
        ({"tasks": ["Walker-v0", "ObstacleTraverser-v1"]}, "a co-design searches one task"),
        ({"bodies": {"source": "map_elites"}}, 'has no "bodies" section'),
    ],
)  # fmt: skip
def test_bad_specs_are_one_line_naming_the_field(change: dict, message: str) -> None:
    import tomllib

    data = tomllib.loads(TINY)
    for key, value in change.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    with pytest.raises(SpecError) as err:
        CodesignSpec.from_dict(data)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_the_demo_spec_is_valid_and_maps_the_tradeoff_plane() -> None:
    spec = CodesignSpec.load(REPO / "studies" / "codesign-demo.toml")
    assert (spec.task, spec.search.algorithm, spec.search.descriptors) == (
        "Walker-v0",
        "map-elites",
        "tradeoff",
    )
    assert len(spec.sizes) == 3 and spec.study.outcomes.transfer
    assert spec.search.evaluations * spec.study.timesteps < 1_000_000  # a demo's budget


def test_a_bad_spec_file_is_one_line_from_the_cli(tmp_path: Path) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text(TINY.replace("evaluations = 6", "evaluations = -1"))
    result = morphcomp("codesign", str(spec), "--out", str(tmp_path / "out"))
    assert_one_line_error(result, 'field "codesign.evaluations" must be an integer of at least 1')


# --- the search -----------------------------------------------------------------------------------


def test_tradeoff_cells_are_composite_quantile_bins_and_the_size() -> None:
    settings = _settings()
    descriptors = Descriptors(settings, n_sizes=5)
    assert descriptors.dims == (3, 5)
    grids = np.array([[[3] * 5] * 5, [[0, 0, 3, 0, 0]] + [[0, 0, 1, 0, 0]] * 4], dtype=np.int8)
    composite = normalized_matrix(grids).mean(axis=1)
    expected = [int(np.searchsorted(descriptors.composite_edges, c, side="right")) for c in composite]
    cells = descriptors.cells([Child(grid=grids[0], size=4), Child(grid=grids[1], size=0)])
    assert cells.tolist() == [[expected[0], 4], [expected[1], 0]]
    assert Descriptors(_settings(descriptors="paper"), n_sizes=2).dims == (3, 3, 3, 3, 2)


def test_a_child_replaces_its_cells_elite_only_if_fitter() -> None:
    settings = _settings()
    archive = ScoringArchive(Descriptors(settings, 2), grid=(5, 5), qd_score_offset=0.0)
    body = np.full((5, 5), 3, dtype=np.int8)
    same_cell = [Child(grid=body, size=1)] * 3
    archive.tell(same_cell[:1], np.array([1.0]), np.array([0]))
    archive.tell(same_cell[1:2], np.array([0.5]), np.array([1]))  # worse: kept out
    assert [(e[1], e[2]) for e in archive.elites()] == [(0, 1.0)]
    archive.tell(same_cell[2:], np.array([2.0]), np.array([2]))  # better: replaces
    archive.tell([Child(grid=body, size=0)], np.array([math.nan]), np.array([3]))  # failed: never added
    assert [(e[1], e[2]) for e in archive.elites()] == [(2, 2.0)]
    coverage, qd_score, best = archive.stats()
    assert (coverage, qd_score, best) == (pytest.approx(1 / 6), pytest.approx(2.0), 2.0)


def test_evogym_ga_survivors_fall_from_60_percent_and_never_below_2() -> None:
    settings = _settings(evaluations=100, batch_size=10)
    # ceil(10 · (1 − e/100) · 0.6): e = 0 → 6, 10 → ceil(5.4) = 6, 50 → 3, 80 → ceil(1.2) = 2, 95 → 2.
    assert [survivor_count(settings, e) for e in (0, 10, 50, 80, 95)] == [6, 6, 3, 2, 2]
    # Generation 0 trains 10, then each trains 10 − survivors until 100: 10, 4, 4, 5, 5, ...
    spec = CodesignSpec.from_dict(
        {
            **__import__("tomllib").loads(TINY),
            "codesign": {"algorithm": "ga", "evaluations": 100, "batch_size": 10},
        }
    )
    evaluated, generations = 10, 1
    while evaluated < 100:
        evaluated += min(10 - survivor_count(spec.search, evaluated), 100 - evaluated)
        generations += 1
    assert generations_needed(spec) == generations
    with pytest.raises(Exception, match="batch_size must be 3 or more"):
        GeneticSearch(_settings(batch_size=2), 3)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_search_is_deterministic_spends_its_budget_and_keeps_bodies_valid(algorithm: str) -> None:
    from morphcomp.bodies.variation import is_valid

    first, archive = _search(algorithm, _settings())
    second, again = _search(algorithm, _settings())
    assert first == second and [e[:3] for e in archive.elites()] == [e[:3] for e in again.elites()]
    assert sum(len(g) for g in first) == 40
    grids = np.stack([np.frombuffer(g, dtype=np.int8).reshape(5, 5) for gen in first for g, _ in gen])
    assert is_valid(grids).all()
    other, _ = _search(algorithm, _settings(seed=4))
    assert other != first


def test_map_elites_children_are_mutants_of_elites_one_size_step_away() -> None:
    settings = _settings(size_mutation=1.0)
    archive = ScoringArchive(Descriptors(settings, 3), grid=(5, 5), qd_score_offset=0.0)
    search = SEARCHES["map-elites"](settings, 3)
    parents = search.ask(0, archive)
    fitness = _synthetic_fitness(parents)
    archive.tell(parents, fitness, np.arange(len(parents)))
    search.tell(parents, fitness)
    elites = {(e[3].grid.tobytes(), e[3].size) for e in archive.elites()}
    for child in search.ask(1, archive):
        # Its body differs from some elite's by a mutation and its size by exactly one level.
        assert any(
            abs(child.size - size) == 1 and (np.frombuffer(grid, np.int8).reshape(5, 5) != child.grid).any()
            for grid, size in elites
        )


# --- real co-designs --------------------------------------------------------------------------------


def _archive_rows(folder: Path) -> tuple[list, list, list]:
    with sqlite3.connect(folder / "study.sqlite") as db:
        generations = db.execute(
            "SELECT generation, evaluations, env_steps, coverage, qd_score, best FROM codesign_generations ORDER BY 1"
        ).fetchall()
        archive = db.execute(
            "SELECT generation, cell, child, fitness FROM codesign_archive ORDER BY 1, 2"
        ).fetchall()
        children = db.execute(
            "SELECT child, generation, run_key, size FROM codesign_children ORDER BY 1"
        ).fetchall()
    return generations, archive, children


@pytest.fixture(scope="module")
def through(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny co-design run through in one go, its retrained elite re-evaluated in EvoGym."""
    root = tmp_path_factory.mktemp("codesign")
    spec = root / "tiny.toml"
    spec.write_text(TINY + "\n[outcomes]\ntransfer = true\n")
    result = run_codesign(CodesignSpec.load(spec), spec.read_text(), root / "through", progress=False)
    assert len(result.generations) == 2 and len(result.retrained) == 1
    return spec, root / "through"


def test_a_codesign_runs_through_stores_its_archive_and_retrains_its_best_elite(through) -> None:
    _, folder = through
    generations, archive, children = _archive_rows(folder)
    assert [g[:3] for g in generations] == [(0, 3, 3 * 1024), (1, 6, 6 * 1024)]
    assert [c[0] for c in children] == list(range(6)) and {c[1] for c in children} == {0, 1}
    with sqlite3.connect(folder / "study.sqlite") as db:
        fitness = dict(db.execute("SELECT run_key, fitness FROM results").fetchall())
        retrained = db.execute("SELECT child, run_key FROM codesign_retrained").fetchall()
        transfer = db.execute("SELECT run_key, status, values_json FROM outcomes").fetchall()
    # Each stored elite is its child's trained fitness, and the best of the children in its cell.
    run_of = {c[0]: c[2] for c in children}
    last = [row for row in archive if row[0] == 1]
    for _, _, child, value in last:
        assert value == fitness[run_of[child]]
    assert generations[-1][5] == max(value for *_, value in last)
    # The retrained elite is the best, trained again at its own budget and re-evaluated in EvoGym.
    best_child = max(last, key=lambda row: row[3])[2]
    assert retrained[0][0] == best_child and retrained[0][1] != run_of[best_child]
    assert [(key, status) for key, status, _ in transfer] == [(retrained[0][1], "done")]
    assert math.isfinite(json.loads(transfer[0][2])["evogym_fitness"])


def test_a_finished_codesign_run_again_trains_nothing_and_gives_the_same_archive(through) -> None:
    spec, folder = through
    before = _archive_rows(folder)
    run_codesign(CodesignSpec.load(spec), spec.read_text(), folder, progress=False)
    assert _archive_rows(folder) == before


def test_the_codesign_report_draws_the_archive_it_stores(through) -> None:
    from morphcomp.report.codesign import _heatmap, codesign_frames, frontier, write_codesign_report

    _, folder = through
    page = write_codesign_report(folder, render_gifs=False)
    text = page.with_suffix(".md").read_text()
    assert "## The archive" in text and "Retrained at 1,024 steps" in text
    for name in ("heatmap.png", "curves.png"):
        assert (folder / "report" / "figures" / name).stat().st_size > 5_000
    frames = codesign_frames(folder)
    grid, *_ = _heatmap(frames)
    for cell, value in zip(frames["elites"]["cell"], frames["elites"]["fitness"], strict=True):
        assert grid[cell[0], cell[-1]] == value
    assert np.isnan(grid).sum() == grid.size - len(frames["elites"])
    table = frontier(frames["elites"], quantiles=(0.0,))
    by_bin = frames["elites"].groupby(frames["elites"]["cell"].map(lambda c: c[0]))["log2_flops"].min()
    assert table.set_index("composite_bin")["log2_flops"].to_dict() == by_bin.to_dict()
    with sqlite3.connect(folder / "study.sqlite") as db:
        children = db.execute(
            "SELECT r.fitness, b.grid_json FROM codesign_children JOIN results r USING (run_key) "
            "JOIN runs USING (run_key) JOIN bodies b USING (body_key)"
        ).fetchall()
    finished = sum(f >= finish_line_return("Walker-v0", np.array(json.loads(g))) for f, g in children)
    assert f"{finished} of {len(children)} children reached Walker-v0's finish line" in text


def test_a_codesign_killed_mid_generation_resumes_to_the_same_archive(through, tmp_path: Path) -> None:
    spec, folder = through
    plain = tmp_path / "tiny.toml"
    plain.write_text(spec.read_text())
    killed_dir = tmp_path / "killed"
    argv = [str(plain), "--out", str(killed_dir), "--no-progress", "--no-report"]
    child = subprocess.run(
        [sys.executable, "-c", "import sys; from tests.study_workers import codesign_dying_after_done_runs as "
         "run; run(sys.argv[1:])", *argv],
        cwd=REPO, capture_output=True, text=True, env={**__import__("os").environ, "MORPHCOMP_TEST_KILL_AFTER": "4"},
    )  # fmt: skip
    assert child.returncode == -signal.SIGKILL, child.stderr
    generations, _, children = _archive_rows(killed_dir)
    assert [g[0] for g in generations] == [0] and {c[1] for c in children} == {0, 1}
    resumed = morphcomp("codesign", *argv)
    assert resumed.returncode == 0, resumed.stderr
    assert _archive_rows(killed_dir) == _archive_rows(folder)
