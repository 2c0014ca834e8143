"""The analysis of a study's dataset (:mod:`morphcomp.dataset.validated`): the paper's per-task
regression, and the sensitivity analysis. Its text tables are in :mod:`morphcomp.analysis.tables`.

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
from typing import Any, get_args

import numpy as np
import pandas as pd

from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset.validated import (
    _CONSTANT_RTOL,
    ENERGY_OUTCOMES,
    NORM_COLUMNS,
    ROBUSTNESS_SETTINGS,
    RUNS_PER_COEFFICIENT,
    Dataset,
    X2Column,
    _numeric,
)
from morphcomp.errors import MorphcompError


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
