"""Figures. ``plots.archive`` draws MAP-Elites archives and bodies; ``plots.analysis`` the results.

Shared here: EvoGym's material colours, and saving a figure atomically in several formats.
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from pathlib import Path

from morphcomp.fileio import atomic_write_bytes

# EvoGym's renderer colours: empty, rigid black, soft grey, horizontal actuator orange, vertical blue.
MATERIAL_COLORS = ("#ffffff", "#262626", "#bfbfbf", "#fc8a32", "#6babdb")
MATERIAL_LABELS = ("empty", "rigid", "soft", "horizontal actuator", "vertical actuator")
_UNDATED = {"svg": {"Date": None}, "pdf": {"CreationDate": None}}
"""Metadata that would date a file: left out, so that a figure drawn again from the same data is
the same file (a republished results/ then changes only where its numbers do)."""


def save_figure(figure, path: Path, formats: Iterable[str] = ("png",), dpi: int = 150) -> list[Path]:
    """Saves ``figure`` as ``path`` with each suffix in ``formats``, atomically; returns the paths.

    Args:
        figure: a matplotlib Figure.
        path: the destination; its suffix is replaced by each format.
        formats: file formats matplotlib understands, e.g. ``("png", "svg")``.
        dpi: resolution of raster formats.
    """
    import matplotlib

    written = []
    for fmt in formats:
        buffer = io.BytesIO()
        # The salt fixes the SVG's element ids, which matplotlib otherwise draws at random.
        with matplotlib.rc_context({"svg.hashsalt": "morphcomp"}):
            figure.savefig(buffer, format=fmt, dpi=dpi, bbox_inches="tight", metadata=_UNDATED.get(fmt))
        target = Path(path).with_suffix(f".{fmt}")
        atomic_write_bytes(target, buffer.getvalue())
        written.append(target)
    return written
