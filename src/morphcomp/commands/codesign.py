"""``morphcomp codesign SPEC --out DIR [--algorithm map-elites|ga|random]``: quality-diversity search
over body and controller size with trained fitness, then its report (docs/codesign.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

# Equal to morphcomp.codesign.spec.ALGORITHMS (a test holds them equal); kept here so that building
# the parser imports nothing of the co-design.
ALGORITHM_CHOICES = ("map-elites", "ga", "random")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "codesign", help="search bodies and controller sizes together, with trained fitness (resumable)"
    )
    parser.add_argument("spec", type=Path, help="co-design spec (TOML), e.g. studies/codesign-demo.toml")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="the co-design's folder")
    parser.add_argument(
        "--algorithm",
        choices=ALGORITHM_CHOICES,
        help="override the spec's codesign.algorithm (one folder holds one algorithm's run)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-report", action="store_true", help="write no report at the end")
    parser.add_argument(
        "--compare",
        type=Path,
        nargs="*",
        default=[],
        metavar="DIR",
        help="other co-design folders (of the same task) whose curves the report draws beside this one's",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from morphcomp.codesign.driver import run_codesign
    from morphcomp.codesign.spec import CodesignSpec
    from morphcomp.fileio import check_writable_parent

    spec = CodesignSpec.load(args.spec)
    check_writable_parent(args.out, "--out")
    result = run_codesign(
        spec, args.spec.read_text(), args.out, algorithm=args.algorithm, progress=not args.no_progress
    )
    last = result.generations[-1]
    print(
        f"codesign {spec.name}: {last.evaluations} children in {len(result.generations)} generations, "
        f"{last.env_steps:,} env steps; coverage {last.coverage:.0%}, QD-score {last.qd_score:.3f}, "
        f"best fitness {last.best:.3f}"
    )
    if not args.no_report:
        from morphcomp.report.codesign import write_codesign_report

        page = write_codesign_report(args.out, compare=args.compare)
        print(f"codesign {spec.name}: report {page}")
    return 0
