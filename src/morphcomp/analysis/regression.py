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
from dataclasses import dataclass, replace
from typing import Any, get_args

import numpy as np
import pandas as pd

from morphcomp.analysis.ols import OlsFit, fit_ols, is_constant, none_if_nan
from morphcomp.bodies.metrics import METRIC_NAMES
from morphcomp.dataset.validated import (
    ENERGY_OUTCOMES,
    NORM_COLUMNS,
    ROBUSTNESS_SETTINGS,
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
    if len(groups) < 2 or is_constant(np.concatenate(groups)):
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
    dropped = len(frame) > 0 and is_constant(frame["log2_flops"].to_numpy(float))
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
