"""Analyses the paper lacks: budget sensitivity, the seed-noise ceiling, transfer to EvoGym, and the
interaction model.

- :func:`budget_sensitivity` refits the paper's per-task regression (:func:`morphcomp.analysis.fit_ols`)
  at every evaluation checkpoint of the learning curves, on the fitness each run had at that step,
  giving β1, β2 and R² against training steps with 95 % confidence intervals;
  :func:`half_budget_conclusions` says whether the conclusions at the final budget (the sign and
  significance of β1 and β2) already hold at half of it. The figure is
  :func:`morphcomp.plots.budget.budget_sensitivity_figure`.
- :func:`noise_ceiling` estimates, from runs that share body × task × controller and differ in
  the seed, the between-seed variance of fitness and from it the highest R² any model of body and
  controller could reach.
- :func:`design_comparison` sets that design's β2 beside the β2 of a confounded design (the
  paper's, one controller size), with the difference and its normal-approximation p.
- :func:`paired_comparison` pairs the runs two datasets share (same body, task, controller and
  seed), e.g. one preset against another, or a run repeated in a batch of another size.
- :func:`transfer_summary` sets, per task, the training backend's fitness beside the same best
  policies' fitness in real EvoGym (the ``[outcomes] transfer`` group): means, the paired
  difference with its CI, Pearson and Spearman correlations and the ratio kept.
- :func:`interaction_comparison` fits the paper's model and the model with a composite × x2
  interaction, side by side, for a design (such as ``studies/control-sweep.toml``) in which x2
  varies independently of the body.

docs/analysis.md gives the formulas and the commands (``morphcomp analyze --budget-sensitivity``,
``--noise-ceiling``, ``--transfer``, ``--interaction-comparison``).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from morphcomp import store as study_store
from morphcomp.analysis import (
    Dataset,
    OlsFit,
    X2Column,
    fit_ols,
    format_number,
    format_p,
    load_dataset,
    model_formula,
    none_if_nan,
)
from morphcomp.errors import MorphcompError

Statistic = Literal["best", "last"]
STATISTICS: tuple[Statistic, ...] = ("best", "last")
CURVE_COLUMNS = ("run_key", "timestep", "mean_return")
"""The learning-curve columns :func:`budget_sensitivity` needs (``study export --curves`` writes them;
:func:`morphcomp.store.load_eval_curves` reads them from a study directory)."""
QUANTITIES = ("beta1", "beta2", "r2")
"""What :func:`budget_sensitivity` reports at each checkpoint, in its rows' order."""
GROUP_COLUMNS = ("body_key", "controller", "algo", "preset")
"""What makes two runs of a task replicates (:func:`noise_ceiling`): body and controller, and the
algorithm and preset where the dataset has them (runs of two presets are different treatments)."""
Conclusion = Literal["positive", "negative", "not significant", "not estimated"]


# --------------------------------------------------------------------------------------------------
# Budget sensitivity


def fitness_at_checkpoints(
    curves: pd.DataFrame,
    dataset: Dataset,
    *,
    statistic: Statistic = "best",
    checkpoints: Sequence[int] | None = None,
) -> pd.DataFrame:
    """Each run's fitness at each checkpoint of its task: the value it had after ``s`` training steps.

    With ``statistic="best"`` the fitness at ``s`` is the best evaluation mean return made at a
    timestep ≤ s, the dataset's own definition of fitness (so at the last checkpoint it equals the
    dataset's ``fitness``); with ``"last"`` it is the latest evaluation at or before ``s``. A run
    takes part at ``s`` only when it has an evaluation at or before ``s`` and its training reached
    ``s`` (its last evaluation is at ``s`` or later): a run that stopped earlier has no value there.

    Args:
        curves: one row per evaluation, with ``run_key``, ``timestep`` and ``mean_return``.
        dataset: the runs (its frame needs ``run_key``), for their task, composite and FLOPs.
        statistic: ``best`` or ``last``, as above.
        checkpoints: the steps to evaluate at; default every distinct evaluation timestep of the
            task's runs.

    Returns:
        Columns ``task``, ``timestep``, ``run_key``, ``fitness`` and the dataset's ``composite``,
        ``log2_flops`` and ``flops``; sorted by task (dataset order), timestep and run.

    Raises:
        MorphcompError: a missing column, a non-numeric value, an unknown statistic, or no curve of
            any of the dataset's runs.
    """
    if statistic not in STATISTICS:
        raise MorphcompError(f"unknown statistic {statistic!r}: choose one of {', '.join(STATISTICS)}")
    missing = [c for c in CURVE_COLUMNS if c not in curves]
    if missing:
        raise MorphcompError(
            f"learning curves: missing column(s) {', '.join(missing)}; they need {', '.join(CURVE_COLUMNS)}"
        )
    if "run_key" not in dataset.frame:
        raise MorphcompError(
            f"{dataset.source}: no run_key column, so its runs cannot be matched to their learning curves"
        )
    curves = curves[list(CURVE_COLUMNS)].copy()
    for column in ("timestep", "mean_return"):
        values = pd.to_numeric(curves[column], errors="coerce")
        if values.isna().any() or not np.isfinite(values.to_numpy(float)).all():
            raise MorphcompError(
                f"learning curves: column {column!r} holds a value that is not a finite number"
            )
        curves[column] = values.astype(float)
    runs = dataset.frame[["run_key", "task", "composite", "log2_flops", "flops"]]
    joined = curves.merge(runs, on="run_key", how="inner")
    if joined.empty:
        raise MorphcompError(
            f"no learning curve belongs to a run of {dataset.source}: give the curves of the same study"
        )
    rows = []
    for task in dataset.tasks:
        task_curves = joined[joined["task"] == task]
        steps = checkpoints if checkpoints is not None else sorted(task_curves["timestep"].unique())
        for run_key, run in task_curves.groupby("run_key", sort=False):
            run = run.sort_values("timestep", kind="stable")
            times = run["timestep"].to_numpy(float)
            returns = run["mean_return"].to_numpy(float)
            # The value after each evaluation: the best so far, or that evaluation's own.
            values = np.maximum.accumulate(returns) if statistic == "best" else returns
            first = run.iloc[0]
            for step in steps:
                if not times[0] <= step <= times[-1]:
                    continue
                index = int(np.searchsorted(times, step, side="right")) - 1
                rows.append(
                    {
                        "task": task,
                        "timestep": int(step),
                        "run_key": run_key,
                        "fitness": float(values[index]),
                        "composite": float(first["composite"]),
                        "log2_flops": float(first["log2_flops"]),
                        "flops": float(first["flops"]),
                    }
                )
    frame = pd.DataFrame(
        rows, columns=["task", "timestep", "run_key", "fitness", "composite", "log2_flops", "flops"]
    )
    order = {task: i for i, task in enumerate(dataset.tasks)}
    frame = frame.sort_values(
        ["task", "timestep", "run_key"], key=lambda c: c.map(order) if c.name == "task" else c
    )
    return frame.reset_index(drop=True)


def r2_confidence_interval(r2: float, n: int, k: int, level: float = 0.95) -> tuple[float, float]:
    """A confidence interval for the population R² of a fit with ``k`` predictors on ``n`` runs.

    The interval inverts the noncentral F distribution of the fit's F statistic
    ``F = (R²/k) / ((1 − R²)/(n − k − 1))`` in its noncentrality λ (fixed predictors, normal
    errors; Steiger & Fouladi 1992): λ_lo and λ_hi solve ``P(F' ≤ F; k, n − k − 1, λ) = (1 ± level)/2``
    (λ = 0 where even λ = 0 leaves less than that probability), and each λ converts to
    ``ρ² = λ / (λ + n)``. An exact fit (R² = 1) gives (1, 1).

    Raises:
        MorphcompError: ``n ≤ k + 1`` (no residual degree of freedom), ``r2`` outside [0, 1] or
            ``level`` outside (0, 1).
    """
    from scipy import optimize, stats

    if n <= k + 1 or k < 1:
        raise MorphcompError(
            f"an R² interval needs k ≥ 1 predictors and n > k + 1 runs, got n = {n}, k = {k}"
        )
    if not 0.0 <= r2 <= 1.0 or not 0.0 < level < 1.0:
        raise MorphcompError(f"R² must be in [0, 1] and the level in (0, 1), got R² = {r2}, level = {level}")
    if r2 == 1.0:
        return 1.0, 1.0
    df2 = n - k - 1
    f = (r2 / k) / ((1.0 - r2) / df2)

    def limit(probability: float) -> float:
        # P(F' <= f; λ) falls as λ grows; λ = 0 is the limit where it is already below the target.
        def gap(lam: float) -> float:
            return float(stats.ncf.cdf(f, k, df2, lam)) - probability

        if gap(0.0) <= 0.0:
            return 0.0
        upper = max(1.0, f * k)
        while gap(upper) > 0.0:
            upper *= 2.0
        lam = optimize.brentq(gap, 0.0, upper, xtol=1e-10, rtol=1e-12)
        return lam / (lam + n)

    return limit((1.0 + level) / 2.0), limit((1.0 - level) / 2.0)


def _rows_of_fit(task: str, timestep: int, fit: OlsFit, x2: X2Column) -> list[dict[str, object]]:
    note = "; ".join(fit.warnings)
    rows: list[dict[str, object]] = []
    for quantity, index, term in (("beta1", 1, "composite"), ("beta2", 2, x2)):
        estimate = lo = hi = p = math.nan
        if fit.ok:
            assert fit.params is not None and fit.ci95 is not None and fit.p is not None
            estimate = fit.params[index]
            lo, hi = (math.nan if v is None else v for v in fit.ci95[index])
            p = math.nan if fit.p[index] is None else fit.p[index]
        rows.append(
            {"task": task, "timestep": timestep, "n": fit.n, "quantity": quantity, "term": term,
             "estimate": estimate, "ci_low": lo, "ci_high": hi, "p": p, "note": note}
        )  # fmt: skip
    r2 = math.nan if fit.r2 is None else fit.r2
    lo = hi = math.nan
    if fit.r2 is not None:
        lo, hi = r2_confidence_interval(min(max(fit.r2, 0.0), 1.0), fit.n, len(fit.terms) - 1)
    rows.append(
        {"task": task, "timestep": timestep, "n": fit.n, "quantity": "r2", "term": "",
         "estimate": r2, "ci_low": lo, "ci_high": hi, "p": math.nan, "note": note}
    )  # fmt: skip
    return rows


def budget_sensitivity(
    curves: pd.DataFrame,
    dataset: Dataset,
    *,
    x2: X2Column = "log2_flops",
    statistic: Statistic = "best",
    checkpoints: Sequence[int] | None = None,
) -> pd.DataFrame:
    """The paper's regression ``fitness ~ composite + x2`` refitted at every checkpoint, per task.

    At each checkpoint ``s`` the response is the fitness each run had at ``s``
    (:func:`fitness_at_checkpoints`), and the fit is :func:`morphcomp.analysis.fit_ols`'s, so a
    checkpoint with too few runs or a constant predictor is refused in the same way (NaN numbers,
    the reason in ``note``).

    Args:
        curves: the learning curves (``run_key``, ``timestep``, ``mean_return``).
        dataset: the runs.
        x2: the control-complexity regressor, as :func:`morphcomp.analysis.regress`.
        statistic: the fitness at ``s``: ``best`` (default; the best evaluation so far) or ``last``.
        checkpoints: the steps to refit at; default every evaluation timestep.

    Returns:
        A tidy frame, one row per task × checkpoint × quantity (:data:`QUANTITIES`: ``beta1``,
        ``beta2``, ``r2``), with ``n``, ``term``, ``estimate``, the 95 % interval ``ci_low`` /
        ``ci_high`` (t for the coefficients, :func:`r2_confidence_interval` for R²), ``p`` (NaN
        for R²) and ``note`` (the fit's warnings).
    """
    at = fitness_at_checkpoints(curves, dataset, statistic=statistic, checkpoints=checkpoints)
    rows: list[dict[str, object]] = []
    for (task, timestep), frame in at.groupby(["task", "timestep"], sort=False):
        fit = fit_ols(frame, "fitness", ("composite", x2))
        rows += _rows_of_fit(str(task), int(timestep), fit, x2)
    columns = ["task", "timestep", "n", "quantity", "term", "estimate", "ci_low", "ci_high", "p", "note"]
    return pd.DataFrame(rows, columns=columns)


def conclusion(estimate: float, ci_low: float, ci_high: float) -> Conclusion:
    """What a coefficient says at the 5 % level: its sign where the 95 % interval excludes zero."""
    if any(math.isnan(v) for v in (estimate, ci_low, ci_high)):
        return "not estimated"
    if ci_low > 0:
        return "positive"
    if ci_high < 0:
        return "negative"
    return "not significant"


@dataclass(frozen=True)
class HalfBudgetCheck:
    """Whether one coefficient's conclusion at the final checkpoint already holds at half of it.

    Attributes:
        task: the task.
        quantity: ``beta1`` or ``beta2``.
        final_step: the last checkpoint.
        half_step: the latest checkpoint at or before half of ``final_step`` (None if there is none).
        final: the conclusion at ``final_step`` (:func:`conclusion`).
        half: the conclusion at ``half_step``.
        holds: whether both are the same and estimated.
    """

    task: str
    quantity: str
    final_step: int
    half_step: int | None
    final: Conclusion
    half: Conclusion | None
    holds: bool

    def sentence(self) -> str:
        """The check as one line, e.g. ``Walker-v0 beta2: positive at 102400 steps, ...``."""
        if self.half_step is None:
            return (
                f"{self.task} {self.quantity}: {self.final} at {self.final_step} steps; no checkpoint at or "
                f"before half of it ({self.final_step // 2}), so the half budget cannot be judged"
            )
        if "not estimated" in (self.final, self.half):
            verdict = "cannot be judged (a fit was refused)"
        else:
            verdict = "holds" if self.holds else "does not hold"
        return (
            f"{self.task} {self.quantity}: {self.final} at {self.final_step} steps, {self.half} at "
            f"{self.half_step}: at half the budget the final conclusion {verdict}"
        )


def half_budget_conclusions(frame: pd.DataFrame) -> list[HalfBudgetCheck]:
    """For each task and of β1, β2: does the conclusion at the last checkpoint hold at half of it?

    Args:
        frame: :func:`budget_sensitivity`'s output.
    """
    checks = []
    indexed = frame.set_index(["task", "timestep", "quantity"])

    def at(task: str, step: int, quantity: str) -> Conclusion:
        row = indexed.loc[(task, step, quantity)]
        return conclusion(row["estimate"], row["ci_low"], row["ci_high"])

    for task in dict.fromkeys(frame["task"]):
        steps = frame.loc[frame["task"] == task, "timestep"]
        final_step = int(steps.max())
        earlier = steps[steps <= final_step / 2]
        half_step = int(earlier.max()) if len(earlier) else None
        for quantity in ("beta1", "beta2"):
            final = at(task, final_step, quantity)
            half = None if half_step is None else at(task, half_step, quantity)
            holds = half == final and final != "not estimated"
            checks.append(HalfBudgetCheck(str(task), quantity, final_step, half_step, final, half, holds))
    return checks


# --------------------------------------------------------------------------------------------------
# Seed noise


@dataclass(frozen=True)
class NoiseCeiling:
    """The seed noise of one task's fitness and the noise ceiling it implies.

    Attributes:
        task: the task.
        groups: replicate groups (runs sharing body × controller, :data:`GROUP_COLUMNS`) with ≥ 2 runs.
        runs: the runs in those groups.
        within_dof: ``runs − groups``, the degrees of freedom of ``within_variance``.
        within_variance: the pooled between-seed variance of fitness,
            ``Σ_g Σ_i (y_gi − ȳ_g)² / (runs − groups)``.
        total_variance: the variance of fitness over the runs it is compared with (``total_runs``):
            ``Σ (y − ȳ)² / (total_runs − 1)``.
        total_runs: the replicates' runs, or a reference dataset's runs of the task.
        ceiling: ``1 − within_variance / total_variance``.
        ceiling_ci: its 95% interval from ``within_variance``'s χ² interval on ``within_dof``
            degrees of freedom, ``total_variance`` held fixed: the uncertainty of the seed noise,
            which a handful of replicate groups estimates loosely.
        r2_cell_means: R² of one mean per group on the replicates, ``1 − SS_within / SS_total``:
            the highest R² any model of body and controller reaches on these runs.
        reference: whether ``total_variance`` is the reference dataset's.
    """

    task: str
    groups: int
    runs: int
    within_dof: int
    within_variance: float
    total_variance: float
    total_runs: int
    ceiling: float
    ceiling_ci: tuple[float, float]
    r2_cell_means: float
    reference: bool

    @property
    def between_seed_sd(self) -> float:
        """The standard deviation of fitness between seeds, ``sqrt(within_variance)``."""
        return math.sqrt(self.within_variance)


def _group_columns(frame: pd.DataFrame) -> list[str]:
    missing = [c for c in GROUP_COLUMNS[:2] if c not in frame]
    if missing:
        raise MorphcompError(
            f"missing column(s) {', '.join(missing)}: replicates are runs sharing body_key and controller"
        )
    return [c for c in GROUP_COLUMNS if c in frame]


def _protocols(frame: pd.DataFrame) -> set[str]:
    """The fitness protocols of these rows; a dataset from before protocols were recorded (no
    ``fitness_protocol`` column) measured the best evaluation return."""
    from morphcomp.control.presets import LEGACY_FITNESS_PROTOCOL

    if "fitness_protocol" not in frame:
        return {LEGACY_FITNESS_PROTOCOL} if len(frame) else set()
    return set(frame["fitness_protocol"].fillna(LEGACY_FITNESS_PROTOCOL).astype(str))


def protocol_mismatches(replicates: Dataset, reference: Dataset | None = None) -> dict[str, str]:
    """The tasks whose fitness means different things in the runs a noise ceiling would compare,
    each with the reason: a task that draws random goals (BidirectionalWalker-v0) whose replicates,
    or replicates and reference, mix fitness protocols (held-out goal sequences against the one
    sequence that selected the policy, docs/controllers.md). On a deterministic task every episode
    is the same, so both protocols give the same number and nothing is refused."""
    from morphcomp.tasks import has_random_goals

    out = {}
    for task in replicates.tasks:
        if not has_random_goals(task):
            continue
        ours = _protocols(replicates.task_frame(task))
        theirs = _protocols(reference.task_frame(task)) if reference is not None else set()
        if len(ours | theirs) > 1:
            where = " and ".join(sorted(ours)) + (
                f" against the reference's {' and '.join(sorted(theirs))}" if theirs else ""
            )
            out[task] = (
                f"{task}: fitness protocols differ ({where}); compare studies of one protocol, e.g. "
                "studies/seeds-other-tasks.toml with studies/reproduction-bidirectional.toml (both held-out)"
            )
    return out


def noise_ceiling(
    replicates: Dataset, *, reference: Dataset | None = None, fitness: str = "fitness"
) -> dict[str, NoiseCeiling]:
    """The between-seed variance of fitness, and the highest R² any model of body and controller
    could reach, per task.

    Runs of a task that share body × controller (and algorithm and preset, :data:`GROUP_COLUMNS`)
    are replicates: only their seed differs. With groups g of n_g ≥ 2 runs y_gi (groups of one run
    are left out), N = Σ n_g runs and G groups:

    - within (between-seed) variance ``s_w² = Σ_g Σ_i (y_gi − ȳ_g)² / (N − G)``;
    - total variance ``s_T² = Σ (y − ȳ)² / (M − 1)`` over the M runs compared: the replicates
      themselves, or, with ``reference``, that dataset's runs of the task (for the ceiling of a
      study trained with one seed, whose variance between bodies is wider than a subset's);
    - noise ceiling ``1 − s_w² / s_T²``: seed noise is variance that no function of body and
      controller can explain, so no such model's expected R² exceeds it (assuming the noise is the
      same for every body). Without ``reference`` it is the adjusted R² of the cell-means model,
      ``1 − (1 − R²_cells)(N − 1)/(N − G)``, never above ``r2_cell_means`` and negative when the
      groups differ less than seed noise alone would make them.

    Args:
        replicates: runs, some of them repeated over seeds.
        reference: optionally, the study whose R² the ceiling is to be set beside.
        fitness: the response column (e.g. a column of EvoGym re-evaluated fitness merged in).

    Returns:
        Per task with at least one replicate group (and, with ``reference``, runs there), in
        dataset order; a task of :func:`protocol_mismatches` is left out.

    Raises:
        MorphcompError: no task has two runs of one body × controller, or a column is missing.
    """
    from scipy import stats

    frame = replicates.frame
    if fitness not in frame:
        raise MorphcompError(f"{replicates.source}: no column {fitness!r}")
    keys = _group_columns(frame)
    refused = protocol_mismatches(replicates, reference)
    compared = [
        task
        for task in replicates.tasks
        if task not in refused and (reference is None or task in reference.tasks)
    ]
    out = {}
    for task in compared:
        rows = frame[(frame["task"] == task) & frame[fitness].notna()]
        sizes = rows.groupby(keys, dropna=False)[fitness].transform("size")
        rows = rows[sizes >= 2]
        if rows.empty:
            continue
        y = rows[fitness].to_numpy(float)
        group_means = rows.groupby(keys, dropna=False)[fitness].transform("mean").to_numpy(float)
        n, g = len(rows), int(rows.groupby(keys, dropna=False).ngroups)
        ss_within = float(np.sum((y - group_means) ** 2))
        ss_total = float(np.sum((y - y.mean()) ** 2))
        if reference is not None:
            total = reference.frame.loc[reference.frame["task"] == task, fitness].dropna().to_numpy(float)
            if len(total) < 2:
                raise MorphcompError(
                    f"{reference.source}: fewer than 2 runs of {task} to take the total variance of"
                )
        else:
            total = y
        total_variance = float(np.var(total, ddof=1))
        if total_variance == 0.0:
            raise MorphcompError(f"{task}: fitness is constant, so no R² (and no ceiling) is defined")
        within_variance = ss_within / (n - g)
        # s_w² (n - g) / σ_w² is χ² on n - g degrees of freedom: σ_w²'s interval bounds the ceiling's.
        sigma_high, sigma_low = (ss_within / stats.chi2.ppf(q, n - g) for q in (0.025, 0.975))
        out[task] = NoiseCeiling(
            task=task,
            groups=g,
            runs=n,
            within_dof=n - g,
            within_variance=within_variance,
            total_variance=total_variance,
            total_runs=len(total),
            ceiling=1.0 - within_variance / total_variance,
            ceiling_ci=(1.0 - sigma_high / total_variance, 1.0 - sigma_low / total_variance),
            r2_cell_means=1.0 - ss_within / ss_total if ss_total > 0 else math.nan,
            reference=reference is not None,
        )
    if not out and refused:
        raise MorphcompError(next(iter(refused.values())))
    if not out and reference is not None and not set(replicates.tasks) & set(reference.tasks):
        raise MorphcompError(
            f"{replicates.source} and {reference.source} share no task; give the replicates of the analysed study's tasks"
        )
    if not out:
        raise MorphcompError(
            f"{replicates.source}: no task has two runs of one body and controller (different seeds); "
            "train some with several seeds, e.g. studies/reproduction-seeds.toml"
        )
    return out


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
        bodies repeat: :func:`morphcomp.analysis.fit_ols`) and ``note`` (the fit's warnings).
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
    clustered by body (:func:`morphcomp.analysis.fit_ols`); the confounded design's, one run per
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


def _json_object(summary: object) -> dict[str, object]:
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

TRANSFER_COLUMNS = ("fitness", "evogym_fitness")
"""What :func:`transfer_summary` compares: the training backend's fitness and the ``[outcomes]
transfer`` group's re-evaluation of the same best policy in real EvoGym (docs/outcomes.md)."""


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


def transfer_summary(dataset: Dataset) -> dict[str, TransferSummary]:
    """Per task, the training backend's fitness against the EvoGym re-evaluation of the same runs.

    Args:
        dataset: a study's dataset with the ``evogym_fitness`` column (``[outcomes] transfer = true``).

    Raises:
        MorphcompError: the dataset has no ``evogym_fitness`` column.
    """
    from scipy import stats

    if "evogym_fitness" not in dataset.frame:
        raise MorphcompError(
            f"{dataset.source}: no evogym_fitness column; run the study with [outcomes] transfer = true"
        )
    summaries = {}
    for task in dataset.tasks:
        frame = dataset.task_frame(task)
        both = frame[list(TRANSFER_COLUMNS)].apply(pd.to_numeric, errors="coerce")
        both = both[np.isfinite(both).all(axis=1)]
        fast, evogym = both["fitness"].to_numpy(float), both["evogym_fitness"].to_numpy(float)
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


# --------------------------------------------------------------------------------------------------
# Command line (``morphcomp analyze --budget-sensitivity | --noise-ceiling | --interaction-comparison``)


def _load_curves(data: Path, curves_csv: Path | None) -> pd.DataFrame:
    if curves_csv is not None:
        try:
            return pd.read_csv(curves_csv)
        except FileNotFoundError:
            raise MorphcompError(f"no such learning-curves file: {curves_csv}") from None
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as err:
            raise MorphcompError(f"{curves_csv}: not a readable CSV ({str(err).splitlines()[0]})") from None
    if not Path(data).is_dir():
        raise MorphcompError(
            f"{data} is a dataset file, which holds no learning curves: give the study directory, or "
            "--curves CURVES.csv (run_key, timestep, mean_return; `morphcomp study export STUDY --out "
            "DATA.csv --curves CURVES.csv` writes both)"
        )
    return study_store.load_eval_curves(Path(data))


def _interval(lo: float, hi: float) -> str:
    return f"[{format_number(None if math.isnan(lo) else lo, '.4g')}, {format_number(None if math.isnan(hi) else hi, '.4g')}]"


def format_budget(frame: pd.DataFrame, checks: list[HalfBudgetCheck], x2: X2Column) -> list[str]:
    """The budget-sensitivity table (one line per task and checkpoint) and the half-budget lines."""
    lines = [
        f"Budget sensitivity: {model_formula(x2, False)} refitted at each evaluation checkpoint",
        f"{'task':<24}{'steps':>9}{'N':>5}{'β1':>11}{'β1 95% CI':>22}{'β2':>11}{'β2 95% CI':>22}{'R²':>8}{'R² 95% CI':>20}",
    ]
    for (task, step), rows in frame.groupby(["task", "timestep"], sort=False):
        by = rows.set_index("quantity")
        cells = []
        for quantity in QUANTITIES:
            row = by.loc[quantity]
            value = None if math.isnan(row["estimate"]) else float(row["estimate"])
            width = 8 if quantity == "r2" else 11
            cells.append(f"{format_number(value, '.4f' if quantity == 'r2' else '.5g'):>{width}}")
            cells.append(f"{_interval(row['ci_low'], row['ci_high']):>{20 if quantity == 'r2' else 22}}")
        lines.append(f"{task:<24}{step:>9}{int(by['n'].iloc[0]):>5}" + "".join(cells))
        note = rows["note"].iloc[0]
        if note:
            lines.append(f"  note: {note}")
    lines += ["", "At half the budget:", *(f"  {check.sentence()}" for check in checks)]
    return lines


def format_noise(ceilings: dict[str, NoiseCeiling], r2: dict[str, float | None]) -> list[str]:
    """The noise-ceiling table, each task's ceiling beside the paper model's R² on the main dataset."""
    lines = [
        "Seed noise: pooled between-seed variance of fitness and the noise ceiling 1 − s_w² / s_T²",
        f"{'task':<24}{'groups':>7}{'runs':>6}{'s_w²':>12}{'sd':>12}{'s_T²':>12}{'M':>6}{'ceiling':>9}"
        f"{'95% CI':>18}{'R²':>8}{'R² cells':>10}",
    ]
    for task, c in ceilings.items():
        fitted = r2.get(task)
        lines.append(
            f"{task:<24}{c.groups:>7}{c.runs:>6}{c.within_variance:>12.4g}{c.between_seed_sd:>12.4g}"
            f"{c.total_variance:>12.4g}{c.total_runs:>6}{c.ceiling:>9.4f}{_interval(*c.ceiling_ci):>18}"
            f"{format_number(fitted, '.4f'):>8}"
            f"{format_number(None if math.isnan(c.r2_cell_means) else c.r2_cell_means, '.4f'):>10}"
        )
    lines.append(
        "  s_T² and M: the variance and runs of the analysed dataset; 95% CI: from s_w²'s χ² interval "
        "(s_T² held fixed); R²: the paper's model on it; R² cells: one mean per body × controller on the "
        "replicates (an in-sample fit of one parameter per group, not a model's R²)"
    )
    return lines


def format_interaction(frame: pd.DataFrame) -> list[str]:
    """The paper's model against the interaction model: β2 (and β3) with intervals, R², N."""
    lines = [
        "Paper model vs interaction model (predictors centred in the interaction model, so β2 is the "
        "slope of x2 at the mean composite)",
        f"{'task':<24}{'model':<13}{'N':>5}{'R²':>8}{'β2':>11}{'β2 95% CI':>22}{'p':>9}{'β3':>11}{'β3 95% CI':>22}{'r(x1,x2)':>10}",
    ]
    for row in frame.itertuples():

        def num(value: float, spec: str) -> str:
            return format_number(none_if_nan(value), spec)

        lines.append(
            f"{row.task:<24}{row.model:<13}{row.n:>5}{num(row.r2, '.4f'):>8}{num(row.beta2, '.5g'):>11}"
            f"{_interval(row.beta2_ci_low, row.beta2_ci_high):>22}"
            f"{format_p(None if math.isnan(row.beta2_p) else row.beta2_p):>9}{num(row.beta3, '.5g'):>11}"
            f"{_interval(row.beta3_ci_low, row.beta3_ci_high) if row.model == 'interaction' else '':>22}"
            f"{num(row.corr_composite_x2, '.3f'):>10}"
        )
        lines.append(f"  SE {row.se_kind}" + (f"; note: {row.note}" if row.note else ""))
    return lines


def format_designs(comparisons: dict[str, DesignComparison], confounded_source: str) -> list[str]:
    """β2 in the two designs and their difference, one line per task."""
    lines = [
        f"β2 of the paper's model here (x2 varies within each body) against {confounded_source} "
        "(x2 moves only with the body)",
        f"{'':<24}{'here':^36}{'confounded':^37}".rstrip(),
        f"{'task':<24}{'N':>5}{'r(x1,x2)':>10}{'β2':>11}{'SE':>10}{'N':>6}{'r(x1,x2)':>10}{'β2':>11}"
        f"{'SE':>10}{'difference':>12}{'SE':>10}{'p':>9}",
    ]
    for task, c in comparisons.items():
        lines.append(
            f"{task:<24}{c.free_n:>5}{c.free_corr:>10.3f}{c.free_beta2:>11.5g}{c.free_se:>10.4g}"
            f"{c.confounded_n:>6}{c.confounded_corr:>10.3f}{c.confounded_beta2:>11.5g}{c.confounded_se:>10.4g}"
            f"{c.difference:>12.5g}{c.difference_se:>10.4g}{format_p(None if math.isnan(c.p) else c.p):>9}"
        )
        verdict = "not compared (SE 0)" if math.isnan(c.p) else "differ" if c.p < 0.05 else "do not differ"
        left_out = (
            f"; the confounded fit leaves out the {c.shared_bodies} bodies both train"
            if c.shared_bodies
            else ""
        )
        lines.append(f"  the two designs' β2 {verdict} at p < 0.05{left_out}")
        lines.append(f"  SE here {c.free_se_kind}; confounded {c.confounded_se_kind}")
    if not comparisons:
        lines.append("  no task is in both datasets with both fits estimated")
    return lines


def format_paired(comparisons: dict[str, PairedComparison], dataset: Dataset, other: Dataset) -> list[str]:
    """The paired table: the shared runs' fitness here and in the other dataset, per task, then the
    tasks only one of them has."""
    lines = [
        f"Paired with {other.source}: the runs both hold (same {', '.join(PAIR_KEYS)}), fitness here − there",
        f"{'task':<24}{'N':>5}{'of here':>8}{'of there':>9}{'here':>10}{'there':>10}{'difference':>12}"
        f"{'95% CI':>22}{'higher':>8}{'lower':>7}{'equal':>7}{'max |diff|':>12}",
    ]
    for task, c in comparisons.items():
        lines.append(
            f"{task:<24}{c.n:>5}{c.runs:>8}{c.other_runs:>9}{c.mean:>10.4f}{c.other_mean:>10.4f}"
            f"{c.difference:>12.4f}{_interval(c.difference_ci_low, c.difference_ci_high):>22}{c.better:>8}"
            f"{c.worse:>7}{c.ties:>7}{c.largest_difference:>12.4g}"
        )
    for source, d in ((dataset.source, dataset), (other.source, other)):
        if unpaired := [t for t in d.tasks if t not in comparisons]:
            lines.append(f"  no run paired in {', '.join(unpaired)} of {source}")
    lines += [f"  note ({other.source}): {note}" for note in other.notes]
    return lines


def format_transfer(summaries: dict[str, TransferSummary]) -> list[str]:
    """The transfer table: training-backend fitness against EvoGym fitness, per task."""

    def num(value: float, spec: str) -> str:
        return format_number(none_if_nan(value), spec)

    lines = [
        "Transfer: the training backend's fitness against the same best policies re-evaluated in real EvoGym",
        f"{'task':<24}{'N':>5}{'fitness':>10}{'EvoGym':>10}{'difference':>12}{'95% CI':>22}"
        f"{'Pearson':>9}{'Spearman':>10}{'ratio N':>9}{'median':>9}{'≥80 %':>8}",
    ]
    for task, t in summaries.items():
        if t.n == 0:
            lines.append(f"{task:<24}    0  no run has both a finite fitness and a finite evogym_fitness")
            continue
        lines.append(
            f"{task:<24}{t.n:>5}{num(t.fitness_mean, '.4f'):>10}{num(t.evogym_mean, '.4f'):>10}"
            f"{num(t.difference, '.4f'):>12}{_interval(t.difference_ci_low, t.difference_ci_high):>22}{num(t.pearson, '.3f'):>9}"
            f"{num(t.spearman, '.3f'):>10}{t.ratio_runs:>9}{num(t.ratio_median, '.3f'):>9}{num(t.kept_80, '.3f'):>8}"
        )
    lines.append(
        "  difference: EvoGym − training fitness (paired 95 % CI); ratio N: runs with positive training "
        "fitness; median: of EvoGym / training fitness over them; ≥80 %: the share keeping 80 % of it"
    )
    return lines


def _records(frame: pd.DataFrame) -> list[dict[str, object]]:
    """Rows as JSON objects, NaN as null (strict JSON)."""
    return [
        {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()}
        for row in frame.to_dict("records")
    ]


def run_cli(args: argparse.Namespace) -> int:
    """``morphcomp analyze`` with ``--budget-sensitivity``, ``--noise-ceiling``, ``--transfer`` or
    ``--interaction-comparison``: prints those analyses (text, or one JSON object with ``--json``)."""
    from morphcomp.analysis import regress

    dataset = load_dataset(args.data)
    text: list[str] = [
        f"dataset: {dataset.source} ({len(dataset.frame)} runs, {len(dataset.tasks)} tasks)",
        *(f"note: {note}" for note in dataset.notes),
    ]
    document: dict[str, object] = {"dataset": {"source": dataset.source, "n": len(dataset.frame)}}
    if args.budget_sensitivity:
        frame = budget_sensitivity(_load_curves(args.data, args.curves), dataset, x2=args.x2)
        checks = half_budget_conclusions(frame)
        text += ["", *format_budget(frame, checks, args.x2)]
        document["budget_sensitivity"] = {"rows": _records(frame), "half_budget": [asdict(c) for c in checks]}
        if args.figure is not None:
            from morphcomp.plots import save_figure
            from morphcomp.plots.budget import budget_sensitivity_figure

            written = save_figure(budget_sensitivity_figure(frame), args.figure, formats=("png", "svg"))
            text.append(f"figure: {', '.join(str(p) for p in written)}")
    if args.noise_ceiling is not None:
        replicates = load_dataset(args.noise_ceiling)
        ceilings = noise_ceiling(replicates, reference=dataset)
        fits = regress(dataset, x2=args.x2)
        r2 = {task: fits[task].r2 if task in fits else None for task in ceilings}
        refused = protocol_mismatches(replicates, dataset)
        text += ["", f"replicates: {replicates.source}", *format_noise(ceilings, r2)]
        text += [f"  no ceiling: {reason}" for reason in refused.values()]
        document["noise_ceiling"] = {
            task: {**asdict(c), "between_seed_sd": c.between_seed_sd, "r2": r2[task]}
            for task, c in ceilings.items()
        }
        if refused:
            document["noise_ceiling_refused"] = refused
    if args.transfer:
        summaries = transfer_summary(dataset)
        text += ["", *format_transfer(summaries)]
        document["transfer"] = {task: _json_object(t) for task, t in summaries.items()}
    if args.interaction_comparison:
        frame = interaction_comparison(dataset, x2=args.x2)
        text += ["", *format_interaction(frame)]
        document["interaction_comparison"] = _records(frame)
    if args.paired is not None:
        other = load_dataset(args.paired)
        pairs = paired_comparison(dataset, other)
        text += ["", *format_paired(pairs, dataset, other)]
        document["paired"] = {task: _json_object(c) for task, c in pairs.items()}
    if args.confounded is not None:
        confounded = load_dataset(args.confounded)
        comparisons = design_comparison(dataset, confounded, x2=args.x2)
        text += ["", *format_designs(comparisons, confounded.source)]
        document["design_comparison"] = {task: _json_object(c) for task, c in comparisons.items()}
    if args.sweep_figure is not None:
        from morphcomp.plots import save_figure
        from morphcomp.plots.sweep import control_sweep_figure, controller_means

        figure = control_sweep_figure(dataset.frame, args.outcome)
        written = save_figure(figure, args.sweep_figure, formats=("png", "svg"))
        means = controller_means(dataset.frame, args.outcome)
        text += [
            "",
            *format_sweep_means(means, args.outcome),
            f"figure: {', '.join(str(p) for p in written)}",
        ]
        document["sweep_means"] = _records(means)
    print(json.dumps(document, indent=2, allow_nan=False) if args.json else "\n".join(text))
    return 0


def format_sweep_means(means: pd.DataFrame, outcome: str) -> list[str]:
    """The control sweep's mean outcome over bodies per controller, with its 95 % t-interval."""
    lines = [
        f"control sweep: mean {outcome} over bodies per controller (95 % t-interval, bodies as replicates)"
    ]
    for task, rows in means.groupby("task", sort=False):
        lines.append(f"  {task}")
        for _, row in rows.iterrows():
            lines.append(
                f"    {row['controller']:>9}  log2 FLOPs {row['log2_flops']:6.2f}  n {row['n']:3d}  "
                f"mean {row['mean']:.4g}  {_interval(row['ci_low'], row['ci_high'])}"
            )
    return lines
