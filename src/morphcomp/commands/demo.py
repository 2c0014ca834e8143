"""``morphcomp demo``: the README's main job, a small study end to end, then its report.

By default the study is ``studies/demo.toml``, trained on the fast backend (batched JAX PPO on
:mod:`morphcomp.sim`). A fast run's fitness is measured in the fast simulator, so the spec's outcome
stage also re-evaluates every done run's best policy in real EvoGym, with the run's own evaluation
protocol (``[outcomes] transfer = true``, docs/outcomes.md); the demo prints both fitnesses, the
best run's in EvoGym, and writes them to ``STUDY_DIR/evogym_fitness.csv``. The report's GIFs are
drawn by EvoGym's renderer.

``--backend evogym`` runs the old demo, ``studies/demo-evogym.toml``: Stable-Baselines3 on real
EvoGym (so its fitness is already EvoGym's) with a budget that checks that path but is too small to
learn. ``--spec`` runs any spec the same way.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from morphcomp.errors import MorphcompError
from morphcomp.training.backends import BACKENDS, EVOGYM

if TYPE_CHECKING:
    import pandas as pd

STUDIES = Path(__file__).resolve().parents[3] / "studies"
DEFAULT_DEMO = STUDIES / "demo.toml"
"""The demo without ``--backend``; another backend's is ``studies/demo-BACKEND.toml``."""
EVOGYM_FITNESS_CSV = "evogym_fitness.csv"


def bundled_demo(backend: str | None) -> Path:
    """The bundled demo spec of ``backend`` (None: the default demo, whichever backend it names).

    Raises:
        MorphcompError: no bundled spec trains on ``backend``.
    """
    from morphcomp.studies.spec import StudySpec

    if backend is None:
        return DEFAULT_DEMO
    for path in (STUDIES / f"demo-{backend}.toml", DEFAULT_DEMO):
        if path.is_file() and StudySpec.load(path).backend == backend:
            return path
    raise MorphcompError(f"no bundled demo trains on the {backend} backend; give --spec SPEC instead")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``morphcomp demo`` to the CLI's subcommands."""
    parser = subparsers.add_parser(
        "demo", help="run the demo study (studies/demo.toml, fast backend) and write its report"
    )
    parser.add_argument(
        "--backend",
        choices=sorted(BACKENDS),
        help="the backend's bundled demo: studies/demo.toml is the fast backend's, batched JAX PPO on "
        "the fast simulator (the default); studies/demo-evogym.toml is Stable-Baselines3 on real EvoGym",
    )
    parser.add_argument("--spec", type=Path, help="run this study spec (and its backend) instead")
    parser.add_argument(
        "--out",
        type=Path,
        help="study folder (default: out/ and the spec's name: out/demo, out/demo-evogym with --backend evogym)",
    )
    parser.add_argument("--workers", type=int, help="concurrent batches (default: the backend's)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Runs (or resumes) the demo study, re-evaluates its runs in EvoGym and writes the report.

    Returns:
        0, or 1 where a run failed or none finished.
    """
    import time
    from dataclasses import replace

    from morphcomp.dataset.rows import study_frame
    from morphcomp.fileio import atomic_write_text
    from morphcomp.report.inputs import ReportInputs, default_out_dir
    from morphcomp.report.writer import write_report
    from morphcomp.studies.driver import run_study
    from morphcomp.studies.spec import StudySpec

    if args.workers is not None and args.workers <= 0:
        raise MorphcompError(f"--workers must be a positive integer, got {args.workers}")
    if args.spec is not None and args.backend is not None:
        raise MorphcompError("give --spec or --backend, not both: a spec names its own backend")
    started = time.monotonic()
    spec_path = args.spec or bundled_demo(args.backend)
    out = args.out or Path("out") / spec_path.stem
    spec = StudySpec.load(spec_path)
    executor = replace(spec.executor, workers=args.workers) if args.workers else spec.executor
    budget = f"{spec.timesteps:,} steps per run" if spec.timesteps else "the preset's budget"
    print(f"demo: running {spec_path} ({spec.backend} backend, {budget}) into {out}")
    counts = run_study(spec, spec_path.read_text(), out, executor=executor)
    print(
        f"demo: {counts['done']} runs done, {counts['failed']} failed in {time.monotonic() - started:.0f} s"
    )
    frame = study_frame(out)
    if frame.empty:
        print("demo: no run finished; see `morphcomp study status` for the reasons")
        return 1
    reevaluate = spec.backend != EVOGYM
    for line in add_evogym_fitness(frame, fast=reevaluate):
        print(f"demo: {line}")
    columns = {"runs": ("fitness", "size"), "fitness": ("fitness", "mean")}
    if reevaluate:
        columns["evogym_fitness"] = ("evogym_fitness", "mean")
    columns |= {"best_in_evogym": ("evogym_fitness", "max"), "log2_flops": ("log2_flops", "mean")}
    summary = frame.groupby(["task", "controller"]).agg(**columns)
    if reevaluate:
        table = frame[["run_key", "task", "controller", "seed", "body", "fitness", "evogym_fitness"]]
        atomic_write_text(out / EVOGYM_FITNESS_CSV, table.to_csv(index=False))
    print(summary.to_string(float_format=lambda v: f"{v:.3f}"))
    for line in best_run_lines(frame, fast=reevaluate):
        print(f"demo: {line}")
    files = write_report(ReportInputs.from_study(out), default_out_dir(out))
    for note in files.notes:
        print(f"note: {note}")
    print(f"demo: finished in {time.monotonic() - started:.0f} s; the report is {files.html.resolve()}")
    return 0 if not counts["failed"] else 1


def add_evogym_fitness(frame: pd.DataFrame, *, fast: bool) -> list[str]:
    """Gives ``frame`` (a study's dataset) its ``evogym_fitness`` column; returns what to report.

    A run trained on EvoGym has its fitness there already. A fast run's is the outcome stage's
    ``transfer`` group (NaN where that failed, with its reason, or where the spec has no
    ``[outcomes] transfer = true``).

    Args:
        frame: the dataset, changed in place.
        fast: the runs were trained in the fast simulator.

    Returns:
        One line per run without an EvoGym fitness, or one line for a spec without the group.
    """
    import math

    if not fast:
        frame["evogym_fitness"] = frame["fitness"]
        return []
    if "evogym_fitness" not in frame:
        frame["evogym_fitness"] = math.nan
        return ["no run was re-evaluated in EvoGym: the spec has no [outcomes] transfer = true"]
    missing = frame[frame["evogym_fitness"].isna()]
    return [
        f"{key}: no EvoGym fitness ({error or 'its transfer outcome is not computed'})"
        for key, error in zip(missing["run_key"], missing["transfer_error"].fillna(""), strict=True)
    ]


def best_run_lines(frame: pd.DataFrame, *, fast: bool) -> list[str]:
    """One line per task on its best run by EvoGym fitness (``frame`` has ``evogym_fitness``).

    Args:
        frame: the study's dataset with an ``evogym_fitness`` column.
        fast: the runs were trained in the fast simulator, whose fitness ``fitness`` is.
    """
    lines = []
    for task, rows in frame.groupby("task"):
        if rows["evogym_fitness"].isna().all():
            lines.append(f"{task}: no run has an EvoGym fitness")
            continue
        best = rows.loc[rows["evogym_fitness"].idxmax()]
        where = f" (fast simulator {best['fitness']:.3f})" if fast else ""
        lines.append(
            f"{task}: best run in real EvoGym {best['evogym_fitness']:.3f}{where}: body {best['body']}, "
            f"{best['controller']}, seed {best['seed']}"
        )
    return lines
