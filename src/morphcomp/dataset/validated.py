"""The dataset: one row per done run, validated, from a study directory, a CSV or a Parquet file.

:func:`load_dataset` is the one loader every analysis and the report use; it returns a
:class:`Dataset` whose frame has the columns of docs/architecture.md, numeric where they should
be, with the metric levels derived where a file lacks them. A study directory's rows come from
:func:`morphcomp.dataset.rows.study_frame` (what the store's export writes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset import rows as study_rows
from morphcomp.errors import MorphcompError

# The CLI's --x2 choices are morphcomp.commands.analyze.X2_CHOICES, which a test holds equal to these.
X2Column = Literal["log2_flops", "flops"]
REQUIRED_COLUMNS = ("task", "fitness", "composite")
NORM_COLUMNS = tuple(f"{name}_norm" for name in METRIC_NAMES)
LEVEL_COLUMNS = tuple(f"{name}_level" for name in METRIC_NAMES)
DERIVED_LEVELS = 3
# Below this many runs per coefficient the fit is shown, with a warning that it is unstable.
RUNS_PER_COEFFICIENT = 10
# Relative tolerance for calling a predictor constant, and for agreeing flops with log2_flops.
_CONSTANT_RTOL = 1e-12
_LOG2_ATOL = 1e-6
# The largest magnitude a value may have: least squares sums squares of the values, and above
# about 1e154 a square overflows to inf (coefficients near 1e308, R² nan). 1e150 leaves room for
# sums over many runs.
MAX_ABS_VALUE = 1e150
# The outcomes a regression can take as its response besides fitness (docs/outcomes.md): the
# numeric energy columns, and every robustness_* column but the settings of its measurement.
ENERGY_OUTCOMES = ("effort", "work", "distance", "cost_of_transport", "control_energy", "energy_return")
ROBUSTNESS_SETTINGS = ("robustness_episodes", "robustness_seed", "robustness_simulator", "robustness_error")


# --------------------------------------------------------------------------------------------------
# Dataset


@dataclass(frozen=True)
class Dataset:
    """A validated dataset: one row per done run, in the columns of docs/architecture.md.

    Attributes:
        frame: the rows; ``flops`` and ``log2_flops`` are both present, numeric columns are floats,
            and ``*_level`` columns are present (integers) whenever all four ``*_norm`` columns are.
        source: where it came from, for messages and the report.
        notes: what was done to the data on the way in (rows dropped, levels derived).
    """

    frame: pd.DataFrame
    source: str
    notes: tuple[str, ...] = ()

    @property
    def tasks(self) -> list[str]:
        """The tasks, in order of first appearance."""
        return list(dict.fromkeys(self.frame["task"]))

    @property
    def has_metrics(self) -> bool:
        """Whether the four normalised metrics and their levels are there (for the sensitivity analysis)."""
        return all(column in self.frame for column in (*NORM_COLUMNS, *LEVEL_COLUMNS))

    def task_frame(self, task: str) -> pd.DataFrame:
        """The rows of one task."""
        return self.frame[self.frame["task"] == task]


def _numeric(frame: pd.DataFrame, column: str, source: str) -> pd.Series:
    values = pd.to_numeric(frame[column], errors="coerce")
    bad = values.isna() & frame[column].notna()
    if bad.any():
        first = frame.index[bad.to_numpy()][0]
        raise MorphcompError(
            f"{source}: column {column!r} has {int(bad.sum())} non-numeric values "
            f"(first: {frame[column][first]!r} in data row {first + 1}); fix or remove those rows"
        )
    infinite = np.isinf(values).to_numpy()
    if infinite.any():
        raise MorphcompError(
            f"{source}: column {column!r} has infinite values in {int(infinite.sum())} rows "
            f"(first: data row {int(np.flatnonzero(infinite)[0]) + 1}); fix or remove those rows"
        )
    huge = (values.abs() > MAX_ABS_VALUE).to_numpy()
    if huge.any():
        first = int(np.flatnonzero(huge)[0])
        raise MorphcompError(
            f"{source}: column {column!r} has values beyond ±{MAX_ABS_VALUE:g} in {int(huge.sum())} rows "
            f"(first: data row {first + 1}, {float(values.iloc[first]):.6g}), too large to fit by least "
            "squares (their squares overflow); rescale the column or remove those rows"
        )
    return values.astype(float)


def _tertile_levels(frame: pd.DataFrame, column: str) -> pd.Series:
    """Levels 0, 1, 2 at the tertiles of ``column`` over the bodies (over rows without body_key).

    Level 0 is ``x <= q(1/3)``, level 1 ``q(1/3) < x <= q(2/3)``, level 2 above; equal values always
    share a level. Tertiles are taken over bodies so a body trained many times is counted once.
    """
    values = frame.drop_duplicates("body_key")[column] if "body_key" in frame else frame[column]
    cuts = np.quantile(values.to_numpy(float), [1 / 3, 2 / 3])
    return pd.Series(np.searchsorted(cuts, frame[column].to_numpy(float), side="left"), index=frame.index)


def prepare_dataset(frame: pd.DataFrame, *, source: str) -> Dataset:
    """Validates a run table and completes it (both FLOPs columns; metric levels).

    Args:
        frame: one row per run with at least ``task``, ``fitness``, ``composite`` and ``flops`` or
            ``log2_flops``; optionally the four ``*_norm`` and ``*_level`` columns.
        source: a name for messages, e.g. the CSV path.

    Returns:
        The dataset. Rows missing a value needed by the regression are dropped (and noted); if the
        ``*_level`` columns are absent but the ``*_norm`` columns are present, levels are derived
        at the tertiles of each metric (and noted).

    Raises:
        MorphcompError: a required column is missing, a value is not a number, FLOPs are not
            positive, ``flops`` and ``log2_flops`` disagree, or no run is left.
    """
    frame = frame.reset_index(drop=True).copy()
    notes: list[str] = []
    missing = [column for column in REQUIRED_COLUMNS if column not in frame]
    if "flops" not in frame and "log2_flops" not in frame:
        missing.append("flops or log2_flops")
    if missing:
        raise MorphcompError(
            f"{source}: missing column(s) {', '.join(missing)}; the dataset needs task, fitness, "
            "composite and flops or log2_flops (see docs/analysis.md)"
        )
    if len(frame) == 0:
        raise MorphcompError(f"{source}: the dataset has no runs; finish some runs or check the file")
    numeric = [c for c in ("fitness", "composite", "flops", "log2_flops", *NORM_COLUMNS) if c in frame]
    for column in [*numeric, *(c for c in LEVEL_COLUMNS if c in frame)]:
        frame[column] = _numeric(frame, column, source)
    if frame["task"].isna().any():
        raise MorphcompError(f"{source}: {int(frame['task'].isna().sum())} rows have no task; fill them in")
    frame["task"] = frame["task"].astype(str)

    _complete_flops(frame, source)

    needed = ["fitness", "composite", "flops"]
    incomplete = frame[needed].isna().any(axis=1)
    if incomplete.any():
        counts = ", ".join(f"{c} {int(frame[c].isna().sum())}" for c in needed if frame[c].isna().any())
        notes.append(f"dropped {int(incomplete.sum())} of {len(frame)} rows with missing values ({counts})")
        frame = frame[~incomplete].reset_index(drop=True)
        if len(frame) == 0:
            raise MorphcompError(f"{source}: no row has fitness, composite and FLOPs all filled in")

    frame = _complete_levels(frame, source, notes)
    return Dataset(frame=frame, source=source, notes=tuple(notes))


def _complete_flops(frame: pd.DataFrame, source: str) -> None:
    """Fills ``flops`` and ``log2_flops`` from each other in place, after checking that they agree."""
    if "flops" in frame and (frame["flops"] <= 0).any():
        raise MorphcompError(f"{source}: column 'flops' has values <= 0; FLOPs of a controller are positive")
    if "flops" in frame and "log2_flops" in frame:
        derived = np.log2(frame["flops"])
        # Only rows with both filled can disagree; a row with one of them is completed from the other.
        gap = (derived - frame["log2_flops"]).abs()
        disagree = (gap > _LOG2_ATOL).to_numpy()
        if disagree.any():
            first = int(np.flatnonzero(disagree)[0])
            raise MorphcompError(
                f"{source}: flops and log2_flops disagree in {int(disagree.sum())} rows "
                f"(first: data row {first + 1}, log2({frame['flops'][first]:g}) = {derived[first]:.6f} "
                f"vs {frame['log2_flops'][first]:.6f}); drop one of the two columns"
            )
        frame["log2_flops"] = frame["log2_flops"].fillna(derived)
        with np.errstate(over="ignore"):
            frame["flops"] = frame["flops"].fillna(np.exp2(frame["log2_flops"]))
    elif "flops" in frame:
        frame["log2_flops"] = np.log2(frame["flops"])
    else:
        with np.errstate(over="ignore"):
            frame["flops"] = np.exp2(frame["log2_flops"])
    overflow = (frame["flops"] > MAX_ABS_VALUE).to_numpy()
    if overflow.any():
        # Only FLOPs derived from log2_flops can get here; given FLOPs were bounded by _numeric.
        first = int(np.flatnonzero(overflow)[0])
        infinite = bool(np.isinf(frame["flops"][first]))
        what = "non-finite FLOPs" if infinite else f"FLOPs beyond {MAX_ABS_VALUE:g}"
        why = "overflows" if infinite else "is too large to fit"
        raise MorphcompError(
            f"{source}: column 'log2_flops' gives {what} in data row {first + 1} "
            f"(2**{frame['log2_flops'][first]:g} {why}); fix that value or give flops instead"
        )


def _complete_levels(frame: pd.DataFrame, source: str, notes: list[str]) -> pd.DataFrame:
    """The frame with whole-number metric levels: the archive's bins where every row has them, else
    tertiles of the normalised metrics (each derivation noted in ``notes``)."""
    present_levels = [c for c in LEVEL_COLUMNS if c in frame]
    for level in present_levels:
        values = frame[level].dropna()
        if (values < 0).any() or (values != values.round()).any():
            raise MorphcompError(
                f"{source}: column {level!r} must hold whole numbers >= 0 (the MAP-Elites bin)"
            )
    unbinned = frame[present_levels].isna().any(axis=1) if present_levels else None
    if all(column in frame for column in NORM_COLUMNS):
        if frame[list(NORM_COLUMNS)].isna().any().any():
            raise MorphcompError(
                f"{source}: some *_norm metric values are missing; fill them in or drop the columns"
            )
        if unbinned is not None and unbinned.any():
            # Mixing archive bins with derived levels would compare unlike groups, so all are derived.
            notes.append(
                f"{int(unbinned.sum())} of {len(frame)} rows have no MAP-Elites level (their bodies are not "
                "from the archive): levels 0-2 of every metric derived at the tertiles of the normalised "
                "metric over the bodies in this dataset, for all rows"
            )
            frame = frame.drop(columns=present_levels)
        derived_levels = [
            name for name, level in zip(METRIC_NAMES, LEVEL_COLUMNS, strict=True) if level not in frame
        ]
        for norm, level in zip(NORM_COLUMNS, LEVEL_COLUMNS, strict=True):
            if level not in frame:
                frame[level] = _tertile_levels(frame, norm)
        if derived_levels and not (unbinned is not None and unbinned.any()):
            notes.append(
                f"no level column for {', '.join(derived_levels)}: levels 0-2 derived at the tertiles of "
                "the normalised metric over the bodies in this dataset, not the MAP-Elites bins"
            )
    elif unbinned is not None and unbinned.any():
        frame = frame.drop(columns=present_levels)
    for level in LEVEL_COLUMNS:
        if level in frame:
            frame[level] = frame[level].astype(int)
    return frame


def _first_line(err: BaseException) -> str:
    return str(err).splitlines()[0] if str(err).strip() else type(err).__name__


def load_csv_dataset(path: Path) -> Dataset:
    """Reads and validates a dataset CSV (``morphcomp study export`` writes one).

    Raises:
        MorphcompError: the file is missing or unreadable, or its contents fail :func:`prepare_dataset`.
    """
    path = Path(path)
    try:
        frame = pd.read_csv(path)
    except FileNotFoundError:
        raise MorphcompError(f"no such dataset file: {path}") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as err:
        raise MorphcompError(f"{path}: not a readable CSV dataset ({_first_line(err)})") from None
    return prepare_dataset(frame, source=str(path))


def load_parquet_dataset(path: Path) -> Dataset:
    """Reads and validates a dataset in Parquet (``morphcomp study export --out data.parquet``).

    Raises:
        MorphcompError: the file is missing or unreadable, or its contents fail :func:`prepare_dataset`.
    """
    import pyarrow

    path = Path(path)
    try:
        frame = pd.read_parquet(path)
    except FileNotFoundError:
        raise MorphcompError(f"no such dataset file: {path}") from None
    except (OSError, ValueError, pyarrow.ArrowException) as err:
        raise MorphcompError(f"{path}: not a readable Parquet dataset ({_first_line(err)})") from None
    return prepare_dataset(frame, source=str(path))


def load_study_dataset(study_dir: Path) -> Dataset:
    """The dataset of a study directory (its done runs), validated."""
    return prepare_dataset(study_rows.study_frame(Path(study_dir)), source=str(study_dir))


def load_dataset(path: Path) -> Dataset:
    """A study directory's dataset, a Parquet file's (by its ``.parquet`` suffix), or a CSV's."""
    path = Path(path)
    if path.is_dir():
        return load_study_dataset(path)
    if path.suffix.lower() == ".parquet":
        return load_parquet_dataset(path)
    return load_csv_dataset(path)
