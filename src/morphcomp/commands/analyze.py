"""``morphcomp analyze STUDY_DIR|DATA.csv [--json] [--x2 ...] [--interaction] [--outcome ...]``: the
paper's regression table per task beside the paper's (of fitness, or of any outcome column), and the
sensitivity analysis."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# The one list of --x2 choices (equal to morphcomp.analysis.X2Column); kept here, not in
# morphcomp.analysis, so that building the CLI parser does not import pandas and statsmodels.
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
    """The analyses of morphcomp.analysis_budget (docs/analysis.md); any of them replaces the table."""
    extra = parser.add_argument_group("analyses beyond the paper's (morphcomp.analysis_budget)")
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
    from morphcomp.analysis import analyze, format_text, load_dataset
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
        from morphcomp.analysis_budget import run_cli
        from morphcomp.errors import MorphcompError

        if (args.outcome != "fitness" and args.sweep_figure is None) or args.interaction:
            raise MorphcompError(
                "--outcome and --interaction shape the regression table only; the budget, noise-ceiling, "
                "transfer, interaction-comparison, --confounded and --paired analyses use fitness and their own "
                "models: drop one or the other"
            )
        return run_cli(args)
    analysis = analyze(
        load_dataset(args.data), x2=args.x2, interaction=args.interaction, outcome=args.outcome
    )
    if args.json:
        print(json.dumps(analysis.to_json(), indent=2, allow_nan=False))
    else:
        print(format_text(analysis))
    return 0
