"""``morphcomp report STUDY_DIR|DATA.csv [--out DIR]``: a self-contained report.html and report.md."""

from __future__ import annotations

import argparse
from pathlib import Path

from morphcomp.commands.analyze import X2_CHOICES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("report", help="write report.html and report.md for a study")
    parser.add_argument(
        "data", type=Path, metavar="STUDY_DIR|DATA.csv", help="a study directory or a dataset CSV"
    )
    parser.add_argument(
        "--out", type=Path, help="report folder (default: STUDY_DIR/report, or DATA-report beside a CSV)"
    )
    parser.add_argument(
        "--curves",
        type=Path,
        metavar="CURVES.csv",
        help="learning curves for a CSV dataset (a study has its own)",
    )
    parser.add_argument(
        "--replicates",
        type=Path,
        metavar="STUDY_DIR|DATA.csv",
        help="runs repeated over seeds, for the seed-noise ceiling beside R² (e.g. a reproduction-seeds study)",
    )
    parser.add_argument("--x2", choices=X2_CHOICES, default="log2_flops", help="control-complexity regressor")
    parser.add_argument("--interaction", action="store_true", help="add the composite·x2 interaction term")
    parser.add_argument("--no-gif", action="store_true", help="do not render the best robots' GIFs")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from morphcomp.errors import MorphcompError
    from morphcomp.fileio import check_writable_parent

    if args.out is not None:
        check_writable_parent(args.out)
    from morphcomp.report.inputs import ReportInputs, default_out_dir
    from morphcomp.report.writer import write_report

    if args.data.is_dir():
        if args.curves is not None:
            raise MorphcompError(
                "--curves is for a CSV dataset; a study directory has its own learning curves"
            )
        inputs = ReportInputs.from_study(args.data)
    else:
        inputs = ReportInputs.from_csv(args.data, curves_csv=args.curves)
    if args.replicates is not None:
        from dataclasses import replace

        from morphcomp.dataset.validated import load_dataset

        inputs = replace(inputs, replicates=load_dataset(args.replicates))
    files = write_report(
        inputs,
        args.out or default_out_dir(args.data),
        x2=args.x2,
        interaction=args.interaction,
        render_gifs=not args.no_gif,
    )
    print(f"wrote {files.html}")
    print(f"wrote {files.markdown} ({len(files.figures)} figure files in {files.directory})")
    for note in files.notes:
        print(f"note: {note}")
    return 0
