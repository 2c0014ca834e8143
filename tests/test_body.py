"""Body model: validation errors for each failure kind, round trips, identity."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given

from morphcomp.bodies.body import Body, InvalidBodyError
from tests.conftest import valid_grids

INVALID = {
    "disconnected": ([[3, 0, 3]], "body is disconnected: 2 components"),
    "three components": ([[3, 0, 1, 0, 2]], "body is disconnected: 3 components"),
    "diagonal only": ([[3, 0], [0, 3]], "body is disconnected: 2 components"),
    "no actuator": ([[1, 2], [2, 1]], "body has no actuator"),
    "code too large": ([[3, 5]], "invalid material codes [5]"),
    "negative code": ([[3, -1]], "invalid material codes [-1]"),
    "fractional code": ([[3, 2.5]], "whole numbers"),
    "ragged rows": ([[3, 3], [3]], "body rows are ragged: row lengths [1, 2]"),
    "all empty": ([[0, 0], [0, 0]], "body is empty: every voxel is 0"),
    "no rows": ([], "body is empty"),
    "empty row": ([[]], "body is empty"),
    "not 2-D": ([[[3]]], "2-D grid"),
    "not numbers": ([["a", 3]], "non-numeric"),
    "numeric strings": ([["3", "3"]], "non-numeric code '3'"),
    "booleans": ([[True, 3]], "non-numeric code True"),
    "not a list": (3, "body must be a list of rows"),
}


@pytest.mark.parametrize("name", INVALID)
def test_invalid_bodies_raise_a_named_error(name: str) -> None:
    grid, message = INVALID[name]
    with pytest.raises(InvalidBodyError) as info:
        Body.from_grid(grid)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_float_grids_from_sample_robot_are_accepted() -> None:
    body = Body.from_grid(np.array([[3.0, 1.0], [0.0, 2.0]]))
    assert body.grid.dtype == np.int64
    assert body.text == "31/02"


def test_text_rendering_and_parse() -> None:
    body = Body.from_grid([[3, 3, 3, 3, 3], [3, 3, 0, 3, 3]])
    assert body.text == "33333/33033"
    assert Body.from_text(body.text) == body
    assert Body.parse("33333/33033") == body
    with pytest.raises(InvalidBodyError, match="digit rows"):
        Body.from_text("33a/333")


def test_row_zero_is_the_top_row() -> None:
    body = Body.from_text("300/333")
    assert body.grid[0].tolist() == [3, 0, 0]
    assert body.shape == (2, 3)
    assert body.n_voxels == 4
    assert body.n_actuators == 4


def test_grid_is_read_only() -> None:
    body = Body.from_text("33")
    with pytest.raises(ValueError):
        body.grid[0, 0] = 1


@given(valid_grids())
def test_json_round_trip(grid: np.ndarray) -> None:
    body = Body.from_grid(grid)
    assert Body.from_json(json.loads(json.dumps(body.to_json()))) == body
    assert Body.from_json(body.grid.tolist()) == body


@given(valid_grids())
def test_key_is_stable_and_distinguishes_bodies(grid: np.ndarray) -> None:
    body = Body.from_grid(grid)
    assert body.key == Body.from_grid(grid.copy()).key
    assert len(body.key) == 12
    changed = grid.copy()
    changed[np.unravel_index(np.argmax(grid), grid.shape)] = 3 if grid.max() == 4 else 4
    if not np.array_equal(changed, grid):
        assert Body.from_grid(changed).key != body.key


def test_key_is_pinned() -> None:
    # The key names run folders in stored studies, so it must never change between versions.
    assert Body.from_text("33333/33333/33333/33333/33333").key == "7c858ec13f1d"


def test_save_and_load_json(tmp_path) -> None:
    body = Body.from_text("30403/33333")
    path = tmp_path / "robot.json"
    body.save(path)
    assert json.loads(path.read_text()) == {"grid": [[3, 0, 4, 0, 3], [3, 3, 3, 3, 3]]}
    assert Body.load(path) == body
    assert not list(tmp_path.glob(".*.tmp"))


def test_load_evogym_npz(tmp_path) -> None:
    structure = np.array([[3.0, 3.0], [1.0, 0.0]])
    connections = np.array([[0, 0], [1, 2]])
    np.savez(tmp_path / "example.npz", structure, connections)  # EvoGym's examples save it so
    np.savez(tmp_path / "named.npz", structure=structure, connections=connections)
    assert Body.load(tmp_path / "example.npz").text == "33/10"
    assert Body.load(tmp_path / "named.npz").text == "33/10"


def test_load_errors_name_the_file(tmp_path) -> None:
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "disc.json").write_text('{"grid": [[3, 0, 3]]}')
    (tmp_path / "nogrid.json").write_text('{"body": [[3]]}')
    np.savez(tmp_path / "other.npz", something=np.ones((2, 2)))
    with pytest.raises(InvalidBodyError, match=r"bad\.json: not a readable JSON body file"):
        Body.load(tmp_path / "bad.json")
    with pytest.raises(InvalidBodyError, match=r"disc\.json: body is disconnected"):
        Body.load(tmp_path / "disc.json")
    with pytest.raises(InvalidBodyError, match='no "grid" key'):
        Body.load(tmp_path / "nogrid.json")
    with pytest.raises(InvalidBodyError, match="no 'structure' or 'arr_0'"):
        Body.load(tmp_path / "other.npz")
    with pytest.raises(InvalidBodyError, match="no such body file"):
        Body.load(tmp_path / "missing.json")


def test_saved_files_follow_the_umask(tmp_path) -> None:
    from morphcomp import fileio

    Body.from_text("3").save(tmp_path / "b.json")
    # mkstemp alone would leave 0600, private to the writer.
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o666 & ~fileio._UMASK
