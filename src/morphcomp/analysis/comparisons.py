"""Comparisons beyond the paper's regression: of two models, two designs, two datasets, and two
simulators.

- :func:`interaction_comparison` fits the paper's model and the model with a composite × x2
  interaction, side by side, for a design (such as ``studies/control-sweep.toml``) in which x2
  varies independently of the body; :func:`controller_means` gives such a sweep's mean outcome
  over bodies per controller, with its t-interval.
- :func:`design_comparison` sets that design's β2 beside the β2 of a confounded design (the
  paper's, one controller size), with the difference and its normal-approximation p.
- :func:`paired_comparison` pairs the runs two datasets share (same body, task, controller and
  seed), e.g. one preset against another, or a run repeated in a batch of another size.
- :func:`transfer_summary` sets, per task, the training backend's fitness beside the same best
  policies' fitness in real EvoGym (the ``[outcomes] transfer`` group): means, the paired
  difference with its CI, Pearson and Spearman correlations and the ratio kept.

docs/analysis.md gives the formulas and the commands (``morphcomp analyze --interaction-comparison``,
``--confounded``, ``--paired``, ``--transfer``, ``--sweep-figure``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from morphcomp.analysis.ols import fit_ols
from morphcomp.dataset.validated import Dataset, X2Column
from morphcomp.errors import MorphcompError

# --------------------------------------------------------------------------------------------------
# Interaction model


def interaction_comparison(dataset: Dataset, *, x2: X2Column = "log2_flops") -> pd.DataFrame:
    """The paper's model and the interaction model, per task, side by side.

    The paper's model is ``fitness ~ composite + x2``. The interaction model adds ``composite·x2``
    with both predictors centred at their task means, so that its β2 is the slope of x2 at the mean
    composite (and β1 that of composite at the mean x2), comparable with the paper's β2; uncentred,
    β2 would be the slope at composite = 0, outside the data. Centring changes no fitted value, R²
    or interaction coefficient.

    Returns:
        One row per task × model (``paper``, ``interaction``): ``n``, ``r2``, ``r2_adj``, ``beta2``
        with ``beta2_ci_low`` / ``beta2_ci_high`` / ``beta2_p``, ``beta3`` (the interaction; NaN
        for the paper's model) with its interval and p, ``corr_composite_x2`` (Pearson r of the
        two predictors: near ±1 they are confounded), ``se_kind`` (OLS, or clustered by body where
        bodies repeat: :func:`morphcomp.analysis.regression.fit_ols`) and ``note`` (the fit's warnings).
    """
    rows = []
    for task in dataset.tasks:
        frame = dataset.task_frame(task).copy()
        centred = {f"{c}_centred": c for c in ("composite", x2)}
        for name, column in centred.items():
            frame[name] = frame[column] - frame[column].mean()
        c1, c2 = centred
        fits = {
            "paper": fit_ols(frame, "fitness", ("composite", x2)),
            "interaction": fit_ols(frame, "fitness", (c1, c2), interaction=(c1, c2)),
        }
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = float(frame["composite"].corr(frame[x2]))  # NaN where either is constant
        for model, fit in fits.items():
            row: dict[str, object] = {
                "task": task, "model": model, "n": fit.n, "corr_composite_x2": corr, "se_kind": fit.se_kind,
            }  # fmt: skip
            row["r2"] = math.nan if fit.r2 is None else fit.r2
            row["r2_adj"] = math.nan if fit.r2_adj is None else fit.r2_adj
            for name, index in (("beta2", 2), ("beta3", 3)):
                values = [math.nan] * 4
                if fit.ok and index < len(fit.terms):
                    assert fit.params is not None and fit.ci95 is not None and fit.p is not None
                    lo, hi = fit.ci95[index]
                    values = [
                        fit.params[index],
                        *(math.nan if v is None else v for v in (lo, hi, fit.p[index])),
                    ]
                row.update(
                    dict(zip((name, f"{name}_ci_low", f"{name}_ci_high", f"{name}_p"), values, strict=True))
                )
            row["note"] = "; ".join(fit.warnings)
            rows.append(row)
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class DesignComparison:
    """One task's β2 of the paper's model in a design where x2 varies within a body (``free``)
    against a design where it moves only with the body (``confounded``).

    Attributes:
        task: the task.
        free_n, confounded_n: runs in each fit.
        shared_bodies: bodies of the free design left out of the confounded fit, so that the two
            fits share no body.
        free_corr, confounded_corr: Pearson r of composite and x2 in each (near ±1: confounded).
        free_beta2, confounded_beta2: β2 of ``fitness ~ composite + x2`` in each.
        free_se, confounded_se: their standard errors (clustered by body where bodies repeat).
        free_se_kind, confounded_se_kind: which (``OlsFit.se_kind``).
        difference: ``free_beta2 − confounded_beta2``.
        difference_se: ``√(free_se² + confounded_se²)``: the fits share no body, so no run.
        p: two-sided normal p-value of ``difference / difference_se`` (NaN where that SE is 0).
    """

    task: str
    free_n: int
    confounded_n: int
    shared_bodies: int
    free_corr: float
    confounded_corr: float
    free_beta2: float
    confounded_beta2: float
    free_se: float
    confounded_se: float
    free_se_kind: str
    confounded_se_kind: str
    difference: float
    difference_se: float
    p: float


def design_comparison(
    free: Dataset, confounded: Dataset, *, x2: X2Column = "log2_flops"
) -> dict[str, DesignComparison]:
    """β2 of the paper's model in two designs, per task that both have and both fit.

    The confounded fit leaves out the bodies the free design also trains (``studies/control-sweep.toml``
    repeats 27 of the reproduction's bodies, one of its runs per body the same configuration), so
    that the two estimates come from disjoint runs and the SE of their difference is the root sum
    of squares. The free design's runs of one body share that body's effect, so its SE is
    clustered by body (:func:`morphcomp.analysis.regression.fit_ols`); the confounded design's, one run per
    body, is OLS's.

    Args:
        free: a design in which x2 varies within each body (``studies/control-sweep.toml``).
        confounded: one in which x2 moves only through the body (the paper's, one controller size).
        x2: the control-complexity regressor.
    """
    out = {}
    for task in free.tasks:
        if task not in confounded.tasks:
            continue
        free_frame, confounded_frame = free.task_frame(task), confounded.task_frame(task)
        shared = 0
        if "body_key" in free_frame and "body_key" in confounded_frame:
            repeated = confounded_frame["body_key"].isin(set(free_frame["body_key"]))
            shared = int(confounded_frame.loc[repeated, "body_key"].nunique())
            confounded_frame = confounded_frame[~repeated]
        frames = (free_frame, confounded_frame)
        fits = [fit_ols(frame, "fitness", ("composite", x2)) for frame in frames]
        if not all(fit.ok for fit in fits):
            continue
        (b_free, b_conf), (se_free, se_conf) = (
            [float(getattr(f, a)[2]) for f in fits] for a in ("params", "se")
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = [float(frame["composite"].corr(frame[x2])) for frame in frames]
        difference, difference_se = b_free - b_conf, math.hypot(se_free, se_conf)
        p = math.erfc(abs(difference / difference_se) / math.sqrt(2)) if difference_se > 0 else math.nan
        out[task] = DesignComparison(
            task=task, free_n=fits[0].n, confounded_n=fits[1].n, shared_bodies=shared, free_corr=corr[0],
            confounded_corr=corr[1], free_beta2=b_free, confounded_beta2=b_conf, free_se=se_free,
            confounded_se=se_conf, free_se_kind=fits[0].se_kind, confounded_se_kind=fits[1].se_kind,
            difference=difference, difference_se=difference_se, p=p,
        )  # fmt: skip
    return out


def _paired_t_interval(differences: np.ndarray) -> tuple[float, float]:
    """The 95 % t interval of the mean of paired differences, ``mean ± t(0.975, n−1)·sd/√n``; NaN
    with fewer than 2."""
    from scipy import stats

    n = len(differences)
    if n < 2:
        return (math.nan, math.nan)
    half = stats.t.ppf(0.975, n - 1) * differences.std(ddof=1) / math.sqrt(n)
    return (float(differences.mean() - half), float(differences.mean() + half))


def json_object(summary: object) -> dict[str, object]:
    """A summary dataclass as a JSON object, NaN as null (strict JSON)."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in asdict(summary).items()}


# --------------------------------------------------------------------------------------------------
# Paired comparison: the same runs (body, task, controller, seed) in two datasets

PAIR_KEYS = ("body_key", "task", "controller", "seed")
"""What makes a run of one dataset the same configuration as a run of another."""


@dataclass(frozen=True)
class PairedComparison:
    """One task's fitness of the runs two datasets share (:data:`PAIR_KEYS`), e.g. two presets.

    Attributes:
        task: the task.
        n: shared runs.
        runs, other_runs: the task's runs in each dataset (the shared ones and the others).
        mean, other_mean: mean fitness over the shared runs, here and in the other dataset.
        difference: mean of ``fitness − other fitness``.
        difference_ci_low, difference_ci_high: its 95 % paired-t interval (NaN with fewer than 2).
        better, worse, ties: runs where this dataset's fitness is higher, lower, equal.
        largest_difference: the largest ``|fitness − other fitness|`` (0: every pair identical).
    """

    task: str
    n: int
    runs: int
    other_runs: int
    mean: float
    other_mean: float
    difference: float
    difference_ci_low: float
    difference_ci_high: float
    better: int
    worse: int
    ties: int
    largest_difference: float


def paired_comparison(dataset: Dataset, other: Dataset) -> dict[str, PairedComparison]:
    """Per task, the fitness of the runs both datasets hold, paired run by run.

    Raises:
        MorphcompError: a dataset lacks a column of :data:`PAIR_KEYS`, or no run is in both.
    """

    keys = list(PAIR_KEYS)
    frames = []
    for d in (dataset, other):
        if missing := [c for c in PAIR_KEYS if c not in d.frame]:
            raise MorphcompError(f"{d.source}: no {', '.join(missing)} column, so its runs cannot be paired")
        frame = d.frame.astype({key: str for key in keys})  # a seed read as text in one file still pairs
        if frame.duplicated(keys).any():
            raise MorphcompError(
                f"{d.source} holds several runs of one body, task, controller and seed (of several presets "
                "or algorithms?), so a run cannot be paired with one other: give one preset and algorithm"
            )
        frames.append(frame)
    both = frames[0].merge(frames[1], on=keys, suffixes=("", "_other"))
    if both.empty:
        raise MorphcompError(
            f"no run of {dataset.source} is in {other.source} (same {', '.join(PAIR_KEYS)}): nothing to pair"
        )
    out = {}
    for task, rows in both.groupby("task", sort=False):
        here, there = rows["fitness"].to_numpy(float), rows["fitness_other"].to_numpy(float)
        difference, n = here - there, len(rows)
        ci = _paired_t_interval(difference)
        out[str(task)] = PairedComparison(
            task=str(task), n=n, runs=int((frames[0]["task"] == task).sum()),
            other_runs=int((frames[1]["task"] == task).sum()), mean=float(here.mean()), other_mean=float(there.mean()),
            difference=float(difference.mean()), difference_ci_low=ci[0], difference_ci_high=ci[1],
            better=int((difference > 0).sum()), worse=int((difference < 0).sum()),
            ties=int((difference == 0).sum()), largest_difference=float(np.abs(difference).max()),
        )  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------------
# Transfer: the training backend's fitness against the same policies' fitness in real EvoGym

OWN_GOALS_COLUMN = "evogym_own_goals_fitness"
"""The transfer group's EvoGym fitness with EvoGym's own goal draws instead of the episodes' goal
sequences: another value only on a task whose goals are random (BidirectionalWalker-v0)."""


@dataclass(frozen=True)
class TransferSummary:
    """How one task's fitness carries over from the training backend to real EvoGym.

    Attributes:
        task: the task.
        n: runs with both fitness values finite.
        fitness_mean: mean training-backend fitness of those runs.
        evogym_mean: mean EvoGym fitness of the same runs.
        difference: mean of ``evogym_fitness − fitness`` (negative: EvoGym gives less).
        difference_ci_low, difference_ci_high: its 95 % confidence interval (paired t), NaN with
            fewer than 2 runs.
        pearson: Pearson correlation of the two fitness values.
        spearman: Spearman rank correlation (does EvoGym rank the runs as the training backend did).
        ratio_runs: runs with a positive training fitness, where the ratio is defined.
        ratio_median: median of ``evogym_fitness / fitness`` over those runs.
        kept_80: share of those runs whose EvoGym fitness is at least 80 % of their training fitness.
    """

    task: str
    n: int
    fitness_mean: float
    evogym_mean: float
    difference: float
    difference_ci_low: float
    difference_ci_high: float
    pearson: float
    spearman: float
    ratio_runs: int
    ratio_median: float
    kept_80: float


def transfer_summary(
    dataset: Dataset, *, evogym_column: str = "evogym_fitness"
) -> dict[str, TransferSummary]:
    """Per task, the training backend's fitness against the EvoGym re-evaluation of the same runs.

    Args:
        dataset: a study's dataset with the ``evogym_fitness`` column (``[outcomes] transfer = true``).
        evogym_column: the EvoGym fitness to compare with: ``evogym_fitness``, the transfer group's
            re-evaluation of the same best policy on the episodes the fitness was measured on
            (docs/outcomes.md), or :data:`OWN_GOALS_COLUMN`.

    Raises:
        MorphcompError: the dataset has no ``evogym_column``.
    """
    from scipy import stats

    if evogym_column not in dataset.frame:
        raise MorphcompError(
            f"{dataset.source}: no {evogym_column} column; run the study with [outcomes] transfer = true"
        )
    summaries = {}
    for task in dataset.tasks:
        frame = dataset.task_frame(task)
        both = frame[["fitness", evogym_column]].apply(pd.to_numeric, errors="coerce")
        both = both[np.isfinite(both).all(axis=1)]
        fast, evogym = both["fitness"].to_numpy(float), both[evogym_column].to_numpy(float)
        n = len(both)
        difference = evogym - fast
        ci = _paired_t_interval(difference)
        varied = n >= 3 and np.ptp(fast) > 0 and np.ptp(evogym) > 0
        positive = fast > 0
        ratio = evogym[positive] / fast[positive]
        summaries[task] = TransferSummary(
            task=task,
            n=n,
            fitness_mean=float(fast.mean()) if n else math.nan,
            evogym_mean=float(evogym.mean()) if n else math.nan,
            difference=float(difference.mean()) if n else math.nan,
            difference_ci_low=ci[0],
            difference_ci_high=ci[1],
            pearson=float(stats.pearsonr(fast, evogym)[0]) if varied else math.nan,
            spearman=float(stats.spearmanr(fast, evogym)[0]) if varied else math.nan,
            ratio_runs=int(positive.sum()),
            ratio_median=float(np.median(ratio)) if len(ratio) else math.nan,
            kept_80=float((ratio >= 0.8).mean()) if len(ratio) else math.nan,
        )
    return summaries


def own_goals_transfer_summary(dataset: Dataset) -> dict[str, TransferSummary]:
    """:func:`transfer_summary` against EvoGym's own goal draws, for the tasks whose goals are random
    (elsewhere that column repeats ``evogym_fitness``); empty without the column or such a task."""
    from morphcomp.tasks import has_random_goals

    if OWN_GOALS_COLUMN not in dataset.frame:
        return {}
    summaries = transfer_summary(dataset, evogym_column=OWN_GOALS_COLUMN)
    return {task: summary for task, summary in summaries.items() if has_random_goals(task)}


def controller_means(frame: pd.DataFrame, outcome: str = "fitness") -> pd.DataFrame:
    """Per task and controller: the mean log2 FLOPs, the mean ``outcome`` over bodies, and its 95 %
    t-interval (bodies as the replicates; one run per body and controller, NaN outcomes left out).

    Columns: task, controller, n, log2_flops, mean, ci_low, ci_high.
    """
    from scipy import stats

    if outcome not in frame.columns:
        raise MorphcompError(f"the dataset has no column {outcome!r}; pick one with --outcome")
    rows = []
    for (task, controller), group in frame.dropna(subset=[outcome]).groupby(
        ["task", "controller"], sort=False
    ):
        values = group[outcome].to_numpy(float)
        n = len(values)
        mean = float(values.mean())
        # One body gives no spread to estimate, so no interval.
        half = float(stats.t.ppf(0.975, n - 1) * values.std(ddof=1) / np.sqrt(n)) if n > 1 else math.nan
        rows.append(
            {
                "task": task,
                "controller": controller,
                "n": n,
                "log2_flops": float(group["log2_flops"].mean()),
                "mean": mean,
                "ci_low": mean - half,
                "ci_high": mean + half,
            }
        )
    return pd.DataFrame(rows).sort_values(["task", "log2_flops"], kind="stable").reset_index(drop=True)
