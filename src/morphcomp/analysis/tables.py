"""The text tables ``morphcomp analyze`` prints for the analyses of
:mod:`morphcomp.analysis.budget` and :mod:`morphcomp.analysis.comparisons`, and their JSON records.
Pure functions of those analyses' results: nothing here computes a statistic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from morphcomp.analysis.budget import QUANTITIES, HalfBudgetCheck, NoiseCeiling
from morphcomp.analysis.comparisons import PAIR_KEYS, DesignComparison, PairedComparison, TransferSummary
from morphcomp.analysis.regression import Analysis, OlsFit, model_formula, none_if_nan, paper_row
from morphcomp.dataset import rows as study_rows
from morphcomp.dataset.validated import DERIVED_LEVELS, Dataset, X2Column
from morphcomp.errors import MorphcompError

# --------------------------------------------------------------------------------------------------
# The learning curves a budget analysis reads, and the tables


def load_curves(data: Path, curves_csv: Path | None) -> pd.DataFrame:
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
    return study_rows.load_eval_curves(Path(data))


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


TRANSFER_TITLE = (
    "Transfer: the training backend's fitness against the same best policies re-evaluated in real EvoGym"
)
OWN_GOALS_TITLE = (
    "The same in real EvoGym with EvoGym's own goal draws, not the episodes' goal sequences "
    "(tasks whose goals are random)"
)


def format_transfer(summaries: dict[str, TransferSummary], *, title: str = TRANSFER_TITLE) -> list[str]:
    """The transfer table: training-backend fitness against EvoGym fitness, per task."""

    def num(value: float, spec: str) -> str:
        return format_number(none_if_nan(value), spec)

    lines = [
        title,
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


def records(frame: pd.DataFrame) -> list[dict[str, object]]:
    """Rows as JSON objects, NaN as null (strict JSON)."""
    return [
        {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()}
        for row in frame.to_dict("records")
    ]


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
