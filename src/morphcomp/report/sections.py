"""The report's sections, one function each, in the order of the report: title, spec, regression,
trade-off, sensitivity, outcomes, learning curves, the analyses beyond the paper's, the archive,
the best robots, caveats and versions. Each writes to a :class:`~morphcomp.report.page.Page`."""

from __future__ import annotations

import hashlib
import importlib.metadata
import platform
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from tqdm import tqdm

from morphcomp import __version__
from morphcomp.analysis.regression import (
    COST_OUTCOMES,
    Analysis,
    OlsFit,
    model_formula,
    none_if_nan,
    paper_row,
    pareto_front,
    robustness_ratio_columns,
)
from morphcomp.analysis.tables import (
    format_coefficient,
    format_number,
    format_p,
    paper_comparability,
    paper_verdicts,
)
from morphcomp.dataset.validated import Dataset
from morphcomp.errors import MorphcompError, first_line
from morphcomp.fileio import (
    LinkRefused,
    atomic_write_bytes,
    read_inside,
)
from morphcomp.report.gif import render_gif
from morphcomp.report.inputs import VERSION_PACKAGES, ReportInputs
from morphcomp.report.page import Page, format_cell

if TYPE_CHECKING:
    from morphcomp.analysis.comparisons import TransferSummary


@dataclass
class Outputs:
    """What the sections leave besides text: the files they wrote, and notes on what they left out."""

    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def title_section(page: Page, inputs: ReportInputs) -> None:
    dataset = inputs.dataset
    page.heading(1, f"morphcomp report: {inputs.title}")
    page.paragraph(
        f"Generated {datetime.now(UTC):%Y-%m-%d %H:%M UTC} by morphcomp {__version__} from "
        f"{dataset.source}: {len(dataset.frame)} runs in {len(dataset.tasks)} task(s) "
        f"({', '.join(dataset.tasks)})."
    )
    for note in dataset.notes:
        page.paragraph(f"Note: {note}.")


def spec_section(page: Page, spec_text: str | None) -> None:
    page.heading(2, "Study spec", "spec")
    if spec_text:
        page.pre(spec_text)
    else:
        page.paragraph("No study spec: the report was made from a CSV dataset.")


def regression_section(page: Page, analysis: Analysis) -> None:
    page.heading(2, "Regression: fitness on morphological and control complexity", "regression")
    page.paragraph(
        f"Ordinary least squares per task, {model_formula(analysis.x2, analysis.interaction)} "
        "(x1 = composite morphological complexity, x2 = control complexity). Each task's row is "
        "followed by the paper's (Table 2; the paper gives no standard errors or N)."
    )
    if (caveat := paper_comparability(analysis.x2, analysis.interaction)) is not None:
        page.paragraph(f"Note: {caveat}.")
    betas = [f"β{i}" for i in range(4 if analysis.interaction else 3)]
    header = ["Task", "source", *betas, "R²", "adj. R²", "N"]
    rows, classes = [], []
    for task, fit in analysis.regression.items():
        values = [format_coefficient(v) for v in (fit.params or [None] * len(betas))]
        rows.append(
            [task, "this study", *values, format_number(fit.r2), format_number(fit.r2_adj), str(fit.n)]
        )
        classes.append("")
        row = paper_row(task)
        if row is not None:
            paper = ["-", f"{row.beta1:.6f}", f"{row.beta2:.6f}"]  # β0 is not comparable (paper_verdicts)
            rows.append([task, "paper", *paper, *["-"] * (len(betas) - 3), f"{row.r2:.6f}", "-", "-"])
            classes.append("paper")
    page.table(header, rows, classes)
    if verdicts := paper_verdicts(analysis):
        page.paragraph(
            "Against the paper, coefficient by coefficient: is the paper's value inside our 95% "
            "confidence interval, does ours have its sign, and is ours significant (p < 0.05)? β0, the "
            "prediction at 1 FLOP, is not compared: it moves by −β2·log2 c under any rescaling c of the "
            "FLOP count. Where the study has one controller, log2 FLOPs moves only with the body, and β2 "
            "is marked not comparable."
        )
        page.table(
            ["Task", "term", "ours", "our 95% CI", "std. coef", "paper", "verdict"],
            [
                [task, v.term, format_coefficient(v.estimate),
                 f"[{format_number(v.ci95[0], '.4g')}, {format_number(v.ci95[1], '.4g')}]",
                 format_number(v.standardized, ".3f"), format_coefficient(v.paper), v.words()]
                for task, task_verdicts in verdicts.items()
                for v in task_verdicts
            ],
        )  # fmt: skip
    for task, fit in analysis.regression.items():
        page.heading(3, f"{task}: coefficients")
        _fit_table(page, fit)


def _fit_table(page: Page, fit: OlsFit) -> None:
    if fit.ok:
        assert fit.params is not None and fit.se is not None and fit.ci95 is not None
        assert fit.p is not None and fit.standardized is not None
        rows = [
            [
                f"β{i} {term}",
                format_coefficient(fit.params[i]),
                format_number(fit.se[i], ".4g"),
                f"[{format_number(fit.ci95[i][0], '.4g')}, {format_number(fit.ci95[i][1], '.4g')}]",
                format_p(fit.p[i]),
                format_number(fit.standardized[i], ".3f"),
            ]
            for i, term in enumerate(fit.terms)
        ]
        page.table(["term", "coefficient", "SE", "95% CI", "p", "standardised"], rows)
        page.paragraph(
            f"R² = {format_number(fit.r2, '.4f')}, adjusted R² = {format_number(fit.r2_adj, '.4f')}, N = {fit.n}."
        )
    if fit.warnings:
        page.bullets([("Warning: " if fit.ok else "Not estimated: ") + w for w in fit.warnings])


def tradeoff_section(page: Page, analysis: Analysis, out: Outputs) -> None:
    from morphcomp.plots import save_figure
    from morphcomp.plots.analysis import tradeoff_figure

    dataset = analysis.dataset
    page.heading(2, "Trade-off between morphological and control complexity", "tradeoff")
    page.paragraph(
        "Each point is a run: composite morphological complexity (x) against control complexity (y), "
        "coloured by fitness. The filled contour is the fitted plane on the same colour scale; white "
        "lines are lines of equal predicted fitness."
    )
    for task in tqdm(dataset.tasks, desc="trade-off figures", unit="task", disable=None):
        paths = save_figure(
            tradeoff_figure(dataset.task_frame(task), analysis.regression[task], task=task, x2=analysis.x2),
            page.figures / f"tradeoff-{task_slug(task)}.png",
            formats=("png", "svg"),
        )
        out.files += paths
        page.image(paths[0], f"{task}: trade-off scatter over the fitted plane", width="780px")


def _sensitivity_figures(page: Page, analysis: Analysis, out: Outputs) -> dict[str, Path]:
    """Each task's sensitivity figure (PNG), keyed by task; none without metric levels."""
    from morphcomp.plots import save_figure
    from morphcomp.plots.analysis import sensitivity_figure

    if not analysis.sensitivity:
        return {}
    dataset = analysis.dataset
    figures = {}
    for task in tqdm(dataset.tasks, desc="sensitivity figures", unit="task", disable=None):
        frame = dataset.task_frame(task)
        paths = save_figure(
            sensitivity_figure(frame[frame[analysis.outcome].notna()], task=task, outcome=analysis.outcome),
            page.figures / f"sensitivity-{task_slug(task)}.png",
            formats=("png", "svg"),
        )
        out.files += paths
        figures[task] = paths[0]
    return figures


def sensitivity_section(page: Page, analysis: Analysis, out: Outputs) -> None:
    figures = _sensitivity_figures(page, analysis, out)
    page.heading(2, "Sensitivity to each morphology metric", "sensitivity")
    if not analysis.sensitivity:
        page.paragraph(
            "Not available: the dataset has no normalised metric columns (*_norm), so runs cannot be "
            "grouped by metric level."
        )
        return
    outcome = analysis.outcome
    page.paragraph(
        f"Per task: log2 FLOPs (left) and {outcome} (right) at each level of each metric (the MAP-Elites "
        f"bin of the body, or a derived tertile where a note above says so). The table gives the median {outcome} "
        "[runs] per level and the Kruskal-Wallis p-value for any difference between levels. The per-metric "
        f"regression fits {outcome} on the four normalised metrics plus log2 FLOPs; its standardised "
        "coefficients put each metric's contribution on one scale."
    )
    for task, sens in analysis.sensitivity.items():
        page.heading(3, task)
        if task in figures:
            page.image(figures[task], f"{task}: log2 FLOPs and {outcome} by metric level")
        levels = sorted({level for m in sens.metrics for level in m.levels})
        rows = []
        for m in sens.metrics:
            by_level = {lv: f"{s.median:.4g} [{s.n}]" for lv, s in zip(m.levels, m.response, strict=True)}
            rows.append(
                [
                    m.metric,
                    *(by_level.get(lv, "-") for lv in levels),
                    format_p(m.response_p),
                    format_p(m.log2_flops_p),
                ]
            )
        page.table(
            [
                "metric",
                *(f"level {lv}: median {outcome} [runs]" for lv in levels),
                f"p ({outcome})",
                "p (log2 FLOPs)",
            ],
            rows,
        )
        page.paragraph(f"Per-metric regression: {outcome} ~ the four normalised metrics + log2_flops.")
        _fit_table(page, sens.metric_regression)


def outcomes_section(page: Page, analysis: Analysis, out: Outputs) -> None:
    """The fitness-cost Pareto front per task and robustness against each complexity
    (docs/outcomes.md); where the dataset has no outcome columns, how to get them."""
    from morphcomp.plots import save_figure
    from morphcomp.plots.analysis import pareto_figure, robustness_figure

    dataset = analysis.dataset
    page.heading(2, "Outcomes beyond fitness: cost and robustness", "outcomes")
    costs = [c for c in COST_OUTCOMES if c in dataset.frame and dataset.frame[c].notna().any()]
    robustness = [c for c in robustness_ratio_columns(dataset.frame) if dataset.frame[c].notna().any()]
    if not costs and not robustness:
        page.paragraph(
            "Not available: the dataset has no outcome columns. A study computes them for every run "
            "when its spec has an [outcomes] table with energy = true and robustness = true (options "
            "episodes and seed); see docs/outcomes.md. They can also be measured for one run with "
            "morphcomp evaluate RUN_DIR --energy --robustness."
        )
        return
    page.paragraph(
        "Costs and robustness are measured on each run's deterministic evaluation episodes (docs/outcomes.md). "
        "The Pareto front of a task holds the runs that no other run beats on both fitness and cost: "
        "which bodies and controllers reach a fitness at the lowest cost. Runs whose cost is undefined "
        "(e.g. the cost of transport of a robot that did not move forward) are left out of that front."
    )
    for task in dataset.tasks:
        frame = dataset.task_frame(task)
        page.heading(3, task)
        task_costs = [c for c in costs if frame[c].notna().any()]
        if task_costs:
            paths = save_figure(pareto_figure(frame, task=task, costs=task_costs),
                                page.figures / f"pareto-{task_slug(task)}.png", formats=("png", "svg"))  # fmt: skip
            out.files += paths
            page.image(paths[0], f"{task}: fitness against cost, with the Pareto front")
        for cost in task_costs:
            front = pareto_front(frame, cost=cost)
            page.paragraph(f"Pareto front of fitness against {cost}, from the lowest cost up:")
            page.table(
                ["body", "controller", "fitness", cost],
                [[str(r["body"]), str(r["controller"]), format_cell(r["fitness"]), format_cell(r[cost])] for _, r in front.iterrows()],
            )  # fmt: skip
        task_robustness = [c for c in robustness if frame[c].notna().any()]
        if task_robustness:
            paths = save_figure(robustness_figure(frame, task=task, columns=task_robustness),
                                page.figures / f"robustness-{task_slug(task)}.png", formats=("png", "svg"))  # fmt: skip
            out.files += paths
            page.image(
                paths[0], f"{task}: robustness (fraction of the unperturbed return kept) against complexity"
            )
        else:
            page.paragraph("No robustness outcome is defined for this task's runs.")


def learning_curves_section(page: Page, inputs: ReportInputs, out: Outputs) -> None:
    from morphcomp.plots import save_figure
    from morphcomp.plots.analysis import learning_curves_figure

    page.heading(2, "Learning curves", "curves")
    if inputs.curves is None or not len(inputs.curves):
        page.paragraph("No learning curves: none were given with the dataset.")
        out.notes.append("no learning curves were given")
        return
    tasks = [t for t in inputs.dataset.tasks if t in set(inputs.curves["task"])]
    paths = save_figure(
        learning_curves_figure(inputs.curves, tasks=tasks),
        page.figures / "learning-curves.png",
        formats=("png", "svg"),
    )
    out.files += paths
    page.image(
        paths[0], "Evaluation return during training, every run (thin) and per-controller median (bold)"
    )


def beyond_section(page: Page, inputs: ReportInputs, analysis: Analysis, out: Outputs) -> None:
    """Budget sensitivity, the seed-noise ceiling beside R², and transfer to EvoGym
    (:mod:`morphcomp.analysis.budget`), each where its inputs exist, else why not."""
    from morphcomp.analysis import budget, comparisons
    from morphcomp.plots import save_figure
    from morphcomp.plots.budget import budget_sensitivity_figure

    dataset = analysis.dataset
    page.heading(2, "Beyond the paper: training budget, seed noise, transfer", "beyond")
    page.heading(3, "Budget sensitivity")
    checkpoints = 0 if inputs.curves is None else inputs.curves["timestep"].nunique()
    if checkpoints < 2:
        page.paragraph("Not available: it needs learning curves with at least two evaluation checkpoints.")
    else:
        try:
            frame = budget.budget_sensitivity(inputs.curves, dataset, x2=analysis.x2)
        except MorphcompError as err:
            page.paragraph(f"Not available: {err}.")
        else:
            paths = save_figure(
                budget_sensitivity_figure(frame),
                page.figures / "budget-sensitivity.png",
                formats=("png", "svg"),
            )
            out.files += paths
            page.paragraph(
                f"{model_formula(analysis.x2, False)} refitted at every evaluation checkpoint, on the best "
                "fitness each run had reached by then: β1, β2 and R² against training steps, with 95% intervals."
            )
            page.image(paths[0], "β1, β2 and R² against training steps")
            page.bullets([check.sentence() for check in budget.half_budget_conclusions(frame)])
    page.heading(3, "Seed noise and the noise ceiling")
    if inputs.replicates is None:
        page.paragraph(
            "Not computed: give runs repeated over seeds (morphcomp report ... --replicates STUDY_DIR|DATA.csv)."
        )
    else:
        try:
            ceilings = budget.noise_ceiling(inputs.replicates, reference=dataset)
        except MorphcompError as err:
            page.paragraph(f"Not available: {err}.")
        else:
            page.paragraph(
                f"From {inputs.replicates.source}: the pooled between-seed variance of fitness s_w², and the "
                "highest R² any model of body and controller could reach on this study, 1 − s_w² / s_T², "
                f"beside the R² of {model_formula(analysis.x2, analysis.interaction)} above."
            )
            page.table(
                ["Task", "replicate groups", "runs", "between-seed sd", "noise ceiling", "R² (the model above)"],
                [
                    [task, str(c.groups), str(c.runs), f"{c.between_seed_sd:.4g}", f"{c.ceiling:.4f}",
                     format_number(analysis.regression[task].r2 if task in analysis.regression else None, ".4f")]
                    for task, c in ceilings.items()
                ],
            )  # fmt: skip
            refused = budget.protocol_mismatches(inputs.replicates, dataset)
            if refused:
                page.bullets([f"No ceiling for {reason}." for reason in refused.values()])
    page.heading(3, "Transfer to EvoGym")
    if "evogym_fitness" not in dataset.frame:
        page.paragraph(
            "Not available: the runs were not re-evaluated in EvoGym ([outcomes] transfer = true in the spec)."
        )
        return
    summaries = comparisons.transfer_summary(dataset)
    if all(t.n == 0 for t in summaries.values()):
        page.paragraph("Not available: no run has a finite evogym_fitness (see the transfer_error column).")
        return
    page.paragraph(
        "Each run's best policy played again in real EvoGym (evogym_fitness) against the fitness the "
        "training backend measured: the regression above uses the latter."
    )
    _transfer_table(page, summaries)
    if own_goals := comparisons.own_goals_transfer_summary(dataset):
        page.paragraph(
            "The same policies in EvoGym with EvoGym's own goal draws (evogym_own_goals_fitness), "
            "not the goal sequences of the episodes the fitness was measured on:"
        )
        _transfer_table(page, own_goals)


def _transfer_table(page: Page, summaries: dict[str, TransferSummary]) -> None:
    page.table(
        ["Task", "N", "fitness", "EvoGym", "difference [95% CI]", "Spearman", "median ratio", "≥ 80% kept"],
        [
            [task, str(t.n), format_number(none_if_nan(t.fitness_mean), ".4f"), format_number(none_if_nan(t.evogym_mean), ".4f"),
             f"{format_number(none_if_nan(t.difference), '.4f')} [{format_number(none_if_nan(t.difference_ci_low), '.4g')}, "
             f"{format_number(none_if_nan(t.difference_ci_high), '.4g')}]",
             format_number(none_if_nan(t.spearman), ".3f"), format_number(none_if_nan(t.ratio_median), ".3f"),
             format_number(none_if_nan(t.kept_80), ".3f")]
            for task, t in summaries.items()
        ],
    )  # fmt: skip


def archive_section(page: Page, study_dir: Path | None, out: Outputs) -> None:
    page.heading(2, "MAP-Elites archive", "archive")
    shown = False
    for name, caption in (("archive.png", "MAP-Elites archive"), ("gallery.png", "Body gallery")):
        if study_dir is None or not (study_dir / "bodies" / name).exists():
            continue
        try:
            figure = read_inside(study_dir, f"bodies/{name}")
        except (LinkRefused, OSError) as err:
            out.notes.append(f"the archive figure left out: {first_line(err)}")
            continue
        target = page.figures / f"map-elites-{name}"
        atomic_write_bytes(target, figure)
        out.files.append(target)
        page.image(target, caption)
        shown = True
    if not shown:
        where = (
            "the study has no bodies/archive.png or gallery.png"
            if study_dir is not None
            else "the report was made from a CSV"
        )
        page.paragraph(f"No archive figures: {where}.")


def best_runs(dataset: Dataset) -> dict[str, pd.Series]:
    frame = dataset.frame
    return {task: frame.loc[frame[frame["task"] == task]["fitness"].idxmax()] for task in dataset.tasks}


def best_section(page: Page, inputs: ReportInputs, render_gifs: bool, out: Outputs) -> None:
    from morphcomp.bodies.body import Body, InvalidBodyError
    from morphcomp.plots import save_figure
    from morphcomp.plots.analysis import body_figure

    page.heading(2, "Best robot per task", "best")
    best = best_runs(inputs.dataset)
    columns = [
        c
        for c in ("controller", "seed", "composite", "log2_flops", "body", "run_key")
        if c in inputs.dataset.frame
    ]
    page.table(
        ["task", "fitness", *columns],
        [
            [task, f"{row['fitness']:.6g}", *(format_cell(row[c]) for c in columns)]
            for task, row in best.items()
        ],
    )
    page.paragraph(
        "Bodies are drawn in EvoGym's colours: white empty, black rigid, grey soft, orange horizontal "
        "actuator, blue vertical actuator."
    )
    for task, row in tqdm(best.items(), desc="best robots", unit="task", disable=None):
        slug = task_slug(task)
        if "body" in row and isinstance(row["body"], str):
            try:
                grid = Body.from_text(row["body"]).grid
            except InvalidBodyError as err:
                out.notes.append(f"{task}: the best run's body text is not a valid body ({err})")
            else:
                out.files += save_figure(
                    body_figure(grid, title=f"{task}: best body"), page.out_dir / "best" / f"{slug}-body.png"
                )
                page.image(out.files[-1], f"{task}: best body (fitness {row['fitness']:.4g})", width="260px")
        gif = page.out_dir / "best" / f"{slug}.gif"
        reason, caption = (
            render_gif(inputs.study_dir, row.get("run_key"), gif)
            if render_gifs
            else ("no GIF: rendering was turned off (--no-gif)", "")
        )
        if reason is None:
            out.files.append(gif)
            page.image(gif, f"{task}: {caption}", width="600px")
        else:
            out.notes.append(f"{task}: {reason}")
            page.paragraph(f"{task}: {reason}.")


def task_slug(task: str) -> str:
    """A file-name-safe form of ``task``, distinct for distinct names (``a.b`` and ``a_b`` get different
    files): ASCII letters, digits and ``-`` are kept, every other UTF-8 byte becomes ``_`` and two hex
    digits, so ``Walker-v0`` stays ``Walker-v0``. A slug too long for a file name (255 bytes) is cut,
    with a hash of the whole name to keep it distinct."""
    slug = "".join(
        chr(byte) if chr(byte).isascii() and (chr(byte).isalnum() or chr(byte) == "-") else f"_{byte:02x}"
        for byte in task.encode()
    )
    if len(slug) > _SLUG_CHARS:
        slug = f"{slug[: _SLUG_CHARS - 17]}-{hashlib.sha256(task.encode()).hexdigest()[:16]}"
    return slug


# The longest slug: its figure names (a prefix, the slug, a suffix) stay far within 255 bytes.
_SLUG_CHARS = 120


def caveats_section(page: Page, analysis: Analysis) -> None:
    items = [
        "Fitness is the best evaluation mean return seen during training: the maximum of several noisy "
        "evaluations, so it is biased upward, more so for runs evaluated more often.",
        "Standard errors, confidence intervals and p-values assume independent errors of equal variance. "
        "Runs that share a body or a controller are not independent, so the intervals are likely too narrow.",
    ]
    for task, fit in analysis.regression.items():
        task_frame = analysis.dataset.task_frame(task)
        parts = [f"{task}: N = {fit.n} runs"]
        if "body_key" in task_frame:
            parts.append(f"{task_frame['body_key'].nunique()} bodies")
        if "controller" in task_frame:
            parts.append(f"{task_frame['controller'].nunique()} controller sizes")
        if {"body_key", "controller", "seed"} <= set(task_frame):
            per_pair = task_frame.groupby(["body_key", "controller"])["seed"].nunique()
            seeds = (
                f"{per_pair.min()}"
                if per_pair.min() == per_pair.max()
                else f"{per_pair.min()}-{per_pair.max()}"
            )
            parts.append(f"{seeds} seed(s) per body and controller")
        text = ", ".join(parts) + "."
        if fit.ok and fit.r2 is not None:
            text += f" The plane explains {100 * fit.r2:.1f}% of the variance in fitness (R² = {fit.r2:.3f})"
            text += "; most of it is left unexplained." if fit.r2 < 0.5 else "."
        elif not fit.ok:
            text += " No regression was fitted: " + "; ".join(fit.warnings) + "."
        if {"body_key", "controller", "seed"} <= set(task_frame) and per_pair.max() == 1:
            text += (
                " Each body-controller pair was trained once, so the run-to-run variance of RL is part of the "
                "residual and cannot be separated from the effects."
            )
        x2 = task_frame[analysis.x2].to_numpy(float)
        x1 = task_frame["composite"].to_numpy(float)
        if len(x1) > 2 and np.ptp(x1) > 0 and np.ptp(x2) > 0:
            r = float(np.corrcoef(x1, x2)[0, 1])
            if abs(r) >= 0.3:
                text += (
                    f" Composite and {analysis.x2} are correlated (r = {r:.2f}): the controller's FLOPs grow with "
                    "the body's observation and action sizes, so β1 and β2 are partly confounded."
                )
        items.append(text)
    items.append(
        "The paper's table has no N, seeds or standard errors, and its text quotes composite values of 1.0-1.5 "
        "although it defines the composite as a mean of normalised metrics (0-1 here); its β1 may be on "
        "another scale, so compare signs and R² before magnitudes."
    )
    items += [f"Data: {note}." for note in analysis.dataset.notes]
    page.heading(2, "Caveats", "caveats")
    page.bullets(items)


def versions_section(page: Page) -> None:
    rows = [["python", platform.python_version()], ["morphcomp", __version__]]
    for name in VERSION_PACKAGES:
        try:
            rows.append([name, importlib.metadata.version(name)])
        except importlib.metadata.PackageNotFoundError:
            rows.append([name, "not installed"])
    rows.append(["platform", platform.platform()])
    page.heading(2, "Software versions", "versions")
    page.table(["package", "version"], rows)
