"""``morphcomp bodies`` as a user runs it: files, summary line, progress bar, determinism, errors."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.bodies.map_elites import MapElitesConfig, run_map_elites
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.commands.bodies import parse_edges
from morphcomp.errors import MorphcompError
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.test_map_elites import FIXED, cell_by_definition, check_archive, count_edges_below

SUMMARY = re.compile(
    r"^coverage (\d+)/(\d+) cells \(([\d.]+)%\), (\d+) bodies, ([\d,]+) offspring evaluated "
    r"\(\+(\d+) initial, ([\d,]+) failed mutations\) -> (.+)$"
)


def _number(text: str) -> int:
    return int(text.replace(",", ""))


def test_the_default_run_fills_all_81_cells_and_writes_the_archive(tmp_path) -> None:
    out = tmp_path / "archive"
    result = morphcomp("bodies", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "coverage 81/81" in result.stderr  # the progress bar's postfix, on stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    match = SUMMARY.match(lines[0])
    assert match, lines[0]
    filled, total, percent, bodies, offspring, initial, failed, where = match.groups()
    data = json.loads((out / "archive.json").read_text())
    cells = {tuple(e["cell"]) for e in data["elites"]}
    assert (int(filled), int(total), float(percent)) == (len(cells), 81, 100.0) == (81, 81, 100.0)
    assert int(bodies) == len(data["elites"]) == 81
    assert _number(offspring) + int(initial) == data["n_evaluated"]
    assert _number(offspring) + _number(failed) == 100 * 1000 and int(initial) == 100
    assert where == str(out)
    for name in ("archive.png", "gallery.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    edges = {name: np.array(data["edges"][name]) for name in METRIC_NAMES}
    for record in data["elites"]:
        body = Body.load(out / "bodies" / f"{'-'.join(map(str, record['cell']))}.json")
        assert record["grid"] == body.grid.tolist()
        assert list(cell_by_definition(body, edges)) == record["cell"]
        # The acceptance criterion read off the file alone: stored metrics + stored edges -> cell.
        stored = record["metrics"]["normalized"]
        assert [count_edges_below(stored[n], data["edges"][n]) for n in METRIC_NAMES] == record["cell"]
    # The same seed in another process gives the same bytes.
    in_process = run_map_elites(MapElitesConfig(), progress=False)
    check_archive(in_process)
    assert (out / "archive.json").read_text() == json.dumps(in_process.to_json(), indent=1) + "\n"


def test_options_reach_the_archive_and_fixed_edges_can_come_from_a_file(tmp_path) -> None:
    first = tmp_path / "first"
    args = ["--grid", "4x6", "--levels", "2", "--population", "30", "--generations", "15"]
    args += [
        "--mutation-rate",
        "0.2",
        "--per-cell",
        "2",
        "--reference",
        "500",
        "--seed",
        "4",
        "--no-progress",
    ]
    result = morphcomp("bodies", "--out", str(first), *args)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    data = json.loads((first / "archive.json").read_text())
    assert data["config"] == {
        "grid": [4, 6],
        "levels": 2,
        "bins": "quantile",
        "edges": None,
        "population": 30,
        "generations": 15,
        "mutation_rate": 0.2,
        "per_cell": 2,
        "reference": 500,
        "seed": 4,
    }
    assert all(len(v) == 1 for v in data["edges"].values())
    assert all(len(e["grid"]) == 4 and len(e["grid"][0]) == 6 for e in data["elites"])

    second = tmp_path / "second"
    result = morphcomp(
        "bodies", "--out", str(second), "--bins", "fixed", "--edges", str(first / "archive.json"),
        "--levels", "2", "--grid", "4x6", "--generations", "5", "--reference", "0", "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads((second / "archive.json").read_text())["edges"] == data["edges"]


def test_edges_written_name_by_name() -> None:
    specs = [f"{name}={','.join(map(str, values))}" for name, values in FIXED.items()]
    assert parse_edges(specs) == FIXED
    assert parse_edges(["actuator-distribution=0.5, 0.7"]) == {"actuator_distribution": [0.5, 0.7]}
    with pytest.raises(MorphcompError, match="symmetry is given twice"):
        parse_edges(["symmetry=0.1,0.2", "symmetry=0.3,0.4"])
    with pytest.raises(MorphcompError, match="expected NAME=E1,E2"):
        parse_edges(["symmetry=", "connectivity=0.5,0.6"])


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--grid", "5by5"], ["grid", "'5by5'", "e.g. 5x5"]),
        (["--bins", "fixed"], ["edges", "all four metrics"]),
        (["--edges", "symmetry=0.6,0.7"], ["edges", "set bins to 'fixed'"]),
        (["--bins", "fixed", "--edges", "symmetry=0.6,x"], ["--edges 'symmetry=0.6,x'", "numbers"]),
        (["--bins", "fixed", "--edges", "sym=0.6,0.7"], ["unknown metric 'sym'"]),
        (["--bins", "fixed", "--edges", "missing.json"], ["no such file"]),
        (["--grid", "1x1", "--reference", "50"], ["empty or coinciding bins", "fewer levels"]),
    ],
)
def test_bad_options_give_one_line(tmp_path, args: list[str], needles: list[str]) -> None:
    result = morphcomp("bodies", "--out", str(tmp_path / "out"), "--no-progress", *args)
    assert result.returncode == 2
    assert_one_line_error(result, "morphcomp bodies: error:", *needles)
    assert not (tmp_path / "out").exists()


def test_an_occupied_output_folder_is_refused(tmp_path) -> None:
    (tmp_path / "data.csv").write_text("x\n")
    result = morphcomp(
        "bodies", "--out", str(tmp_path), "--generations", "1", "--reference", "100", "--no-progress"
    )
    assert_one_line_error(result, "not empty and holds no archive")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.csv"]
