"""The best run's GIF, rendered by EvoGym in a child process (:func:`render_gif`): a renderer that
crashes or hangs costs the GIF, never the report."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from morphcomp.children import python_command
from morphcomp.errors import describe_exit
from morphcomp.fileio import (
    LinkRefused,
    refuse_links,
)
from morphcomp.studies.schema import is_run_key

# Run by the report in a child process: renders one run's GIF and prints its episode return as JSON
# (exactly, as JSON keeps a float's digits); a Python error is one line on stderr and exit status 1.
_GIF_CHILD = """
import json, sys
from pathlib import Path
try:
    from morphcomp.evaluation.render import render_gif
    rendered = render_gif(Path(sys.argv[1]), Path(sys.argv[2]))
except Exception as err:
    print(f"{type(err).__name__}: {err}".splitlines()[0], file=sys.stderr)
    sys.exit(1)
print(json.dumps({"total_return": rendered.total_return}))
"""


_GIF_TIMEOUT_S = 900


def render_gif(study_dir: Path | None, run_key: str | None, out_path: Path) -> tuple[str | None, str]:
    """Renders the run's GIF. Returns (why there is none, or None; a caption)."""
    if study_dir is None:
        return "no GIF: the report was made from a CSV dataset, without the study's runs", ""
    if run_key is None:
        return "no GIF: the dataset has no run_key column", ""
    if not is_run_key(run_key):
        return f"no GIF: the run key {run_key[:80]!r} is not a run key", ""
    run_dir = study_dir / "runs" / run_key
    if not run_dir.is_dir():
        return f"no GIF: the run folder {run_dir} is missing", ""
    try:
        if run_dir.parent.is_symlink():
            raise LinkRefused(run_dir.parent)
        refuse_links(run_dir)
    except LinkRefused as err:
        return f"no GIF: {err}", ""
    # The renderer runs in its own process: a crash in native code (OpenGL, X) then costs one GIF,
    # not the whole report.
    try:
        child = subprocess.run(
            python_command("-c", _GIF_CHILD, str(run_dir), str(out_path)),
            capture_output=True,
            text=True,
            timeout=_GIF_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return f"no GIF: the renderer took over {_GIF_TIMEOUT_S} s and was stopped", ""
    if child.returncode < 0:
        return f"no GIF: rendering failed ({describe_exit(child.returncode)})", ""
    if child.returncode != 0:
        lines = child.stderr.strip().splitlines()
        return f"no GIF: rendering failed ({lines[-1] if lines else f'exit status {child.returncode}'})", ""
    if not out_path.is_file() or out_path.stat().st_size == 0:
        return "no GIF: the renderer wrote no file", ""
    try:
        total = json.loads(child.stdout.strip().splitlines()[-1])["total_return"]
    except (IndexError, ValueError, KeyError, TypeError):
        total = None
    episode = f" (return {total:.4g})" if isinstance(total, float) else ""
    return None, f"one deterministic episode of the best policy{episode}"
