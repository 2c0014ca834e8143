"""A command killed mid-write leaves its staging folder; the next run of the command removes it, and
never the staging folder of a process still running."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from morphcomp.fileio import make_staging_dir
from tests.analysis_helpers import synthetic_study
from tests.cli_helpers import MORPHCOMP, morphcomp


def _dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_only_the_staging_folders_of_dead_processes_are_removed(tmp_path) -> None:
    target = tmp_path / "out"
    dead = tmp_path / f".out.report-{_dead_pid()}-abc"
    alive = tmp_path / f".out.report-{os.getppid()}-def"
    other_tag = tmp_path / f".out.bodies-{_dead_pid()}-ghi"
    for folder in (dead, alive, other_tag):
        folder.mkdir()
    staging = make_staging_dir(target, "report")
    assert staging.name.startswith(f".out.report-{os.getpid()}-") and staging.is_dir()
    assert not dead.exists() and alive.exists() and other_tag.exists()


def _kill_once_staging_appears(args: list[str], parent: Path, pattern: str) -> Path:
    process = subprocess.Popen([MORPHCOMP, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    try:
        while not list(parent.glob(pattern)):
            assert process.poll() is None, "the command ended before it staged anything"
            assert time.monotonic() < deadline
            time.sleep(0.02)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait()
    (stale,) = parent.glob(pattern)
    return stale


@pytest.mark.parametrize("command", ["report", "bodies"])
def test_a_killed_command_leaves_a_staging_folder_that_its_next_run_removes(tmp_path, command) -> None:
    out = tmp_path / "out"
    if command == "report":
        runs, _ = synthetic_study(n_bodies=20, tasks=("Walker-v0",))
        runs.to_csv(tmp_path / "study.csv", index=False)
        args = ["report", str(tmp_path / "study.csv"), "--out", str(out), "--no-gif"]
    else:
        args = ["bodies", "--out", str(out), "--generations", "3", "--population", "20", "--reference", "100",
                "--no-progress"]  # fmt: skip
    stale = _kill_once_staging_appears(args, tmp_path, f".out.{command}-*")
    assert morphcomp(*args).returncode == 0
    assert not stale.exists()
    assert [p.name for p in tmp_path.glob(".out.*")] == []
