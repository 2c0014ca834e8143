"""Voxel bodies: an H×W grid of EvoGym material codes, validated before it reaches a simulator.

Row 0 is the top row, as in EvoGym's structure arrays. Codes: 0 empty, 1 rigid, 2 soft,
3 horizontal actuator, 4 vertical actuator. A valid body has at least one non-empty voxel, its
non-empty voxels form one 4-connected component (EvoGym segfaults on anything else), and it has
at least one actuator.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from morphcomp.errors import MorphcompError
from morphcomp.fileio import atomic_write_text

EMPTY, RIGID, SOFT, H_ACT, V_ACT = 0, 1, 2, 3, 4
MATERIALS = (RIGID, SOFT, H_ACT, V_ACT)
ACTUATORS = (H_ACT, V_ACT)
MAX_CODE = V_ACT

# 4-connectivity: voxels that touch only at a corner are not connected, as in EvoGym.
_FOUR_NEIGHBOURS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]])


class InvalidBodyError(MorphcompError, ValueError):
    """A grid that is not a valid EvoGym robot; the message names the problem."""


def _as_grid(data: Any) -> np.ndarray:
    """Converts nested lists or an array to a 2-D int64 grid, or raises InvalidBodyError."""
    if isinstance(data, np.ndarray):
        array = data
    else:
        if not isinstance(data, list | tuple):
            raise InvalidBodyError(f"body must be a list of rows (a list of lists of codes), got {data!r}")
        if not data:
            raise InvalidBodyError("body is empty: expected a non-empty list of rows")
        if not all(isinstance(row, list | tuple) for row in data):
            raise InvalidBodyError("body must be a list of rows (a list of lists of codes)")
        for row in data:
            for value in row:
                if isinstance(value, list | tuple):
                    raise InvalidBodyError("body must be a 2-D grid: rows of codes, not rows of lists")
                # JSON's true and "3" would otherwise pass as codes 1 and 3.
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise InvalidBodyError(
                        f"body holds a non-numeric code {value!r}: codes are the numbers 0..4"
                    )
        lengths = sorted({len(row) for row in data})
        if len(lengths) > 1:
            raise InvalidBodyError(
                f"body rows are ragged: row lengths {lengths}; every row needs the same length"
            )
        try:
            array = np.array(data, dtype=float)
        except (TypeError, ValueError) as err:
            raise InvalidBodyError(f"body holds a non-numeric code: {err}") from None
    if array.ndim != 2:
        raise InvalidBodyError(f"body must be a 2-D grid, got an array of shape {array.shape}")
    if array.size == 0:
        raise InvalidBodyError(f"body is empty: grid of shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise InvalidBodyError(f"body codes must be numbers, got dtype {array.dtype}")
    if not np.all(np.isfinite(array)) or not np.all(array == np.round(array)):
        raise InvalidBodyError("body codes must be whole numbers in 0..4")
    return array.astype(np.int64)


def validate_grid(grid: np.ndarray) -> None:
    """Raises InvalidBodyError naming the first problem of an integer 2-D grid, if any."""
    bad = np.unique(grid[(grid < EMPTY) | (grid > MAX_CODE)])
    if bad.size:
        raise InvalidBodyError(
            f"body has invalid material codes {bad.tolist()}: use 0 empty, 1 rigid, 2 soft, "
            "3 horizontal actuator, 4 vertical actuator"
        )
    filled = grid != EMPTY
    if not filled.any():
        raise InvalidBodyError("body is empty: every voxel is 0")
    _, components = ndimage.label(filled, structure=_FOUR_NEIGHBOURS)
    if components > 1:
        raise InvalidBodyError(
            f"body is disconnected: {components} components "
            "(voxels must share an edge; diagonal contact does not connect)"
        )
    if not np.isin(grid, ACTUATORS).any():
        raise InvalidBodyError("body has no actuator: add at least one voxel of code 3 or 4")


@dataclass(frozen=True, eq=False)
class Body:
    """A validated voxel robot.

    Build one with :meth:`from_grid`, :meth:`load` or :meth:`parse`; the constructor validates too.

    Args:
        grid: H×W material codes, row 0 at the top.
    """

    grid: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        grid = _as_grid(self.grid)
        validate_grid(grid)
        grid.setflags(write=False)
        object.__setattr__(self, "grid", grid)

    @classmethod
    def from_grid(cls, grid: Any) -> Body:
        """Validates nested lists or an array of codes."""
        return cls(grid=grid)

    @classmethod
    def from_text(cls, text: str) -> Body:
        """Parses the text rendering, rows top to bottom separated by '/', e.g. '333/303'."""
        rows = text.strip().split("/")
        if not all(row.isdigit() for row in rows):
            raise InvalidBodyError(
                f"cannot read body text {text!r}: expected digit rows separated by '/', e.g. 33333/30303"
            )
        return cls(grid=[[int(ch) for ch in row] for row in rows])

    @classmethod
    def from_json(cls, data: Any) -> Body:
        """Reads ``{"grid": [[...]]}`` or a bare list of lists."""
        if isinstance(data, dict):
            if "grid" not in data:
                raise InvalidBodyError('body JSON object has no "grid" key: expected {"grid": [[...]]}')
            data = data["grid"]
        return cls(grid=data)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Body:
        """Reads a body file: JSON (``.json``) or an EvoGym robot saved with numpy (``.npz``).

        An ``.npz`` file holds the structure array under ``structure`` or, as EvoGym's examples
        save it with ``np.savez(path, structure, connections)``, under ``arr_0``.
        """
        path = Path(path)
        if not path.is_file():
            raise InvalidBodyError(f"{path}: no such body file")
        if path.suffix == ".npz":
            try:
                with np.load(path) as archive:
                    for key in ("structure", "arr_0"):
                        if key in archive:
                            grid = archive[key]
                            break
                    else:
                        raise InvalidBodyError(
                            f".npz has no 'structure' or 'arr_0' array (found {sorted(archive.files)})"
                        )
            except InvalidBodyError as err:
                raise InvalidBodyError(f"{path}: {err}") from None
            except (OSError, ValueError) as err:
                raise InvalidBodyError(f"{path}: not a readable .npz file ({err})") from None
            try:
                return cls(grid=grid)
            except InvalidBodyError as err:
                raise InvalidBodyError(f"{path}: {err}") from None
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise InvalidBodyError(f"{path}: not a readable JSON body file ({err})") from None
        try:
            return cls.from_json(data)
        except InvalidBodyError as err:
            raise InvalidBodyError(f"{path}: {err}") from None

    @classmethod
    def parse(cls, spec: str | os.PathLike[str]) -> Body:
        """Reads a body from a file path, or from its text rendering when no such file exists."""
        text = str(spec)
        if not Path(text).exists() and text and set(text) <= set("0123456789/"):
            return cls.from_text(text)
        return cls.load(text)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grid."""
        return self.grid.shape  # type: ignore[return-value]

    @property
    def n_voxels(self) -> int:
        """Number of non-empty voxels."""
        return int(np.count_nonzero(self.grid))

    @property
    def n_actuators(self) -> int:
        """Number of actuator voxels (codes 3 and 4): the action size in EvoGym."""
        return int(np.isin(self.grid, ACTUATORS).sum())

    @property
    def text(self) -> str:
        """Rows top to bottom as digit strings joined by '/', e.g. '33333/33033/...'."""
        return "/".join("".join(str(v) for v in row) for row in self.grid)

    @property
    def key(self) -> str:
        """A stable 12-hex-digit identity: the SHA-256 of the text rendering."""
        return hashlib.sha256(self.text.encode()).hexdigest()[:12]

    def to_json(self) -> dict[str, list[list[int]]]:
        """The JSON form, ``{"grid": [[...]]}``."""
        return {"grid": self.grid.tolist()}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the JSON form atomically (temporary file, then rename)."""
        atomic_write_text(Path(path), json.dumps(self.to_json()) + "\n")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Body) and np.array_equal(self.grid, other.grid)

    def __hash__(self) -> int:
        return hash(self.text)

    def __str__(self) -> str:
        return self.text
