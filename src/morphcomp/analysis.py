"""The analysis of a study: its dataset, the paper's per-task regression, and the sensitivity analysis.

The paper (§5, Table 2) fits, per task, ``fitness = β0 + β1·x1 + β2·x2`` by ordinary least squares,
with x1 the composite morphological complexity and x2 the control complexity (log2 FLOPs of the
actor's forward pass). :func:`analyze` reproduces that with statsmodels and adds what a reviewer
asks for: standard errors, 95% confidence intervals, p-values, adjusted R², N and standardised
coefficients. The sensitivity analysis (§5.2) summarises FLOPs and fitness per level of each metric,
tests the level effect (Kruskal–Wallis), and fits fitness on the four normalised metrics plus
log2 FLOPs so that each metric's contribution is a number.

A fit that would be meaningless (too few runs, a constant or collinear predictor) is refused: its
numbers are ``None`` and its warnings say why and what to change.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import pandas as pd

from morphcomp import store as study_store
from morphcomp.errors import MorphcompError
from morphcomp.metrics import METRIC_NAMES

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


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's Table 2 (its values as printed; the paper gives no SE or N)."""

    beta0: float
    beta1: float
    beta2: float
    r2: float


PAPER_REGRESSION: dict[str, PaperRow] = {
    "Walker": PaperRow(beta0=-7.169022, beta1=0.605433, beta2=0.581487, r2=0.193674),
    "BidirectionalWalker": PaperRow(beta0=0.512562, beta1=0.194687, beta2=0.084043, r2=0.026908),
    "ObstacleTraverser": PaperRow(beta0=-1.829218, beta1=0.127625, beta2=0.141235, r2=0.194629),
}


def paper_row(task: str) -> PaperRow | None:
    """The paper's row for ``task`` (``Walker-v0`` matches ``Walker``), or None if it has none."""
    return PAPER_REGRESSION.get(re.sub(r"-v\d+$", "", task))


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

    needed = ["fitness", "composite", "flops"]
    incomplete = frame[needed].isna().any(axis=1)
    if incomplete.any():
        counts = ", ".join(f"{c} {int(frame[c].isna().sum())}" for c in needed if frame[c].isna().any())
        notes.append(f"dropped {int(incomplete.sum())} of {len(frame)} rows with missing values ({counts})")
        frame = frame[~incomplete].reset_index(drop=True)
        if len(frame) == 0:
            raise MorphcompError(f"{source}: no row has fitness, composite and FLOPs all filled in")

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
    return Dataset(frame=frame, source=source, notes=tuple(notes))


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
    return prepare_dataset(study_store.load_dataset(Path(study_dir)), source=str(study_dir))


def load_dataset(path: Path) -> Dataset:
    """A study directory's dataset, a Parquet file's (by its ``.parquet`` suffix), or a CSV's."""
    path = Path(path)
    if path.is_dir():
        return load_study_dataset(path)
    if path.suffix.lower() == ".parquet":
        return load_parquet_dataset(path)
    return load_csv_dataset(path)


# --------------------------------------------------------------------------------------------------
# Regression


def none_if_nan(value: float) -> float | None:
    """``value`` as a float, or None where it is NaN or infinite (printed as "-", stored as null)."""
    value = float(value)
    return None if math.isnan(value) or math.isinf(value) else value


@dataclass(frozen=True)
class OlsFit:
    """An OLS fit of one response on named terms. Every number is None when the fit was refused.

    Attributes:
        response: the response column.
        terms: ``"const"`` then the predictors (an interaction is named ``"a:b"``).
        n: number of runs.
        params: the coefficients β0, β1, ... in ``terms`` order.
        se: their standard errors.
        ci95: their 95% confidence intervals (t distribution, n - k degrees of freedom).
        p: their two-sided p-values (t test of β = 0).
        standardized: ``β_j · sd(x_j) / sd(y)`` for each non-constant term (None for ``const``): the
            change in y, in standard deviations, per standard deviation of x_j.
        r2: R²; None when the response is constant.
        r2_adj: adjusted R².
        warnings: why a fit was refused, or why its numbers need care.
        se_kind: which standard errors: ``"OLS"``, or ``"clustered by body (G bodies)"`` where the
            runs hold several runs of one body (statsmodels' cluster-robust covariance, CR1, with
            t on G - 1 degrees of freedom).
    """

    response: str
    terms: tuple[str, ...]
    n: int
    params: tuple[float, ...] | None = None
    se: tuple[float | None, ...] | None = None
    ci95: tuple[tuple[float | None, float | None], ...] | None = None
    p: tuple[float | None, ...] | None = None
    standardized: tuple[float | None, ...] | None = None
    r2: float | None = None
    r2_adj: float | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)
    se_kind: str = "OLS"

    @property
    def ok(self) -> bool:
        """Whether the fit was made (its numbers are not None)."""
        return self.params is not None

    def predict(self, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        """The fitted value at the predictor values ``columns`` (arrays of one shape), keyed by term."""
        if self.params is None:
            raise ValueError("the fit was refused; it has no coefficients")
        total = np.full(np.shape(next(iter(columns.values()))), self.params[0], dtype=float)
        for term, beta in zip(self.terms[1:], self.params[1:], strict=True):
            factors = term.split(":")
            total = total + beta * np.prod([np.asarray(columns[f], dtype=float) for f in factors], axis=0)
        return total

    def to_json(self) -> dict[str, Any]:
        """``{"terms", "beta0", "beta1", ..., "r2", "r2_adj", "n", "se", "ci95", "p", "standardized",
        "warnings"}``; numbers are null where the fit was refused or a value is undefined."""
        out: dict[str, Any] = {"terms": list(self.terms)}
        for i in range(len(self.terms)):
            out[f"beta{i}"] = None if self.params is None else self.params[i]
        out.update(
            r2=self.r2,
            r2_adj=self.r2_adj,
            n=self.n,
            se=None if self.se is None else list(self.se),
            ci95=None if self.ci95 is None else [list(pair) for pair in self.ci95],
            p=None if self.p is None else list(self.p),
            standardized=None if self.standardized is None else list(self.standardized),
            se_kind=self.se_kind,
            warnings=list(self.warnings),
        )
        return out


def _is_constant(values: np.ndarray) -> bool:
    return bool(np.ptp(values) <= _CONSTANT_RTOL * max(1.0, float(np.abs(values).max())))


def body_clusters(frame: pd.DataFrame) -> np.ndarray | None:
    """Each run's body as a cluster code, where some body has several runs (seeds, controller sizes);
    None where every run has a body of its own or the frame names no body (``body_key`` or ``body``)."""
    column = next((c for c in ("body_key", "body") if c in frame), None)
    if column is None or frame[column].isna().any():
        return None
    codes, uniques = pd.factorize(frame[column])
    return codes if len(uniques) < len(frame) else None


def fit_ols(
    frame: pd.DataFrame,
    response: str,
    predictors: Sequence[str],
    *,
    interaction: tuple[str, str] | None = None,
    constant_hints: Mapping[str, str] | None = None,
    cluster_by_body: bool = True,
) -> OlsFit:
    """Fits ``response ~ const + predictors [+ a:b]`` by OLS (statsmodels), or refuses with reasons.

    A fit is refused when there are fewer runs than coefficients plus one (no residual degree of
    freedom, so no standard error), when a predictor is constant, or when the predictors are
    collinear. It is made with a warning when there are fewer than
    :data:`RUNS_PER_COEFFICIENT` runs per coefficient, when the response is constant, or when the
    residuals are all zero.

    Where the runs hold several runs of one body (:func:`body_clusters`), they share that body's
    effect and are not independent: the standard errors, intervals and p-values are then
    statsmodels' cluster-robust ones, clustered by body (``OlsFit.se_kind`` says so); the
    coefficients are OLS's either way.

    Args:
        frame: the runs.
        response: the response column.
        predictors: predictor columns.
        interaction: two predictors whose product is added as the term ``"a:b"``.
        constant_hints: per predictor, a sentence added to the warning when it is constant.
        cluster_by_body: cluster the standard errors by body where bodies repeat.
    """
    import statsmodels.api as sm
    from scipy import stats

    columns = {name: frame[name].to_numpy(dtype=float) for name in predictors}
    if interaction is not None:
        a, b = interaction
        columns[f"{a}:{b}"] = columns[a] * columns[b]
    terms = ("const", *columns)
    n, k = len(frame), len(terms)
    y = frame[response].to_numpy(dtype=float)
    refused: list[str] = []
    if n < k + 1:
        refused.append(
            f"N = {n} runs is too few to fit {k} coefficients (at least {k + 1} are needed for standard "
            "errors); add bodies, controllers or seeds"
        )
    for name, values in columns.items():
        if n and _is_constant(values):
            hint = (constant_hints or {}).get(name, "")
            refused.append(
                f"{name} is constant ({values[0]:.6g}) across all {n} runs, so its coefficient cannot be "
                f"estimated{'; ' + hint if hint else ''}"
            )
    design = np.column_stack([np.ones(n), *columns.values()]) if n else np.zeros((0, k))
    if not refused and np.linalg.matrix_rank(design) < k:
        refused.append(
            f"the predictors {', '.join(columns)} are collinear (design rank "
            f"{np.linalg.matrix_rank(design)} < {k}), so their effects cannot be separated"
        )
    if refused:
        return OlsFit(response=response, terms=terms, n=n, warnings=tuple(refused))

    notes: list[str] = []
    if n < RUNS_PER_COEFFICIENT * k:
        notes.append(
            f"only N = {n} runs for {k} coefficients (fewer than {RUNS_PER_COEFFICIENT} per coefficient): "
            "estimates are unstable and standard errors unreliable"
        )
    clusters = body_clusters(frame) if cluster_by_body else None
    groups = 0 if clusters is None else int(clusters.max()) + 1
    if clusters is not None and groups < 3:
        notes.append(f"only {groups} bodies: the standard errors are OLS's, too few bodies to cluster by")
        clusters = None
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # statsmodels warns (divide by zero) for an exact fit; that case is reported below instead.
        warnings.simplefilter("ignore", RuntimeWarning)
        if clusters is None:
            result = sm.OLS(y, design).fit()
            dof = n - k
        else:
            result = sm.OLS(y, design).fit(cov_type="cluster", cov_kwds={"groups": clusters}, use_t=True)
            dof = groups - 1
        params = np.asarray(result.params, dtype=float)
        se = np.asarray(result.bse, dtype=float)
        half = stats.t.ppf(0.975, dof) * se
        with np.errstate(divide="ignore", invalid="ignore"):
            t_values = params / se
        p = 2 * stats.t.sf(np.abs(t_values), dof)
        ssr, tss = float(result.ssr), float(np.sum((y - y.mean()) ** 2))
    y_constant = _is_constant(y)
    if y_constant:
        notes.append(f"{response} is constant, so R² and standardised coefficients are undefined")
    elif ssr <= 1e-20 * tss:
        notes.append("the runs lie exactly on the fitted plane (zero residuals): SE, CI and p are degenerate")
    sd_y = float(np.std(y, ddof=1))
    standardized = (
        None,
        *(
            None if y_constant else none_if_nan(beta * np.std(values, ddof=1) / sd_y)
            for beta, values in zip(params[1:], columns.values(), strict=True)
        ),
    )
    r2 = None if y_constant else 1.0 - ssr / tss
    return OlsFit(
        response=response,
        terms=terms,
        n=n,
        params=tuple(float(v) for v in params),
        se=tuple(none_if_nan(v) for v in se),
        ci95=tuple((none_if_nan(b - h), none_if_nan(b + h)) for b, h in zip(params, half, strict=True)),
        p=tuple(none_if_nan(v) for v in p),
        standardized=standardized,
        r2=r2,
        r2_adj=None if r2 is None else 1.0 - (1.0 - r2) * (n - 1) / (n - k),
        warnings=tuple(notes),
        se_kind="OLS" if clusters is None else f"clustered by body ({groups} bodies)",
    )


_X2_HINT = (
    "every run has the same controller and the same observation/action sizes; vary the controller "
    "hidden sizes in the study spec"
)


def available_outcomes(frame: pd.DataFrame) -> list[str]:
    """The columns of ``frame`` that :func:`regress` can take as its outcome, in column order."""
    return [
        column
        for column in frame.columns
        if column in ("fitness", "final_return", "evogym_fitness", "transfer_ratio", *ENERGY_OUTCOMES)
        or (column.startswith("robustness_") and column not in ROBUSTNESS_SETTINGS)
    ]


def select_outcome(dataset: Dataset, outcome: str) -> tuple[Dataset, tuple[str, ...]]:
    """The dataset's rows that have a value of ``outcome``, and a note of any rows dropped.

    A NaN outcome is one that is undefined for that run (e.g. the cost of transport of a robot that
    did not move forward, docs/outcomes.md), so the row is left out of that outcome's fit; the note
    counts them and gives the commonest reason where the dataset has a ``<outcome>_reason`` column.

    Raises:
        MorphcompError: the dataset has no such outcome column (the message lists those it has), a
            value is not a number, or no row has a value.
    """
    available = available_outcomes(dataset.frame)
    if outcome not in available:
        hint = ""
        if outcome in (*ENERGY_OUTCOMES, "evogym_fitness", "transfer_ratio") or outcome.startswith(
            "robustness_"
        ):
            group = "energy" if outcome in ENERGY_OUTCOMES else "robustness"
            group = "transfer" if outcome in ("evogym_fitness", "transfer_ratio") else group
            hint = f" (a study computes it with [outcomes] {group} = true in its spec)"
        raise MorphcompError(
            f"unknown outcome {outcome!r}{hint}; {dataset.source} has: {', '.join(available)}"
        )
    frame = dataset.frame.copy()
    frame[outcome] = _numeric(frame, outcome, dataset.source)
    missing = frame[outcome].isna()
    if not missing.any():
        return replace(dataset, frame=frame), ()
    if missing.all():
        raise MorphcompError(f"{dataset.source}: no run has a value of {outcome!r} (every one is NaN)")
    note = f"{outcome}: dropped {int(missing.sum())} of {len(frame)} rows where it is undefined (NaN)"
    reasons = frame.loc[missing, f"{outcome}_reason"] if f"{outcome}_reason" in frame else None
    if reasons is not None and reasons.notna().any():
        reason = reasons.dropna().astype(str).mode().iloc[0]
        note += f", most often because {reason}"
    kept = frame[~missing].reset_index(drop=True)
    return replace(dataset, frame=kept), (note,)


def regress(
    dataset: Dataset, *, x2: X2Column = "log2_flops", interaction: bool = False, outcome: str = "fitness"
) -> dict[str, OlsFit]:
    """The paper's regression per task: ``outcome ~ composite + x2`` (``+ composite:x2``).

    ``outcome`` is fitness (the paper's) or any column of :func:`available_outcomes`; the rows of a
    task with a NaN outcome are left out (see :func:`select_outcome`).
    """
    if x2 not in get_args(X2Column):
        raise MorphcompError(f"unknown x2 {x2!r}: choose one of {', '.join(get_args(X2Column))}")
    dataset, _ = select_outcome(dataset, outcome)
    return {
        task: fit_ols(
            dataset.task_frame(task),
            outcome,
            ("composite", x2),
            interaction=("composite", x2) if interaction else None,
            constant_hints={x2: _X2_HINT, "composite": "every run has the same composite complexity"},
        )
        for task in dataset.tasks
    }


# --------------------------------------------------------------------------------------------------
# Sensitivity


@dataclass(frozen=True)
class BoxStats:
    """Five-number summary, mean and count of one group (what a box plot shows)."""

    n: int
    minimum: float
    q1: float
    median: float
    q3: float
    maximum: float
    mean: float

    @classmethod
    def of(cls, values: np.ndarray) -> BoxStats:
        q = np.quantile(values, [0.0, 0.25, 0.5, 0.75, 1.0])
        return cls(len(values), *(float(v) for v in q), float(np.mean(values)))

    def to_json(self) -> dict[str, float | int]:
        return {
            "n": self.n,
            "min": self.minimum,
            "q1": self.q1,
            "median": self.median,
            "q3": self.q3,
            "max": self.maximum,
            "mean": self.mean,
        }


def _kruskal_p(groups: list[np.ndarray]) -> float | None:
    """Kruskal–Wallis p-value that the groups share a distribution; None where it is undefined."""
    from scipy import stats

    groups = [g for g in groups if len(g)]
    if len(groups) < 2 or _is_constant(np.concatenate(groups)):
        return None
    return none_if_nan(stats.kruskal(*groups).pvalue)


@dataclass(frozen=True)
class MetricSensitivity:
    """log2 FLOPs and the outcome per level of one metric, within one task.

    Attributes:
        metric: the metric name.
        levels: the levels present (sorted).
        log2_flops: summary of log2 FLOPs at each level.
        response: summary of the outcome (fitness unless ``--outcome`` says otherwise) at each level.
        log2_flops_p: Kruskal–Wallis p-value for a level effect on log2 FLOPs (None if undefined).
        response_p: the same for the outcome.
    """

    metric: str
    levels: tuple[int, ...]
    log2_flops: tuple[BoxStats, ...]
    response: tuple[BoxStats, ...]
    log2_flops_p: float | None
    response_p: float | None

    def to_json(self, outcome: str = "fitness") -> dict[str, Any]:
        return {
            "levels": {
                str(level): {"log2_flops": flops.to_json(), outcome: fit.to_json()}
                for level, flops, fit in zip(self.levels, self.log2_flops, self.response, strict=True)
            },
            "kruskal_p": {"log2_flops": self.log2_flops_p, outcome: self.response_p},
        }


@dataclass(frozen=True)
class TaskSensitivity:
    """The sensitivity analysis of one task: per-metric level summaries and the per-metric
    regression, both of ``outcome``."""

    task: str
    metrics: tuple[MetricSensitivity, ...]
    metric_regression: OlsFit
    outcome: str = "fitness"

    def to_json(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome,
            "metrics": {m.metric: m.to_json(self.outcome) for m in self.metrics},
            "metric_regression": self.metric_regression.to_json(),
        }


def _metric_sensitivity(frame: pd.DataFrame, metric: str, outcome: str) -> MetricSensitivity:
    level_column = f"{metric}_level"
    levels = tuple(sorted(int(v) for v in frame[level_column].unique()))
    groups = [frame[frame[level_column] == level] for level in levels]
    flops = [g["log2_flops"].to_numpy(float) for g in groups]
    response = [g[outcome].to_numpy(float) for g in groups]
    return MetricSensitivity(
        metric=metric,
        levels=levels,
        log2_flops=tuple(BoxStats.of(v) for v in flops),
        response=tuple(BoxStats.of(v) for v in response),
        log2_flops_p=_kruskal_p(flops),
        response_p=_kruskal_p(response),
    )


def metric_regression(frame: pd.DataFrame, outcome: str = "fitness") -> OlsFit:
    """``outcome ~ the four *_norm metrics + log2_flops``; log2_flops is left out (with a warning)
    where it is constant, since the metrics' contributions can still be estimated."""
    predictors: tuple[str, ...] = (*NORM_COLUMNS, "log2_flops")
    dropped = len(frame) > 0 and _is_constant(frame["log2_flops"].to_numpy(float))
    if dropped:
        predictors = NORM_COLUMNS
    fit = fit_ols(frame, outcome, predictors)
    if dropped:
        note = f"log2_flops is constant ({frame['log2_flops'].iloc[0]:.6g}), so it was left out of this fit"
        fit = replace(fit, warnings=(note, *fit.warnings))
    return fit


def sensitivity(dataset: Dataset, outcome: str = "fitness") -> dict[str, TaskSensitivity]:
    """The sensitivity analysis of ``outcome`` per task, on the runs that have a value of it (see
    :func:`select_outcome`); empty when the dataset has no metric columns."""
    if not dataset.has_metrics:
        return {}
    dataset, _ = select_outcome(dataset, outcome)
    out = {}
    for task in dataset.tasks:
        frame = dataset.task_frame(task)
        out[task] = TaskSensitivity(
            task=task,
            metrics=tuple(_metric_sensitivity(frame, metric, outcome) for metric in METRIC_NAMES),
            metric_regression=metric_regression(frame, outcome),
            outcome=outcome,
        )
    return out


# --------------------------------------------------------------------------------------------------
# Outcomes beyond fitness

COST_OUTCOMES = ("cost_of_transport", "effort", "control_energy")
"""The costs a fitness-cost Pareto front is drawn against, in the report's order."""


def pareto_front(frame: pd.DataFrame, *, cost: str, fitness: str = "fitness") -> pd.DataFrame:
    """The runs that no other run dominates: none reaches at least their fitness at most their cost,
    better in one of the two. Rows with a NaN cost or fitness take no part.

    Two runs with the same fitness and cost are both on the front (neither dominates the other).

    Returns:
        The front's rows of ``frame`` (its index kept), from the lowest cost up; along it, fitness
        rises strictly with cost.
    """
    valid = frame[frame[cost].notna() & frame[fitness].notna()]
    # From the cheapest up (the fittest first among equal costs), a run is on the front when it is
    # fitter than every cheaper run: a cheaper or equally cheap run that is at least as fit dominates it.
    ordered = valid.sort_values([cost, fitness], ascending=[True, False], kind="stable")
    keep, best, best_cost = [], -math.inf, math.nan
    for index, run_cost, run_fitness in zip(
        ordered.index, ordered[cost].to_numpy(float), ordered[fitness].to_numpy(float), strict=True
    ):
        if run_fitness > best:
            keep.append(index)
            best, best_cost = run_fitness, run_cost
        elif run_fitness == best and run_cost == best_cost:
            keep.append(index)
    return ordered.loc[keep]


def robustness_ratio_columns(frame: pd.DataFrame) -> list[str]:
    """The robustness ratios of ``frame`` (``robustness_<perturbation>``, not ``_mean`` or baseline)."""
    return [
        column
        for column in available_outcomes(frame)
        if column.startswith("robustness_")
        and not column.endswith("_mean")
        and column != "robustness_baseline"
    ]


# --------------------------------------------------------------------------------------------------
# The whole analysis


@dataclass(frozen=True)
class Analysis:
    """Everything ``morphcomp analyze`` prints and ``morphcomp report`` shows."""

    dataset: Dataset
    x2: X2Column
    interaction: bool
    regression: dict[str, OlsFit]
    sensitivity: dict[str, TaskSensitivity]
    outcome: str = "fitness"
    outcome_notes: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` document (see docs/analysis.md)."""
        paper = {
            task: {"beta0": row.beta0, "beta1": row.beta1, "beta2": row.beta2, "r2": row.r2}
            for task in self.dataset.tasks
            if (row := paper_row(task)) is not None and self.outcome == "fitness"
        }
        return {
            "dataset": {
                "source": self.dataset.source,
                "n": len(self.dataset.frame),
                "tasks": self.dataset.tasks,
                "notes": list(self.dataset.notes),
            },
            "outcome": self.outcome,
            "outcome_notes": list(self.outcome_notes),
            "model": model_formula(self.x2, self.interaction, self.outcome),
            "x2": self.x2,
            "interaction": self.interaction,
            "regression": {task: fit.to_json() for task, fit in self.regression.items()},
            "paper": paper,
            "sensitivity": {task: s.to_json() for task, s in self.sensitivity.items()},
        }


def model_formula(x2: X2Column, interaction: bool, outcome: str = "fitness") -> str:
    """The fitted model as text, e.g. ``fitness ~ composite + log2_flops``."""
    return f"{outcome} ~ composite + {x2}" + (f" + composite:{x2}" if interaction else "")


def analyze(
    dataset: Dataset, *, x2: X2Column = "log2_flops", interaction: bool = False, outcome: str = "fitness"
) -> Analysis:
    """Runs the regression of ``outcome`` (see :func:`regress`) and the sensitivity analysis of
    the same outcome on ``dataset``."""
    _, notes = select_outcome(dataset, outcome)
    return Analysis(
        dataset=dataset,
        x2=x2,
        interaction=interaction,
        regression=regress(dataset, x2=x2, interaction=interaction, outcome=outcome),
        sensitivity=sensitivity(dataset, outcome),
        outcome=outcome,
        outcome_notes=notes,
    )


# --------------------------------------------------------------------------------------------------
# Text


def format_coefficient(value: float | None) -> str:
    """A coefficient as the paper prints it (6 decimals), or with 6 significant digits when it is
    smaller than 0.01 (as β for raw FLOPs is), so that no digit that matters is lost."""
    if value is None:
        return "-"
    return f"{value:.6f}" if value == 0 or abs(value) >= 0.01 else f"{value:.6g}"


def format_number(value: float | None, spec: str = ".6f") -> str:
    """``value`` in ``spec``, or "-" for a value that was not estimated."""
    return "-" if value is None else format(value, spec)


def format_p(value: float | None) -> str:
    """A p-value in 3 significant digits, "<1e-16" below double precision, "-" when not estimated."""
    if value is None:
        return "-"
    return "<1e-16" if value < 1e-16 else f"{value:.3g}"


def paper_comparability(x2: X2Column, interaction: bool) -> str | None:
    """Why the paper's row is not comparable with this model, or None when it is the paper's model."""
    reasons = []
    if x2 != "log2_flops":
        reasons.append(
            "the paper's x2 is log2 FLOPs, so its β0 and β2 are on another scale than with x2 = flops"
        )
    if interaction:
        reasons.append("the paper's model has no interaction term, so its β0-β2 mean something else here")
    return "; ".join(reasons) or None


def format_table(analysis: Analysis) -> list[str]:
    """The paper's Table 2 layout, each task's row followed by the paper's."""
    extra = ["β3"] if analysis.interaction else []
    header = ["Task", "β0", "β1", "β2", *extra, "R²", "N"]
    widths = [24] + [13] * (len(header) - 2) + [6]
    lines = [
        "".join(
            f"{h:<{w}}" if i == 0 else f"{h:>{w}}"
            for i, (h, w) in enumerate(zip(header, widths, strict=True))
        )
    ]
    for task, fit in analysis.regression.items():
        k = len(fit.terms)
        cells = [format_coefficient(None if fit.params is None else fit.params[i]) for i in range(k)]
        cells += [format_number(fit.r2), str(fit.n)]
        lines.append(f"{task:<24}" + "".join(f"{c:>{w}}" for c, w in zip(cells, widths[1:], strict=True)))
        row = paper_row(task) if analysis.outcome == "fitness" else None  # the paper regresses fitness
        if row is not None:
            # β0 is left out: it is not comparable (see paper_verdicts).
            paper = ["-", f"{row.beta1:.6f}", f"{row.beta2:.6f}", *(["-"] * len(extra))]
            paper += [f"{row.r2:.6f}", "-"]
            lines.append(
                f"{'  paper':<24}" + "".join(f"{c:>{w}}" for c, w in zip(paper, widths[1:], strict=True))
            )
    return lines


@dataclass(frozen=True)
class PaperVerdict:
    """One coefficient of ours against the paper's Table 2.

    Attributes:
        term: ``β0 const``, ``β1 composite`` or ``β2 log2_flops``.
        estimate: ours.
        ci95: our 95 % interval (``None`` ends where it was not estimated).
        paper: the paper's value.
        inside: whether the paper's value lies in our interval (None: no interval).
        same_sign: whether ours has the paper's sign.
        significant: whether ours differs from zero at p < 0.05 (None: no p-value).
        standardized: our standardised coefficient (the paper reports none).
        not_comparable: why ours and the paper's measure different things, or None.
    """

    term: str
    estimate: float
    ci95: tuple[float | None, float | None]
    paper: float
    inside: bool | None
    same_sign: bool
    significant: bool | None
    standardized: float | None = None
    not_comparable: str | None = None

    def words(self) -> str:
        """``inside our CI; same sign; ours significant``, or "not estimated" where a value is
        missing; ``not comparable: REASON`` first where the two measure different things."""
        prefix = f"not comparable: {self.not_comparable}; " if self.not_comparable else ""
        return prefix + "; ".join(
            [
                "CI not estimated"
                if self.inside is None
                else "inside our CI"
                if self.inside
                else "outside our CI",
                "same sign" if self.same_sign else "opposite sign",
                "p not estimated"
                if self.significant is None
                else "ours significant"
                if self.significant
                else "ours not significant",
            ]
        )


def x2_span(frame: pd.DataFrame, x2: str = "log2_flops") -> tuple[float, float]:
    """The lowest and highest x2 of a task's runs: the range a β2 is estimated over."""
    values = frame[x2].to_numpy(float)
    return float(values.min()), float(values.max())


def x2_moves_with_the_body_only(frame: pd.DataFrame) -> bool:
    """Whether the runs have one controller architecture, so that x2 varies only through the body's
    observation and action sizes (the paper's design) and β2 is a body effect, not a controller's."""
    return "controller" in frame and frame["controller"].nunique() == 1


def paper_verdicts(analysis: Analysis) -> dict[str, list[PaperVerdict]]:
    """Each task's β1 and β2 against the paper's: is the paper's value inside our 95 % CI, do the
    signs agree, is ours significant (p < 0.05). Only for the paper's model (fitness ~ composite +
    log2_flops, no interaction) and tasks of the paper whose fit was estimated.

    β0 is not compared: it is the prediction at x2 = 0 (1 FLOP), far outside both designs' data, and
    moves by −β2·log2 c under any rescaling c of the FLOP count (actor or actor and critic,
    multiply-adds or FLOPs). β2 is marked not comparable where x2 moves only with the body (one
    controller architecture): it then measures the body's observation and action sizes over a
    fraction of a doubling, not control complexity."""
    if analysis.outcome != "fitness" or paper_comparability(analysis.x2, analysis.interaction) is not None:
        return {}
    verdicts = {}
    for task, fit in analysis.regression.items():
        row = paper_row(task)
        if row is None or not fit.ok:
            continue
        assert fit.params is not None and fit.ci95 is not None and fit.p is not None
        assert fit.standardized is not None
        frame = analysis.dataset.task_frame(task)
        low, high = x2_span(frame, analysis.x2)
        body_only = (
            f"one controller, so log2 FLOPs moves only with the body ({low:.2f} to {high:.2f}, "
            f"{high - low:.2f} doublings)"
            if x2_moves_with_the_body_only(frame)
            else None
        )
        verdicts[task] = []
        for i, paper in ((1, row.beta1), (2, row.beta2)):
            lo, hi = fit.ci95[i]
            estimate, p = fit.params[i], fit.p[i]
            verdicts[task].append(
                PaperVerdict(
                    term=f"β{i} {fit.terms[i]}",
                    estimate=estimate,
                    ci95=(lo, hi),
                    paper=paper,
                    inside=None if lo is None or hi is None else lo <= paper <= hi,
                    same_sign=math.copysign(1, estimate) == math.copysign(1, paper),
                    significant=None if p is None else p < 0.05,
                    standardized=fit.standardized[i],
                    not_comparable=body_only if i == 2 else None,
                )
            )
    return verdicts


def paper_agreement(analysis: Analysis) -> list[str]:
    """The lines of :func:`paper_verdicts`, each task's R² beside the paper's after its βs."""
    lines = []
    for task, verdicts in paper_verdicts(analysis).items():
        lines.append(f"  {task}:")
        for v in verdicts:
            ci = f"[{format_number(v.ci95[0], '.4g')}, {format_number(v.ci95[1], '.4g')}]"
            lines.append(
                f"    {v.term:<16}{format_coefficient(v.estimate):>12} {ci:<22} std. "
                f"{format_number(v.standardized, '.3f'):>7} paper {format_coefficient(v.paper):>10}: {v.words()}"
            )
        row = paper_row(task)
        assert row is not None
        lines.append(
            f"    {'R²':<16}{format_number(analysis.regression[task].r2):>12} {'':<22} paper {row.r2:>10.6f}"
        )
    header = (
        "Against the paper's Table 2 (ours, our 95% CI, our standardised coefficient, the paper's value: "
        "is it inside our CI); β0, the prediction at 1 FLOP, is not compared: it moves by −β2·log2 c "
        "under any rescaling c of the FLOP count"
    )
    return ["", header, *lines] if lines else []


def format_fit(fit: OlsFit, *, indent: str = "  ") -> list[str]:
    """The coefficient table of one fit: estimate, SE, 95% CI, p and standardised coefficient."""
    if not fit.ok:
        return [f"{indent}not estimated: {w}" for w in fit.warnings]
    assert fit.params is not None and fit.se is not None and fit.ci95 is not None and fit.p is not None
    assert fit.standardized is not None
    lines = [
        f"{indent}{'term':<30}{'coef':>13}{'SE':>12}{'95% CI':>28}{'p':>10}{'std. coef':>11}",
    ]
    for i, term in enumerate(fit.terms):
        lo, hi = fit.ci95[i]
        ci = f"[{format_number(lo, '.4g')}, {format_number(hi, '.4g')}]"
        lines.append(
            f"{indent}{f'β{i} {term}':<30}{format_coefficient(fit.params[i]):>13}{format_number(fit.se[i], '.4g'):>12}{ci:>28}"
            f"{format_p(fit.p[i]):>10}{format_number(fit.standardized[i], '.3f'):>11}"
        )
    lines.append(
        f"{indent}R² = {format_number(fit.r2, '.4f')}, adjusted R² = {format_number(fit.r2_adj, '.4f')}, N = {fit.n}"
        f"; SE {fit.se_kind}"
    )
    lines += [f"{indent}warning: {w}" for w in fit.warnings]
    return lines


def _response_notes(analysis: Analysis) -> list[str]:
    """Which fitness the table regresses, where the dataset also holds the EvoGym re-evaluation."""
    if "evogym_fitness" not in analysis.dataset.frame:
        return []
    if analysis.outcome == "fitness":
        return [
            "the table regresses fitness as the training backend measured it; evogym_fitness holds the "
            "same best policies re-evaluated in real EvoGym (--outcome evogym_fitness regresses it, "
            "--transfer compares the two)"
        ]
    if analysis.outcome == "evogym_fitness":
        return ["the table regresses evogym_fitness: each run's best policy re-evaluated in real EvoGym"]
    return []


def format_text(analysis: Analysis) -> str:
    """What ``morphcomp analyze`` prints: the table beside the paper's, then the details."""
    dataset = analysis.dataset
    lines = [
        f"dataset: {dataset.source} ({len(dataset.frame)} runs, {len(dataset.tasks)} tasks)",
        *(f"note: {note}" for note in (*dataset.notes, *analysis.outcome_notes, *_response_notes(analysis))),
        "",
        f"Regression per task (OLS): {model_formula(analysis.x2, analysis.interaction, analysis.outcome)}",
        *format_table(analysis),
    ]
    if (caveat := paper_comparability(analysis.x2, analysis.interaction)) is not None:
        lines.append(f"note: {caveat}")
    lines += paper_agreement(analysis)
    for task, fit in analysis.regression.items():
        lines += ["", f"{task}:", *format_fit(fit)]
    if not analysis.sensitivity:
        lines += ["", "Sensitivity: not available (the dataset has no *_norm metric columns)"]
        return "\n".join(lines)
    outcome = analysis.outcome
    lines += [
        "",
        f"Sensitivity: median {outcome} [runs] per metric level; Kruskal-Wallis p of a level effect",
    ]
    for task, sens in analysis.sensitivity.items():
        columns = sorted(set(range(DERIVED_LEVELS)).union(*(m.levels for m in sens.metrics)))
        p_label = f"p({outcome})"
        lines.append(
            f"{task:<24}"
            + "".join(f"{'level ' + str(level):>14}" for level in columns)
            + f"{p_label:>{max(12, len(p_label) + 2)}}{'p(log2 FLOPs)':>15}"
        )
        for m in sens.metrics:
            by_level = {
                level: f"{fit.median:.4g} [{fit.n}]" for level, fit in zip(m.levels, m.response, strict=True)
            }
            cells = "".join(f"{by_level.get(level, '-'):>14}" for level in columns)
            p_cell = f"{format_p(m.response_p):>{max(12, len(p_label) + 2)}}"
            lines.append(f"  {m.metric:<22}{cells}{p_cell}{format_p(m.log2_flops_p):>15}")
        lines += [
            f"  per-metric regression: {outcome} ~ 4 normalised metrics + log2_flops",
            *format_fit(sens.metric_regression, indent="    "),
        ]
    return "\n".join(lines)
