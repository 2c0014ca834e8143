"""The study report: one self-contained ``report.html`` (figures embedded) and ``report.md``.

The report holds the study spec, the software versions, the regression table beside the paper's
with the full statistics, the trade-off and sensitivity figures, learning curves, the MAP-Elites
archive figures, the fitness-cost Pareto fronts and robustness against complexity (where the study
computed outcomes), budget sensitivity, the seed-noise ceiling and transfer to EvoGym (where their
inputs exist), the best robot of each task (with a GIF where the controller renderer works), and
the caveats a reader needs to weigh the numbers: N, R², seeds, confounding.

The report folder is built in a temporary folder beside its destination and exchanged with it in one
step, so an interrupted run leaves the previous report intact (see :func:`_recover_stranded` for the
two-rename fallback).
"""

from __future__ import annotations

import glob
import html
import os
import shutil
from pathlib import Path

from morphcomp.analysis.regression import (
    analyze,
)
from morphcomp.dataset.validated import X2Column
from morphcomp.errors import MorphcompError
from morphcomp.fileio import (
    LinkRefused,
    atomic_write_text,
    staged_folder,
)
from morphcomp.report.inputs import MARKER, ReportFiles, ReportInputs
from morphcomp.report.page import CSS, Page
from morphcomp.report.sections import (
    Outputs,
    archive_section,
    best_section,
    beyond_section,
    caveats_section,
    learning_curves_section,
    outcomes_section,
    regression_section,
    sensitivity_section,
    spec_section,
    title_section,
    tradeoff_section,
    versions_section,
)

# --------------------------------------------------------------------------------------------------
# A page written as Markdown and HTML at once


# --------------------------------------------------------------------------------------------------
# Sections, in the order of the report


# --------------------------------------------------------------------------------------------------
# The report


def _recover_stranded(out_dir: Path) -> list[str]:
    """Puts back a previous report that an interrupted swap (:func:`morphcomp.fileio.replace_folder`) left aside.

    Where the exchange rename is unavailable the swap takes two renames; a run killed between them
    leaves ``out_dir`` missing and the old report in ``.NAME.old-*/NAME``. That report is moved
    back, and emptied ``.NAME.old-*`` folders are removed. Returns what was done, for the notes.
    """
    notes = []
    stranded = sorted(
        (
            p
            for p in out_dir.parent.glob(
                f"{glob.escape('.' + out_dir.name)}.old-*/{glob.escape(out_dir.name)}"
            )
            if (p / MARKER).is_file()
        ),
        key=lambda p: p.stat().st_mtime,
    )
    if stranded and not out_dir.exists():
        os.replace(stranded[-1], out_dir)
        notes.append(f"restored the previous report from {stranded[-1]}, left there by an interrupted report")
    for old in out_dir.parent.glob(f"{glob.escape('.' + out_dir.name)}.old-*"):
        if old.is_dir() and all((p / MARKER).is_file() for p in old.iterdir()):
            shutil.rmtree(old)
    return notes


def prepare_out_dir(out_dir: Path) -> list[str]:
    if out_dir.is_symlink():
        raise LinkRefused(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    notes = _recover_stranded(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise MorphcompError(f"{out_dir} exists and is not a folder; choose another --out")
        if any(out_dir.iterdir()) and not (out_dir / MARKER).is_file():
            raise MorphcompError(
                f"{out_dir} exists and is not a morphcomp report folder; choose another --out or remove it"
            )
    return notes


def write_pages(page: Page, title: str) -> None:
    """Writes ``report.md``, ``report.html`` and the marker that lets a later report replace the folder."""
    markdown = "\n".join(page.md).rstrip() + "\n"
    document = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape('morphcomp report: ' + title)}</title><style>{CSS}</style></head>"
        "<body>\n" + "\n".join(page.html) + "\n</body></html>\n"
    )
    atomic_write_text(page.out_dir / "report.md", markdown)
    atomic_write_text(page.out_dir / "report.html", document)
    atomic_write_text(
        page.out_dir / MARKER, "This folder is a morphcomp report; `morphcomp report` replaces it.\n"
    )


def write_report(
    inputs: ReportInputs,
    out_dir: Path,
    *,
    x2: X2Column = "log2_flops",
    interaction: bool = False,
    render_gifs: bool = True,
) -> ReportFiles:
    """Analyses ``inputs`` and writes ``report.html``, ``report.md`` and their figures to ``out_dir``.

    Args:
        inputs: the dataset and whatever else is known about the study.
        out_dir: the report folder; an existing one is replaced only if it is a previous report.
        x2: the control-complexity regressor.
        interaction: whether to add the composite·x2 term.
        render_gifs: whether to try to render the best robots' GIFs.

    Raises:
        MorphcompError: ``out_dir`` exists and is not a report folder.
    """
    out_dir = Path(out_dir)
    recovered = prepare_out_dir(out_dir)
    analysis = analyze(inputs.dataset, x2=x2, interaction=interaction)
    out = Outputs(notes=recovered)
    with staged_folder(out_dir, "report") as tmp:
        page = Page(tmp)
        title_section(page, inputs)
        spec_section(page, inputs.spec_text)
        regression_section(page, analysis)
        tradeoff_section(page, analysis, out)
        sensitivity_section(page, analysis, out)
        outcomes_section(page, analysis, out)
        learning_curves_section(page, inputs, out)
        beyond_section(page, inputs, analysis, out)
        archive_section(page, inputs.study_dir, out)
        best_section(page, inputs, render_gifs, out)
        caveats_section(page, analysis)
        versions_section(page)
        write_pages(page, inputs.title)
    moved = [out_dir / p.relative_to(tmp) for p in out.files]
    return ReportFiles(
        directory=out_dir,
        html=out_dir / "report.html",
        markdown=out_dir / "report.md",
        figures=tuple(moved),
        notes=tuple(out.notes),
    )
