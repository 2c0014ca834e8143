"""MAP-Elites: binning, EvoGym's sampling distribution, mutation, first-K cells, determinism, files."""

from __future__ import annotations

import dataclasses
import json
import random

import numpy as np
import pytest
from evogym.utils import is_connected as evogym_is_connected
from evogym.utils import sample_robot
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from morphcomp.bodies.body import Body, InvalidBodyError, validate_grid
from morphcomp.bodies.map_elites import (
    Archive,
    MapElitesConfig,
    _streams,
    bin_index,
    compute_edges,
    run_map_elites,
)
from morphcomp.bodies.metrics import METRIC_NAMES, compute_metrics
from morphcomp.bodies.variation import SAMPLE_PD, is_connected, is_valid, mutate, sample_bodies
from morphcomp.errors import MorphcompError

SMALL = {"generations": 40, "reference": 2000}


def count_edges_below(value: float, edges: list[float]) -> int:
    """The binning rule written literally: #{k : v >= e_k}."""
    return sum(1 for e in edges if value >= e)


def cell_by_definition(body: Body, edges: dict[str, np.ndarray]) -> tuple[int, ...]:
    """A body's cell from its per-body metrics and the literal rule, independent of the batched code."""
    metrics = compute_metrics(body)
    return tuple(count_edges_below(metrics.normalized[n], edges[n].tolist()) for n in METRIC_NAMES)


# --- binning ---------------------------------------------------------------------------------------


def test_a_value_exactly_on_an_edge_goes_to_the_bin_above() -> None:
    edges = np.array([0.25, 0.5])
    values = [0.0, 0.2499999, 0.25, 0.3, 0.4999999, 0.5, 0.75, 1.0]
    assert bin_index(values, edges).tolist() == [0, 0, 1, 1, 1, 2, 2, 2]


def test_bins_without_edges_and_below_or_above_all_edges() -> None:
    assert bin_index([0.3, -5.0, 7.0], np.array([])).tolist() == [0, 0, 0]
    assert bin_index([-1.0, 2.0], np.array([0.0, 0.5, 1.0])).tolist() == [0, 3]


def test_nan_cannot_be_binned() -> None:
    with pytest.raises(ValueError, match="NaN"):
        bin_index([0.5, np.nan], np.array([0.5]))


@given(
    values=st.lists(st.floats(-2, 2, allow_nan=False), min_size=1, max_size=20),
    edges=st.lists(st.floats(-1, 1, allow_nan=False), min_size=0, max_size=6, unique=True),
)
def test_bin_index_counts_the_edges_at_or_below_the_value(values: list[float], edges: list[float]) -> None:
    edges = sorted(edges)
    # Values drawn on the edges themselves too, the case that matters for discrete metrics.
    values = values + edges
    expected = [count_edges_below(v, edges) for v in values]
    assert bin_index(values, np.array(edges)).tolist() == expected


# --- validity and sampling ---------------------------------------------------------------------------


@given(grids=arrays(np.int64, st.tuples(st.integers(1, 8), st.integers(1, 4), st.integers(1, 5)),
                    elements=st.sampled_from([0, 0, 0, 1, 2, 3, 4])))  # fmt: skip
def test_batched_validity_agrees_with_evogym_and_body(grids: np.ndarray) -> None:
    connected = is_connected(grids)
    valid = is_valid(grids)
    for grid, conn, ok in zip(grids, connected, valid, strict=True):
        assert conn == evogym_is_connected(grid.astype(float))
        try:
            validate_grid(grid)
            assert ok
        except InvalidBodyError:
            assert not ok


def test_sampled_bodies_are_valid_and_seeded() -> None:
    first = sample_bodies(np.random.default_rng(3), 500, (5, 5))
    assert first.shape == (500, 5, 5)
    assert is_valid(first).all()
    for grid in first[:50]:
        Body.from_grid(grid)
    assert np.array_equal(first, sample_bodies(np.random.default_rng(3), 500, (5, 5)))
    assert not np.array_equal(first, sample_bodies(np.random.default_rng(4), 500, (5, 5)))
    assert sample_bodies(np.random.default_rng(0), 7, (2, 3)).shape == (7, 2, 3)


def _statistics(grids: np.ndarray) -> dict[str, np.ndarray]:
    filled = grids != 0
    n = filled.sum(axis=(1, 2))
    per_material = [(grids == code).sum(axis=(1, 2)) for code in range(1, 5)]
    return {
        "voxels": n.astype(float),
        **{f"material {code}": m.astype(float) for code, m in enumerate(per_material, start=1)},
        "corner empty": (~filled[:, 0, 0]).astype(float),
        "centre empty": (~filled[:, 2, 2]).astype(float),
    }


def test_sampling_matches_evogym_sample_robot() -> None:
    random.seed(1234)
    evogym = np.stack([sample_robot((5, 5))[0] for _ in range(1500)]).astype(np.int64)
    ours = sample_bodies(np.random.default_rng(1234), 20000, (5, 5)).astype(np.int64)
    theirs, mine = _statistics(evogym), _statistics(ours)
    for name in theirs:
        a, b = theirs[name], mine[name]
        stderr = np.sqrt(a.var() / len(a) + b.var() / len(b))
        assert abs(a.mean() - b.mean()) < 5 * stderr, (name, a.mean(), b.mean())
    # Voxel counts of the two samples should also agree in shape, not just in mean.
    from scipy.stats import ks_2samp

    assert ks_2samp(theirs["voxels"], mine["voxels"]).pvalue > 1e-4


def test_sampling_gives_up_with_a_clear_error_when_valid_bodies_are_too_rare() -> None:
    # 1 in ~1400 random 12x12 grids is valid: a million bodies would need ~2e11 voxel draws.
    with pytest.raises(MorphcompError, match="cannot sample 1,000,000 valid 12x12 bodies"):
        sample_bodies(np.random.default_rng(0), 1_000_000, (12, 12))
    with pytest.raises(MorphcompError, match="only 0 of"):
        sample_bodies(np.random.default_rng(0), 10, (20, 20))


def test_mutation_gives_valid_children_that_differ_from_their_parents() -> None:
    rng = np.random.default_rng(5)
    parents = sample_bodies(rng, 2000, (5, 5))
    children, ok = mutate(rng, parents, 0.1)
    assert ok.mean() > 0.99
    assert is_valid(children[ok]).all()
    assert (children[ok] != parents[ok]).any(axis=(1, 2)).all()
    assert np.array_equal(children[~ok], parents[~ok])
    # A voxel changes when it is redrawn (probability 0.1) to another code (1 - pd[its code]). The
    # share of changed voxels lies between that unconditional mean and its mean given at least one
    # change per child (the "differs from its parent" rule); the validity filter moves it a little.
    q = 0.1 * (1 - SAMPLE_PD[parents])
    unconditional = q.mean()
    given_a_change = (q.mean(axis=(1, 2)) / (1 - np.prod(1 - q, axis=(1, 2)))).mean()
    changed = (children[ok] != parents[ok]).mean()
    assert 0.95 * unconditional < changed < 1.05 * given_a_change


def test_a_mutation_that_never_succeeds_keeps_the_parent() -> None:
    parents = np.array([[[3]], [[4]]], dtype=np.int8)  # 1x1: a child differs only by another actuator
    children, ok = mutate(np.random.default_rng(0), parents, 1.0, tries=0)
    assert not ok.any() and np.array_equal(children, parents)
    children, ok = mutate(np.random.default_rng(0), parents, 1.0)
    assert ok.all() and children.ravel().tolist() == [4, 3]


# --- configuration -----------------------------------------------------------------------------------


def test_config_defaults_and_round_trip() -> None:
    config = MapElitesConfig()
    assert (config.grid, config.levels, config.bins, config.edges) == ((5, 5), 3, "quantile", None)
    assert (config.population, config.generations, config.mutation_rate) == (100, 1000, 0.1)
    assert (config.per_cell, config.reference, config.seed, config.n_cells) == (1, 10000, 0, 81)
    assert MapElitesConfig.from_dict(config.to_dict()) == config
    assert MapElitesConfig.from_dict({"grid": "4x6"}).grid == (4, 6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.seed = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        MapElitesConfig((5, 5))  # type: ignore[misc]


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"grid": "5by5"}, "grid"),
        ({"grid": "0x5"}, "grid"),
        ({"grid": [5]}, "grid"),
        ({"levels": 0}, "levels"),
        ({"levels": True}, "levels"),
        ({"bins": "tertile"}, "bins"),
        ({"bins": "fixed"}, "edges"),
        ({"edges": {"symmetry": [0.5, 0.6]}}, "edges"),
        ({"population": 0}, "population"),
        ({"generations": -1}, "generations"),
        ({"mutation_rate": 0}, "mutation_rate"),
        ({"mutation_rate": 1.5}, "mutation_rate"),
        ({"per_cell": 2.5}, "per_cell"),
        ({"reference": 1}, "reference"),
        ({"seed": -3}, "seed"),
        ({"sed": 3}, "sed"),
    ],
)
def test_bad_settings_name_the_field(data: dict, needle: str) -> None:
    with pytest.raises(MorphcompError, match=f"map-elites {needle}:"):
        MapElitesConfig.from_dict(data)


FIXED = {
    "heterogeneity": [0.9, 0.95],
    "connectivity": [0.5, 0.6],
    "symmetry": [0.64, 0.7],
    "actuator_distribution": [0.6, 0.7],
}


@pytest.mark.parametrize(
    ("edges", "message"),
    [
        ({k: v for k, v in FIXED.items() if k != "symmetry"}, "no edges for symmetry"),
        ({**FIXED, "symetry": [0.1, 0.2]}, "unknown metric 'symetry'"),
        ({**FIXED, "symmetry": [0.7, 0.64]}, "strictly increasing"),
        ({**FIXED, "symmetry": [0.6, 0.6]}, "strictly increasing"),
        ({**FIXED, "symmetry": [0.6]}, "3 levels need 2 edges, got 1"),
        ({**FIXED, "symmetry": [0.6, float("nan")]}, "finite"),
        ({**FIXED, "symmetry": "0.6,0.7"}, "list of numbers"),
    ],
)
def test_bad_fixed_edges_say_what_is_wrong(edges: dict, message: str) -> None:
    with pytest.raises(MorphcompError, match=message):
        MapElitesConfig(bins="fixed", edges=edges)


# --- edges ------------------------------------------------------------------------------------------


def test_quantile_and_range_edges_of_the_reference_sample() -> None:
    config = MapElitesConfig(reference=1501, seed=11)
    reference = sample_bodies(_streams(11)[0], 1501, (5, 5))
    # Independent route: per-body metrics, then the tertiles / equal-width cuts written out.
    values = np.array(
        [[compute_metrics(Body.from_grid(g)).normalized[n] for n in METRIC_NAMES] for g in reference]
    )
    quantile = compute_edges(config)
    ranged = compute_edges(dataclasses.replace(config, bins="range"))
    for i, name in enumerate(METRIC_NAMES):
        column = np.sort(values[:, i])
        np.testing.assert_allclose(quantile[name], np.quantile(column, [1 / 3, 2 / 3]), rtol=0, atol=1e-12)
        # The 'linear' quantile of 1501 values at 1/3 and 2/3 are the sorted values at 500 and 1000 exactly.
        assert quantile[name].tolist() == pytest.approx([column[500], column[1000]], abs=1e-12)
        low, high = column[0], column[-1]
        np.testing.assert_allclose(
            ranged[name], [low + (high - low) / 3, low + 2 * (high - low) / 3], atol=1e-12
        )


@pytest.mark.parametrize("levels", [2, 3])
@pytest.mark.parametrize("bins", ["quantile", "range"])
def test_edges_that_leave_a_bin_empty_are_an_error(levels: int, bins: str) -> None:
    # Every valid 1x1 body is one actuator: heterogeneity is 0 for all of them. Three levels give two
    # equal edges; two give one edge at 0, below which no body can ever fall.
    with pytest.raises(MorphcompError, match="heterogeneity give empty or coinciding bins"):
        compute_edges(MapElitesConfig(grid=(1, 1), levels=levels, bins=bins, reference=100))  # type: ignore[arg-type]
    assert compute_edges(MapElitesConfig(grid=(1, 1), levels=1, reference=100))["symmetry"].size == 0


# --- the run ----------------------------------------------------------------------------------------


def check_archive(archive: Archive) -> None:
    """Every elite valid, in the cell its own metrics give, at most K distinct per cell, sorted."""
    per_cell: dict[tuple[int, ...], list[str]] = {}
    for elite in archive.elites:
        assert elite.cell == cell_by_definition(elite.body, archive.edges)
        assert elite.metrics == compute_metrics(elite.body)
        per_cell.setdefault(elite.cell, []).append(elite.body.text)
        assert elite.slot == len(per_cell[elite.cell]) - 1
    for texts in per_cell.values():
        assert len(texts) == len(set(texts)) <= archive.config.per_cell
    assert [(e.cell, e.slot) for e in archive.elites] == sorted((e.cell, e.slot) for e in archive.elites)
    assert archive.n_filled == len(per_cell)
    assert archive.coverage == len(per_cell) / archive.config.n_cells
    config = archive.config
    assert archive.n_evaluated + archive.n_failed == config.population * (1 + config.generations)


def test_a_small_run_is_consistent_and_deterministic() -> None:
    config = MapElitesConfig(**SMALL, seed=7)
    archive = run_map_elites(config, progress=False)
    check_archive(archive)
    assert archive.n_filled > 40
    again = run_map_elites(config, progress=False)
    assert json.dumps(again.to_json()) == json.dumps(archive.to_json())
    other = run_map_elites(dataclasses.replace(config, seed=8), progress=False)
    assert json.dumps(other.to_json()) != json.dumps(archive.to_json())


@pytest.mark.parametrize("per_cell", [1, 3])
def test_cells_keep_the_first_distinct_bodies_that_reach_them(per_cell: int) -> None:
    # With no generations the archive is built from the initial population alone, so the expected
    # content can be worked out from the same seeded draws: the first K distinct bodies per cell.
    config = MapElitesConfig(population=3000, generations=0, per_cell=per_cell, reference=2000, seed=2)
    archive = run_map_elites(config, progress=False)
    edges = compute_edges(config)
    population = sample_bodies(_streams(2)[1], 3000, (5, 5))
    expected: dict[tuple[int, ...], list[str]] = {}
    for grid in population:
        body = Body.from_grid(grid)
        kept = expected.setdefault(cell_by_definition(body, edges), [])
        if len(kept) < per_cell and body.text not in kept:
            kept.append(body.text)
    got: dict[tuple[int, ...], list[str]] = {}
    for elite in archive.elites:
        got.setdefault(elite.cell, []).append(elite.body.text)
    assert got == expected
    check_archive(archive)
    if per_cell > 1:
        assert max(len(v) for v in got.values()) == per_cell


def test_first_semantics_agree_with_pyribs_grid_archive() -> None:
    # pyribs keeps the first of equal-objective solutions in a batch and never replaces on a tie, so
    # with a constant objective and the bin indices as measures GridArchive is a first-come archive.
    from ribs.archives import GridArchive

    config = MapElitesConfig(population=2000, generations=0, reference=2000, seed=9)
    archive = run_map_elites(config, progress=False)
    edges = compute_edges(config)
    population = sample_bodies(_streams(9)[1], 2000, (5, 5))
    cells = np.array([cell_by_definition(Body.from_grid(g), edges) for g in population])
    ribs_archive = GridArchive(
        solution_dim=25, dims=[3, 3, 3, 3], ranges=[(0, 3)] * 4, solution_dtype=np.int8
    )
    for batch in (slice(0, 1000), slice(1000, 2000)):
        ribs_archive.add(
            population[batch].reshape(-1, 25), np.zeros(len(population[batch])), cells[batch] + 0.5
        )
    data = ribs_archive.data()
    ribs_cells = {
        tuple(int(i) for i in np.floor(m)): s.reshape(5, 5).tolist()
        for m, s in zip(data["measures"], data["solution"], strict=True)
    }
    assert ribs_cells == {e.cell: e.body.grid.tolist() for e in archive.elites}


def test_fixed_edges_are_used_as_given() -> None:
    config = MapElitesConfig(bins="fixed", edges=FIXED, generations=20, reference=0)
    archive = run_map_elites(config, progress=False)
    assert {n: archive.edges[n].tolist() for n in METRIC_NAMES} == FIXED
    check_archive(archive)


# --- files ------------------------------------------------------------------------------------------


def test_save_and_load(tmp_path) -> None:
    config = MapElitesConfig(population=40, generations=3, reference=1000, per_cell=2)
    archive = run_map_elites(config, progress=False)
    assert any(e.slot == 1 for e in archive.elites)
    out = archive.save(tmp_path / "archive")
    assert sorted(p.name for p in out.iterdir()) == ["archive.json", "bodies"]
    data = json.loads((out / "archive.json").read_text())
    assert (data["levels"], data["bins"], data["seed"]) == (3, "quantile", 0)
    assert list(data["edges"]) == list(METRIC_NAMES)
    assert len(data["elites"]) == len(archive.elites) == len(list((out / "bodies").iterdir()))
    for record, elite in zip(data["elites"], archive.elites, strict=True):
        assert Body.load(out / record["file"]) == elite.body
        assert record["grid"] == elite.body.grid.tolist()
        assert record["metrics"] == elite.metrics.to_json()
        assert record["cell"] == list(elite.cell)
    loaded = Archive.load(out)
    assert loaded.to_json() == archive.to_json()
    assert loaded.config == archive.config

    # Saving again replaces the archive whole: no stale body files, no temporary folders.
    smaller = run_map_elites(MapElitesConfig(generations=0, population=5, reference=1000), progress=False)
    smaller.save(out)
    assert len(list((out / "bodies").iterdir())) == len(smaller.elites)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["archive"]


def test_save_publishes_extras_with_the_data_or_nothing(tmp_path) -> None:
    archive = run_map_elites(MapElitesConfig(generations=0, population=5, reference=1000), progress=False)
    out = archive.save(tmp_path / "a")
    smaller = run_map_elites(MapElitesConfig(generations=0, population=3, reference=1000), progress=False)

    def add_figure(saved: Archive, folder) -> None:
        # Called on the staged folder, after the data is written.
        assert saved is smaller and folder != out and (folder / "archive.json").is_file()
        (folder / "archive.png").write_bytes(b"png")

    smaller.save(out, extras=add_figure)
    assert sorted(p.name for p in out.iterdir()) == ["archive.json", "archive.png", "bodies"]

    def fail(saved: Archive, folder) -> None:
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        archive.save(out, extras=fail)
    # The failed save left the previous archive whole, figure included, and no staging folder.
    assert Archive.load(out).to_json() == smaller.to_json() and (out / "archive.png").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def test_the_domain_layer_does_not_import_the_figures() -> None:
    import subprocess
    import sys

    code = "import sys, morphcomp.bodies.map_elites; print(any(m.startswith('morphcomp.plots') for m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_save_refuses_a_folder_that_is_not_an_archive(tmp_path) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    archive = run_map_elites(MapElitesConfig(generations=0, population=5, reference=1000), progress=False)
    with pytest.raises(MorphcompError, match="not empty and holds no archive"):
        archive.save(tmp_path)
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_load_rejects_an_edited_archive(tmp_path) -> None:
    archive = run_map_elites(MapElitesConfig(generations=5, reference=1000), progress=False)
    out = archive.save(tmp_path / "a")
    data = json.loads((out / "archive.json").read_text())
    first = data["elites"][0]
    first["cell"] = [(first["cell"][0] + 1) % 3, *first["cell"][1:]]
    (out / "archive.json").write_text(json.dumps(data))
    with pytest.raises(MorphcompError, match="its metrics give"):
        Archive.load(out)
    with pytest.raises(MorphcompError, match="cannot read the archive"):
        Archive.load(tmp_path / "missing")
