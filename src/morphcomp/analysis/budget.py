"""The analyses of how much a study's answer can be trusted: how it moves with the training budget,
and how much of fitness is seed noise.

- :func:`budget_sensitivity` refits the paper's per-task regression (:func:`morphcomp.analysis.regression.fit_ols`)
  at every evaluation checkpoint of the learning curves, on the fitness each run had at that step,
  giving β1, β2 and R² against training steps with 95 % confidence intervals;
  :func:`half_budget_conclusions` says whether the conclusions at the final budget (the sign and
  significance of β1 and β2) already hold at half of it. The figure is
  :func:`morphcomp.plots.budget.budget_sensitivity_figure`.
- :func:`noise_ceiling` estimates, from runs that share body × task × controller and differ in
  the seed, the between-seed variance of fitness and from it the highest R² any model of body and
  controller could reach, with its confidence interval; :func:`protocol_mismatches` names the
  tasks whose runs mix fitness protocols and so cannot be compared.

The other analyses beyond the paper's are in :mod:`morphcomp.analysis.comparisons`; their text
tables in :mod:`morphcomp.analysis.tables`. docs/analysis.md gives the formulas and the commands.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from morphcomp.analysis.ols import OlsFit, fit_ols
from morphcomp.dataset.validated import Dataset, X2Column
from morphcomp.errors import MorphcompError

Statistic = Literal["best", "last"]
STATISTICS: tuple[Statistic, ...] = ("best", "last")
CURVE_COLUMNS = ("run_key", "timestep", "mean_return")
"""The learning-curve columns :func:`budget_sensitivity` needs (``study export --curves`` writes them;
:func:`morphcomp.dataset.rows.load_eval_curves` reads them from a study directory)."""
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
    (:func:`fitness_at_checkpoints`), and the fit is :func:`morphcomp.analysis.regression.fit_ols`'s, so a
    checkpoint with too few runs or a constant predictor is refused in the same way (NaN numbers,
    the reason in ``note``).

    Args:
        curves: the learning curves (``run_key``, ``timestep``, ``mean_return``).
        dataset: the runs.
        x2: the control-complexity regressor, as :func:`morphcomp.analysis.regression.regress`.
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
    from morphcomp.training.presets import LEGACY_FITNESS_PROTOCOL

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
