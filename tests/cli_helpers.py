"""Run the installed ``morphcomp`` console script as a user would."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

MORPHCOMP = str(Path(sys.executable).with_name("morphcomp"))


def morphcomp(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [MORPHCOMP, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout, check=False
    )


def assert_one_line_error(result: subprocess.CompletedProcess[str], *needles: str) -> None:
    """Non-zero exit, exactly one line on stderr, no traceback, and the line names the problem."""
    assert result.returncode != 0, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
