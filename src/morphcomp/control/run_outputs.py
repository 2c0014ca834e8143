"""A run folder's shared outputs, written the same way by both training backends.

:class:`RunRecord` is what training collects (evaluations, episodes, the best result);
:func:`write_run_outputs` writes ``evals.csv``, ``train_episodes.csv``, ``learning_curve.png``,
``body.json`` and ``run.json`` into a folder that is then renamed into place.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

from morphcomp.control.evaluation import RUN_JSON
from morphcomp.errors import MorphcompError
from morphcomp.fileio import atomic_write_text

if TYPE_CHECKING:
    from morphcomp.control.training import RunResult

VERSIONED_PACKAGES = ("morphcomp", "evogym", "stable-baselines3", "torch", "gymnasium", "numpy")


def package_versions() -> dict[str, str]:
    """The versions of the packages a run depends on, and Python's."""
    versions = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def utc_now() -> str:
    """The current UTC time, ISO 8601, to the second."""
    return datetime.now(UTC).isoformat(timespec="seconds")


@dataclass
class RunRecord:
    """What training collects for a run: evaluations, episodes, the best result, instabilities."""

    evals: list[dict[str, Any]] = field(default_factory=list)
    episodes: list[tuple[int, float, int, bool]] = field(default_factory=list)
    best: float | None = None
    best_timestep: int | None = None
    eval_time_s: float = 0.0
    unstable_count: int = 0
    eval_unstable_count: int = 0


def check_out_dir(out_dir: Path) -> None:
    """Refuses a run folder that exists and is not an empty directory."""
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise MorphcompError(f"{out_dir} already exists and is not empty: remove it or choose another --out")


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_text(path, buffer.getvalue())


def _floats(values: list[float]) -> str:
    # repr keeps every digit, so a re-evaluation can be compared exactly.
    return ";".join(repr(float(value)) for value in values)


def _learning_curve(path: Path, record: RunRecord, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from morphcomp.plots import save_figure

    figure, axes = plt.subplots(figsize=(7, 4))
    if record.episodes:
        axes.plot(
            [e[0] for e in record.episodes],
            [e[1] for e in record.episodes],
            ".",
            color="0.7",
            markersize=5,
            label="training episode return",
        )
    if record.evals:
        axes.plot(
            [e["timestep"] for e in record.evals],
            [e["mean_return"] for e in record.evals],
            "o-",
            color="tab:blue",
            label="evaluation (deterministic)",
        )
        axes.plot(
            [record.best_timestep], [record.best], "*", color="tab:red", markersize=14, label="best = fitness"
        )
    axes.set_xlabel("env steps")
    axes.set_ylabel("episode return")
    axes.set_title(title, fontsize=9)
    axes.grid(alpha=0.3)
    if record.episodes or record.evals:
        axes.legend(fontsize=8)
    save_figure(figure, path, formats=("png",))
    plt.close(figure)


def write_run_outputs(work_dir: Path, result: RunResult, record: RunRecord) -> None:
    """Writes the run's tables, learning curve, body and run.json into ``work_dir``."""
    _write_csv(
        work_dir / "evals.csv",
        ["timestep", "mean_return", "returns", "lengths", "unstable_episodes"],
        [
            [
                e["timestep"],
                repr(e["mean_return"]),
                _floats(e["returns"]),
                ";".join(map(str, e["lengths"])),
                e["unstable"],
            ]
            for e in record.evals
        ],
    )
    _write_csv(
        work_dir / "train_episodes.csv",
        ["timestep", "return", "length", "unstable"],
        [[t, repr(r), n, int(u)] for t, r, n, u in record.episodes],
    )
    title = f"{result.task}  {result.algo}/{result.preset}  {result.controller}  body {result.body_text}"
    _learning_curve(work_dir / "learning_curve.png", record, title)
    atomic_write_text(work_dir / "body.json", json.dumps(result.body) + "\n")
    atomic_write_text(work_dir / RUN_JSON, json.dumps(result.to_json(), indent=2) + "\n")


def jsonable(value: Any) -> Any:
    """A hyperparameter as JSON: numbers, strings, bools and None as they are, else its text."""
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    return str(value)


def new_work_dir(out_dir: Path) -> Path:
    """An empty temporary sibling of ``out_dir`` to write a run into (same filesystem, so the
    final rename is atomic)."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))


def publish_run_folder(work_dir: Path, out_dir: Path) -> None:
    """Renames the complete ``work_dir`` to ``out_dir`` (empty or absent, as checked before)."""
    if out_dir.exists():
        out_dir.rmdir()  # rename cannot replace a directory on every OS
    os.replace(work_dir, out_dir)
