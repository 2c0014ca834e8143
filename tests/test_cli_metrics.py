"""``morphcomp metrics`` and ``morphcomp validate`` as a user runs them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from morphcomp.bodies.body import Body
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.conftest import valid_grids
from tests.test_metrics import reference_metrics

BAD_BODIES = {
    "disconnected": ('{"grid": [[3, 0, 3]]}', "body is disconnected: 2 components"),
    "diagonal": ('{"grid": [[3, 0], [0, 3]]}', "body is disconnected: 2 components"),
    "no actuator": ('{"grid": [[1, 2]]}', "body has no actuator"),
    "bad code": ('{"grid": [[3, 7]]}', "invalid material codes [7]"),
    "ragged": ("[[3, 3], [3]]", "ragged"),
    "empty": ('{"grid": [[0, 0]]}', "body is empty"),
    "not json": ("{grid", "not a readable JSON body file"),
}


@pytest.mark.parametrize("command", ["metrics", "validate"])
@pytest.mark.parametrize("name", BAD_BODIES)
def test_invalid_body_files_exit_non_zero_with_one_line(tmp_path, command: str, name: str) -> None:
    text, message = BAD_BODIES[name]
    path = tmp_path / f"{name.replace(' ', '_')}.json"
    path.write_text(text)
    assert_one_line_error(morphcomp(command, str(path)), str(path), message)


def test_missing_file_is_one_line() -> None:
    assert_one_line_error(morphcomp("metrics", "no/such/file.json"), "no such body file")


@settings(max_examples=15, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(grids=valid_grids())
def test_metrics_json_matches_the_definitions(tmp_path, grids: np.ndarray) -> None:
    path = tmp_path / "body.json"
    Body.from_grid(grids).save(path)
    result = morphcomp("metrics", str(path), "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert set(data) == {
        "heterogeneity",
        "connectivity",
        "symmetry",
        "actuator_distribution",
        "normalized",
        "composite",
    }
    expected = reference_metrics(grids)
    names = ["heterogeneity", "connectivity", "symmetry", "actuator_distribution"]
    for name, value in zip(names, expected, strict=True):
        assert abs(data[name] - value) <= 1e-9
    height, width = grids.shape
    diag = ((height - 1) ** 2 / 4 + (width - 1) ** 2 / 4) ** 0.5
    norm = [expected[0], expected[1] / 4, expected[2], expected[3] / diag if diag else 0.0]
    for name, value in zip(names, norm, strict=True):
        assert abs(data["normalized"][name] - value) <= 1e-9
    assert abs(data["composite"] - sum(norm) / 4) <= 1e-9


def test_several_bodies_print_a_list_and_a_table(tmp_path) -> None:
    paths = []
    for i, text in enumerate(["33333/33333", "3/4", "1234"]):
        Body.from_text(text).save(tmp_path / f"b{i}.json")
        paths.append(str(tmp_path / f"b{i}.json"))
    data = json.loads(morphcomp("metrics", *paths, "--json").stdout)
    assert isinstance(data, list) and len(data) == 3
    table = morphcomp("metrics", *paths)
    assert table.returncode == 0
    assert len(table.stdout.strip().splitlines()) == 1 + 3 + 1


def test_validate_accepts_good_bodies_and_npz(tmp_path) -> None:
    np.savez(tmp_path / "robot.npz", np.array([[3.0, 3.0], [1.0, 0.0]]), np.zeros((2, 0)))
    result = morphcomp("validate", str(tmp_path / "robot.npz"), "33333/30303")
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("ok ") == 2


def test_transpose_symmetry_of_a_non_square_body_is_one_line() -> None:
    assert_one_line_error(
        morphcomp("metrics", "333/303", "--symmetry-axis", "transpose"), "needs a square grid"
    )
