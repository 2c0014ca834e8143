"""``morphcomp analyze STUDY_DIR|DATA.csv [--json] [--x2 ...] [--interaction] [--outcome ...]``: the
paper's regression table per task beside the paper's (of fitness, or of any outcome column), and the
sensitivity analysis."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# The one list of --x2 choices (equal to morphcomp.analysis.regression.X2Column); kept here, not in
# morphcomp.analysis.regression, so that building the CLI parser does not import pandas and statsmodels.
X2_CHOICES = ("log2_flops", "flops")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "analyze", help="regress fitness on morphological and control complexity, per task"
    )
    parser.add_argument(
        "data",
        type=Path,
        metavar="STUDY_DIR|DATA.csv",
        help="a study directory, or a dataset (.csv, or .parquet as study export writes it)",
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument(
        "--x2",
        choices=X2_CHOICES,
        default="log2_flops",
        help="control-complexity regressor (default: log2_flops, as in the paper)",
    )
    parser.add_argument("--interaction", action="store_true", help="add the composite·x2 interaction term")
    parser.add_argument(
        "--outcome",
        default="fitness",
        metavar="COLUMN",
        help="the response: fitness (default, the paper's) or an outcome column of docs/outcomes.md, "
        "e.g. effort, cost_of_transport, robustness_action_0.1; runs where it is NaN are left out",
    )
    _add_extra_analyses(parser)
    parser.set_defaults(run=run)


def _add_extra_analyses(parser: argparse.ArgumentParser) -> None:
    """The analyses of morphcomp.analysis.budget (docs/analysis.md); any of them replaces the table."""
    extra = parser.add_argument_group("analyses beyond the paper's (morphcomp.analysis.budget)")
    extra.add_argument(
        "--budget-sensitivity",
        action="store_true",
        help="refit the regression at every evaluation checkpoint of the learning curves",
    )
    extra.add_argument("--curves", type=Path, metavar="CURVES.csv", help="learning curves for a dataset file")
    extra.add_argument(
        "--figure", type=Path, metavar="PATH", help="write the budget-sensitivity figure (png, svg)"
    )
    extra.add_argument(
        "--noise-ceiling",
        type=Path,
        metavar="REPLICATES",
        help="seed noise and noise ceiling from the runs of this study or dataset repeated over seeds",
    )
    extra.add_argument(
        "--transfer",
        action="store_true",
        help="the training backend's fitness against the EvoGym re-evaluation (evogym_fitness) per task",
    )
    extra.add_argument(
        "--interaction-comparison",
        action="store_true",
        help="fit the paper's model and the composite·x2 interaction model side by side",
    )
    extra.add_argument(
        "--sweep-figure",
        type=Path,
        metavar="PATH",
        help="write the control sweep's figure (png, svg): the outcome against log2 FLOPs, a line per body "
        "and the mean over bodies with its 95 %% CI, per task",
    )
    extra.add_argument(
        "--paired",
        type=Path,
        metavar="DATA",
        help="pair this dataset's runs with the same runs (body, task, controller, seed) of another",
    )
    extra.add_argument(
        "--confounded",
        type=Path,
        metavar="DATA",
        help="compare β2 with that of a study or dataset whose x2 moves only with the body (the paper's design)",
    )


def run(args: argparse.Namespace) -> int:
    from morphcomp.analysis.regression import analyze
    from morphcomp.analysis.tables import format_text
    from morphcomp.dataset.validated import load_dataset
    from morphcomp.fileio import check_writable_parent

    for flag, path in (("--figure", args.figure), ("--sweep-figure", args.sweep_figure)):
        if path is not None:
            check_writable_parent(path, flag)

    if (
        args.budget_sensitivity
        or args.noise_ceiling is not None
        or args.transfer
        or args.interaction_comparison
        or args.confounded is not None
        or args.paired is not None
        or args.sweep_figure is not None
    ):
        from morphcomp.errors import MorphcompError

        if (args.outcome != "fitness" and args.sweep_figure is None) or args.interaction:
            raise MorphcompError(
                "--outcome and --interaction shape the regression table only; the budget, noise-ceiling, "
                "transfer, interaction-comparison, --confounded and --paired analyses use fitness and their own "
                "models: drop one or the other"
            )
        return _run_analyses(args)
    analysis = analyze(
        load_dataset(args.data), x2=args.x2, interaction=args.interaction, outcome=args.outcome
    )
    if args.json:
        print(json.dumps(analysis.to_json(), indent=2, allow_nan=False))
    else:
        print(format_text(analysis))
    return 0


def _run_analyses(args: argparse.Namespace) -> int:
    """``morphcomp analyze`` with ``--budget-sensitivity``, ``--noise-ceiling``, ``--transfer`` or
    ``--interaction-comparison``: prints those analyses (text, or one JSON object with ``--json``)."""
    from dataclasses import asdict

    from morphcomp.analysis import budget, comparisons, tables
    from morphcomp.analysis.regression import regress
    from morphcomp.dataset.validated import load_dataset

    dataset = load_dataset(args.data)
    text: list[str] = [
        f"dataset: {dataset.source} ({len(dataset.frame)} runs, {len(dataset.tasks)} tasks)",
        *(f"note: {note}" for note in dataset.notes),
    ]
    document: dict[str, object] = {"dataset": {"source": dataset.source, "n": len(dataset.frame)}}
    if args.budget_sensitivity:
        frame = budget.budget_sensitivity(tables.load_curves(args.data, args.curves), dataset, x2=args.x2)
        checks = budget.half_budget_conclusions(frame)
        text += ["", *tables.format_budget(frame, checks, args.x2)]
        document["budget_sensitivity"] = {
            "rows": tables.records(frame),
            "half_budget": [asdict(c) for c in checks],
        }
        if args.figure is not None:
            from morphcomp.plots import save_figure
            from morphcomp.plots.budget import budget_sensitivity_figure

            written = save_figure(budget_sensitivity_figure(frame), args.figure, formats=("png", "svg"))
            text.append(f"figure: {', '.join(str(p) for p in written)}")
    if args.noise_ceiling is not None:
        replicates = load_dataset(args.noise_ceiling)
        ceilings = budget.noise_ceiling(replicates, reference=dataset)
        fits = regress(dataset, x2=args.x2)
        r2 = {task: fits[task].r2 if task in fits else None for task in ceilings}
        refused = budget.protocol_mismatches(replicates, dataset)
        text += ["", f"replicates: {replicates.source}", *tables.format_noise(ceilings, r2)]
        text += [f"  no ceiling: {reason}" for reason in refused.values()]
        document["noise_ceiling"] = {
            task: {**asdict(c), "between_seed_sd": c.between_seed_sd, "r2": r2[task]}
            for task, c in ceilings.items()
        }
        if refused:
            document["noise_ceiling_refused"] = refused
    if args.transfer:
        summaries = comparisons.transfer_summary(dataset)
        text += ["", *tables.format_transfer(summaries)]
        document["transfer"] = {task: comparisons.json_object(t) for task, t in summaries.items()}
        if own_goals := comparisons.own_goals_transfer_summary(dataset):
            text += ["", *tables.format_transfer(own_goals, title=tables.OWN_GOALS_TITLE)]
            document["transfer_own_goals"] = {
                task: comparisons.json_object(t) for task, t in own_goals.items()
            }
    if args.interaction_comparison:
        frame = comparisons.interaction_comparison(dataset, x2=args.x2)
        text += ["", *tables.format_interaction(frame)]
        document["interaction_comparison"] = tables.records(frame)
    if args.paired is not None:
        other = load_dataset(args.paired)
        pairs = comparisons.paired_comparison(dataset, other)
        text += ["", *tables.format_paired(pairs, dataset, other)]
        document["paired"] = {task: comparisons.json_object(c) for task, c in pairs.items()}
    if args.confounded is not None:
        confounded = load_dataset(args.confounded)
        designs = comparisons.design_comparison(dataset, confounded, x2=args.x2)
        text += ["", *tables.format_designs(designs, confounded.source)]
        document["design_comparison"] = {task: comparisons.json_object(c) for task, c in designs.items()}
    if args.sweep_figure is not None:
        from morphcomp.plots import save_figure
        from morphcomp.plots.sweep import control_sweep_figure

        figure = control_sweep_figure(dataset.frame, args.outcome)
        written = save_figure(figure, args.sweep_figure, formats=("png", "svg"))
        means = comparisons.controller_means(dataset.frame, args.outcome)
        text += [
            "",
            *tables.format_sweep_means(means, args.outcome),
            f"figure: {', '.join(str(p) for p in written)}",
        ]
        document["sweep_means"] = tables.records(means)
    print(json.dumps(document, indent=2, allow_nan=False) if args.json else "\n".join(text))
    return 0
