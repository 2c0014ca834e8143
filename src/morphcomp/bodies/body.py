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
import reprlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from morphcomp import limits
from morphcomp.errors import MorphcompError, first_line
from morphcomp.fileio import UnreadableArchive, atomic_write_text, read_plain_npz

EMPTY, RIGID, SOFT, H_ACT, V_ACT = 0, 1, 2, 3, 4
MATERIALS = (RIGID, SOFT, H_ACT, V_ACT)
ACTUATORS = (H_ACT, V_ACT)
MAX_CODE = V_ACT

# 4-connectivity: voxels that touch only at a corner are not connected, as in EvoGym.
_FOUR_NEIGHBOURS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]])
# How much of a user's input a message quotes: a 5,000-character body text makes an unreadable line,
# and reprlib also stops at a few levels of nesting, so quoting deeply nested JSON cannot recurse.
_SHOWN_CHARS = 60
# A file path is shown whole up to this length (a deep temporary folder easily passes 60).
_SHOWN_PATH_CHARS = 240
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _SHOWN_CHARS
# The arrays of an .npz body file that hold its grid: EvoGym saves "structure", np.savez "arr_0".
_NPZ_KEYS = ("structure", "arr_0")


class InvalidBodyError(MorphcompError, ValueError):
    """A grid that is not a valid EvoGym robot; the message names the problem."""


def _shown(value: Any) -> str:
    """``repr(value)``, cut to a readable length; repr also escapes line breaks, keeping messages one line."""
    return _REPR.repr(value)


def _shown_path(path: str | os.PathLike[str]) -> str:
    """A path for a message: as typed when printable and not absurdly long, else quoted and cut."""
    text = str(path)
    return text if len(text) <= _SHOWN_PATH_CHARS and text.isprintable() else _shown(text)


def _code_list(values: np.ndarray) -> list[int | float]:
    """Out-of-range codes as a list for a message: whole numbers as ints, huge floats as floats.

    ``int(3e300)`` would print 301 digits, and casting it to int64 first would print a wrapped value.
    """
    return [v if isinstance(v, int) or abs(v) > 2**53 else int(v) for v in values.tolist()]


def _check_codes(grid: np.ndarray) -> None:
    """Raises InvalidBodyError listing the codes of a whole-number grid outside 0..4, if any."""
    bad = np.unique(grid[(grid < EMPTY) | (grid > MAX_CODE)])
    if bad.size:
        raise InvalidBodyError(
            f"body has invalid material codes {_code_list(bad)}: use 0 empty, 1 rigid, 2 soft, "
            "3 horizontal actuator, 4 vertical actuator"
        )


def _as_grid(data: Any) -> np.ndarray:
    """Converts nested lists or an array to a 2-D int64 grid, or raises InvalidBodyError."""
    if isinstance(data, np.ndarray):
        array = data
    else:
        if not isinstance(data, list | tuple):
            raise InvalidBodyError(
                f"body must be a list of rows (a list of lists of codes), got {_shown(data)}"
            )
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
                        f"body holds a non-numeric code {_shown(value)}: codes are the numbers 0..4"
                    )
        lengths = sorted({len(row) for row in data})
        if len(lengths) > 1:
            raise InvalidBodyError(
                f"body rows are ragged: row lengths {lengths}; every row needs the same length"
            )
        try:
            array = np.array(data, dtype=float)
        except OverflowError:
            # A JSON integer of hundreds of digits has no float, so it cannot be a code.
            raise InvalidBodyError("body holds a code beyond 1e308: codes are the numbers 0..4") from None
        except (TypeError, ValueError) as err:
            raise InvalidBodyError(f"body holds a non-numeric code: {err}") from None
    if array.ndim != 2:
        raise InvalidBodyError(f"body must be a 2-D grid, got an array of shape {array.shape}")
    if array.size == 0:
        raise InvalidBodyError(f"body is empty: grid of shape {array.shape}")
    limits.BODY_SIDE.check(
        max(array.shape), f"a {array.shape[0]}x{array.shape[1]} body's longest side", error=InvalidBodyError
    )
    # Integers and reals only: not complex, and not timedelta64, which numpy counts as an integer.
    if array.dtype.kind not in "iuf":
        raise InvalidBodyError(f"body codes must be numbers, got dtype {array.dtype}")
    if not np.all(np.isfinite(array)) or not np.all(array == np.round(array)):
        raise InvalidBodyError("body codes must be whole numbers in 0..4")
    # Before the cast: int64 would wrap a code such as 3e300 or 2**64 - 1 into a different number.
    _check_codes(array)
    return array.astype(np.int64)


def validate_grid(grid: np.ndarray) -> None:
    """Raises InvalidBodyError naming the first problem of an integer 2-D grid, if any."""
    _check_codes(grid)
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


def _read_json(path: Path) -> Any:
    """The parsed contents of a JSON body file, or InvalidBodyError."""
    try:
        return json.loads(path.read_text())
    except RecursionError:
        raise InvalidBodyError("not a readable JSON body file (nested too deeply)") from None
    except (OSError, ValueError) as err:
        # ValueError covers JSONDecodeError, UnicodeDecodeError and an integer of over 4,300 digits.
        raise InvalidBodyError(f"not a readable JSON body file ({first_line(err)})") from None


def _read_npz(path: Path) -> np.ndarray:
    """The structure array of an ``.npz`` body file (key ``structure`` or ``arr_0``), or InvalidBodyError.

    Only that array is read, and only if its header declares at most a body's largest size, so a
    small file that claims a huge array is refused before anything is allocated.
    """
    side = limits.BODY_SIDE.value
    try:
        arrays = read_plain_npz(path, keys=_NPZ_KEYS, max_elements=side * side)
    except UnreadableArchive as err:
        raise InvalidBodyError(f"not a readable .npz file ({err})") from None
    key = next((key for key in _NPZ_KEYS if key in arrays), None)
    if key is None:
        raise InvalidBodyError(".npz has no 'structure' or 'arr_0' array: save the body with np.savez")
    return arrays[key]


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
        # isascii: str.isdigit also accepts digits such as '²', which int() cannot read.
        if not all(row.isascii() and row.isdigit() for row in rows):
            raise InvalidBodyError(
                f"cannot read body text {_shown(text)}: expected digit rows separated by '/', e.g. 33333/30303"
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
        shown = _shown_path(path)
        try:
            is_file = path.is_file()
        except OSError as err:
            # Path.is_file raises for a name too long for the file system (ENAMETOOLONG) and such.
            raise InvalidBodyError(f"{shown}: cannot open body file ({err.strerror})") from None
        if not is_file:
            raise InvalidBodyError(f"{shown}: no such body file")
        try:
            return cls.from_json(_read_npz(path) if path.suffix == ".npz" else _read_json(path))
        except InvalidBodyError as err:
            raise InvalidBodyError(f"{shown}: {err}") from None

    @classmethod
    def parse(cls, spec: str | os.PathLike[str]) -> Body:
        """Reads a body from a file path, or from its text rendering when no such file exists."""
        text = str(spec)
        if not text.strip():
            raise InvalidBodyError(
                "body is empty: give a body file (.json, .npz) or text such as 33333/30303"
            )
        # os.path.exists, unlike Path.exists, is False rather than an OSError for a name too long to
        # be a file, which a long body text is.
        if set(text) <= set("0123456789/") and not os.path.exists(text):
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
