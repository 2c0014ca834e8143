"""``morphcomp demo``: the README's main job, the demo study end to end, then its report."""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_SPEC = Path(__file__).resolve().parents[3] / "studies" / "demo.toml"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("demo", help="run the demo study (studies/demo.toml) and write its report")
    parser.add_argument(
        "--spec", type=Path, default=DEFAULT_SPEC, help="study spec (default: studies/demo.toml)"
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="study folder (default: out/demo)")
    parser.add_argument("--workers", type=int, help="concurrent runs (default: one per core)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import time
    from dataclasses import replace

    from morphcomp.errors import MorphcompError
    from morphcomp.report import ReportInputs, default_out_dir, write_report
    from morphcomp.store import load_dataset
    from morphcomp.study import run_study
    from morphcomp.study_spec import StudySpec

    if args.workers is not None and args.workers <= 0:
        raise MorphcompError(f"--workers must be a positive integer, got {args.workers}")
    started = time.monotonic()
    spec = StudySpec.load(args.spec)
    executor = replace(spec.executor, workers=args.workers) if args.workers else spec.executor
    print(f"demo: running {args.spec} into {args.out}")
    counts = run_study(spec, args.spec.read_text(), args.out, executor=executor)
    print(
        f"demo: {counts['done']} runs done, {counts['failed']} failed in {time.monotonic() - started:.0f} s"
    )
    frame = load_dataset(args.out)
    if frame.empty:
        print("demo: no run finished; see `morphcomp study status` for the reasons")
        return 1
    summary = frame.groupby(["task", "controller"]).agg(
        runs=("fitness", "size"), fitness=("fitness", "mean"), log2_flops=("log2_flops", "mean")
    )
    print(summary.to_string(float_format=lambda v: f"{v:.3f}"))
    files = write_report(ReportInputs.from_study(args.out), default_out_dir(args.out))
    for note in files.notes:
        print(f"note: {note}")
    print(f"demo: finished in {time.monotonic() - started:.0f} s; the report is {files.html.resolve()}")
    return 0 if not counts["failed"] else 1
