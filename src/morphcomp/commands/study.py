"""``morphcomp study run|status|export``: run a whole grid of trainings from one spec file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from morphcomp.training.batch_progress import BatchProgress


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("study", help="run, resume, inspect and export studies")
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    run = actions.add_parser("run", help="run or resume a study (re-run the same command to resume)")
    run.add_argument("spec", type=Path, help="study spec (TOML), e.g. studies/demo.toml")
    run.add_argument("--out", type=Path, required=True, metavar="STUDY_DIR", help="study folder")
    run.add_argument("--executor", choices=["local", "ray"], help="override the spec's executor kind")
    run.add_argument("--workers", type=int, help="concurrent runs (default: one per core)")
    run.add_argument("--ray-address", help="connect to this Ray cluster (default: start a local one)")
    run.add_argument("--max-attempts", type=int, help="starts allowed per run before it stays failed")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument(
        "--outcomes-only",
        action="store_true",
        help="train nothing: compute the spec's [outcomes] of the runs done so far, then stop",
    )
    run.set_defaults(run=run_study_command)

    status = actions.add_parser("status", help="print counts, ETA and failures of a study")
    status.add_argument("study_dir", type=Path, metavar="STUDY_DIR")
    status.set_defaults(run=status_command)

    export = actions.add_parser("export", help="write one row per done run as CSV or Parquet")
    export.add_argument("study_dir", type=Path, metavar="STUDY_DIR")
    export.add_argument("--out", type=Path, required=True, help="data.csv or data.parquet")
    export.add_argument(
        "--curves",
        type=Path,
        metavar="CURVES.csv",
        help="also write the done runs' learning curves (what analyze and report take as --curves)",
    )
    export.set_defaults(run=export_command)


def run_study_command(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from morphcomp.errors import MorphcompError
    from morphcomp.studies.driver import run_study
    from morphcomp.studies.executors import check_ray_address
    from morphcomp.studies.spec import StudySpec

    spec = StudySpec.load(args.spec)
    for name in ("workers", "max_attempts"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise MorphcompError(f"--{name.replace('_', '-')} must be a positive integer, got {value}")
    executor = replace(
        spec.executor,
        **{
            key: value
            for key, value in {
                "kind": args.executor,
                "workers": args.workers,
                "ray_address": args.ray_address,
                "max_attempts": args.max_attempts,
            }.items()
            if value is not None
        },
    )
    if executor.ray_address and executor.kind != "ray":
        executor = replace(executor, kind="ray")
    if executor.ray_address:
        check_ray_address(executor.ray_address)  # before the study folder is made or a bar drawn
    spec_text = args.spec.read_text()
    counts = run_study(
        spec,
        spec_text,
        args.out,
        executor=executor,
        progress=not args.no_progress,
        train=not args.outcomes_only,
    )
    print(
        f"study {spec.name}: {counts['done']} done, {counts['failed']} failed, "
        f"{counts['pending'] + counts['running']} not run, in {args.out}"
    )
    if counts["failed"]:
        print(f"see the failures with: morphcomp study status {args.out}")
    return 1 if counts["failed"] else 0


def _duration(seconds: float) -> str:
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h {minutes:02d}m" if hours else f"{minutes}m {secs:02d}s"


def status_command(args: argparse.Namespace) -> int:
    from morphcomp.studies.driver import study_status

    status = study_status(args.study_dir)
    total = sum(status.counts.values())
    print(f"study {status.name} in {args.study_dir}: {total} runs")
    for name, count in status.counts.items():
        print(f"  {name:<8} {count:>6}")
    if status.mean_run_s is None:
        print("ETA: unknown until the first run is done")
    else:
        unit, units = ("batch", "batches") if status.batched else ("run", "runs")
        together = " (its runs train together)" if status.batched else ""
        print(
            f"mean {unit} {_duration(status.mean_run_s)}{together}; ETA {_duration(status.eta_s or 0.0)} "
            f"for the remaining {_count(status.remaining_batches, unit, units)} "
            f"at {_count(status.workers, 'worker', 'workers')}"
        )
    for batch in status.batches:
        print(_batch_line(batch))
    for run_key, attempts, error in status.failures:
        print(f"failed  {run_key} (attempts {attempts}): {error}")
    return 0


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def _batch_line(batch: BatchProgress) -> str:
    """One line on a batch in training (or cut short), from its progress file."""
    import time

    share = 100.0 * batch.update / batch.updates if batch.updates else 0.0
    saved = (
        "no checkpoint yet"
        if batch.checkpoint_update is None
        else f"checkpoint at update {batch.checkpoint_update}"
    )
    return (
        f"batch   {batch.batch}: update {batch.update:,} of {batch.updates:,} ({share:.0f} %), "
        f"{batch.timesteps:,} of {batch.timesteps_total:,} steps for each of {batch.lanes} runs; {saved}; "
        f"written {_duration(max(time.time() - batch.written_at, 0.0))} ago"
    )


def export_command(args: argparse.Namespace) -> int:
    from morphcomp.dataset.rows import export_curves, export_dataset

    rows = export_dataset(args.study_dir, args.out)
    print(f"wrote {rows} rows to {args.out}")
    if args.curves is not None:
        points = export_curves(args.study_dir, args.curves)
        print(f"wrote {points} learning-curve points to {args.curves}")
    return 0
