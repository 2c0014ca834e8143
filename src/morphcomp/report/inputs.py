"""What a report is made from (:class:`ReportInputs`: the dataset, the spec, the learning curves,
the replicates, the study folder) and what it writes (:class:`ReportFiles`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from morphcomp.dataset import rows as study_rows
from morphcomp.dataset.validated import Dataset, load_dataset, load_study_dataset
from morphcomp.errors import MorphcompError

MARKER = ".morphcomp-report"


VERSION_PACKAGES = (
    "numpy",
    "pandas",
    "statsmodels",
    "scipy",
    "matplotlib",
    "torch",
    "stable-baselines3",
    "gymnasium",
    "evogym",
    "ribs",
    "ray",
)


CURVE_COLUMNS = ("run_key", "task", "controller", "timestep", "mean_return")


@dataclass(frozen=True, kw_only=True)
class ReportInputs:
    """What a report is made from.

    Attributes:
        dataset: the runs.
        title: the report's title.
        spec_text: the study spec (TOML), if known.
        curves: learning curves (``run_key``, ``task``, ``controller``, ``timestep``,
            ``mean_return``), if known.
        study_dir: the study directory, for its ``bodies/`` figures and ``runs/`` (GIFs).
        replicates: runs repeated over seeds (another study's, such as
            ``studies/reproduction-seeds.toml``), for the seed-noise ceiling, if given.
    """

    dataset: Dataset
    title: str
    spec_text: str | None = None
    curves: pd.DataFrame | None = None
    study_dir: Path | None = None
    replicates: Dataset | None = None

    @classmethod
    def from_study(cls, study_dir: Path) -> ReportInputs:
        """Everything from a study directory (through ``morphcomp.studies.store``)."""
        study_dir = Path(study_dir)
        return cls(
            dataset=load_study_dataset(study_dir),
            title=study_dir.resolve().name,
            spec_text=study_rows.load_spec_text(study_dir),
            curves=study_rows.load_eval_curves(study_dir),
            study_dir=study_dir,
        )

    @classmethod
    def from_csv(cls, path: Path, *, curves_csv: Path | None = None) -> ReportInputs:
        """A dataset file (CSV, or Parquet by its suffix), optionally with a learning-curves CSV."""
        curves = None
        if curves_csv is not None:
            try:
                curves = pd.read_csv(curves_csv)
            except FileNotFoundError:
                raise MorphcompError(f"no such learning-curves file: {curves_csv}") from None
            except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
                raise MorphcompError(f"{curves_csv}: not a readable CSV ({err})") from None
            missing = [c for c in CURVE_COLUMNS if c not in curves]
            if missing:
                raise MorphcompError(
                    f"{curves_csv}: missing column(s) {', '.join(missing)}; learning curves need "
                    f"{', '.join(CURVE_COLUMNS)}"
                )
        return cls(dataset=load_dataset(path), title=Path(path).stem, curves=curves)


@dataclass(frozen=True)
class ReportFiles:
    """What :func:`write_report` wrote.

    Attributes:
        directory: the report folder.
        html: the self-contained HTML page.
        markdown: the Markdown page (its images are files in ``figures/`` and ``best/``).
        figures: every figure file written.
        notes: what the report could not include, and why.
    """

    directory: Path
    html: Path
    markdown: Path
    figures: tuple[Path, ...]
    notes: tuple[str, ...] = field(default_factory=tuple)


def default_out_dir(path: Path) -> Path:
    """``STUDY_DIR/report`` for a study, ``DATA-report`` beside a CSV."""
    path = Path(path)
    return path / "report" if path.is_dir() else path.with_name(f"{path.stem}-report")
