"""A study store that is not a study is refused in one line and never silently re-created; a full
disk is one line too, rolled back so that the study resumes once there is space.

The disk-full tests mount a real 2 MB tmpfs (they need root, as CI and the set-up script have).
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import compute_metrics
from morphcomp.errors import MorphcompError
from morphcomp.studies.store import DB_NAME, StudyStore
from tests.analysis_helpers import synthetic_study
from tests.cli_helpers import assert_one_line_error, morphcomp

SPEC = """
name = "tiny"
tasks = ["Walker-v0"]
controllers = [[8]]
preset = "sane"
timesteps = 128
seeds = [0]

[bodies]
source = "folder"
path = "bodies"
"""


def _spec(root: Path) -> Path:
    (root / "bodies").mkdir(parents=True, exist_ok=True)
    Body.from_text("333/303").save(root / "bodies" / "a.json")
    path = root / "spec.toml"
    path.write_text(SPEC)
    return path


def _real_store(study: Path, runs: int = 200) -> None:
    """A store with enough rows to span several pages, so damage lands inside its tables."""
    with StudyStore(study, create=True) as store:
        store.init_spec(
            spec_hash="h", spec_text="name = 'x'", spec_json="{}", version="0", fitness_protocol="held-out"
        )
        body = Body.from_text("33/34")
        store.add_bodies([(body.key, body.text, body.grid.tolist(), None, compute_metrics(body).to_json())])
        store.add_runs(
            [(f"run-{i:04d}-{'x' * 40}", body.key, "Walker-v0", "ppo", "8", i) for i in range(runs)]
        )


def _empty(db: Path) -> None:
    db.write_bytes(b"")


def _truncated(db: Path) -> None:
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 2])


def _garbage(db: Path) -> None:
    db.write_bytes(np.random.default_rng(0).bytes(db.stat().st_size))


def _garbage_inside(db: Path) -> None:
    # The case: 2 KB of garbage at offset 4096 let export and analyze read a damaged table.
    data = bytearray(db.read_bytes())
    data[4096 : 4096 + 2048] = np.random.default_rng(1).bytes(2048)
    db.write_bytes(bytes(data))


def _other_version(db: Path) -> None:
    with sqlite3.connect(db) as conn:
        conn.execute("PRAGMA user_version = 99")


def _not_a_study(db: Path) -> None:
    db.unlink()
    with sqlite3.connect(db) as conn:
        conn.execute("CREATE TABLE notes (text TEXT)")


DAMAGE = {
    "empty": (_empty, "is empty (0 bytes), not a study"),
    "truncated": (_truncated, "is corrupt or not a database"),
    "garbage": (_garbage, "is corrupt or not a database"),
    "garbage inside": (_garbage_inside, "is corrupt"),
    "other version": (_other_version, "has store schema version 99"),
    "not a study": (_not_a_study, "not a morphcomp study (no table bodies"),
}


def _damaged(tmp_path: Path, damage: str) -> Path:
    study = tmp_path / "study"
    _real_store(study)
    for suffix in ("-wal", "-shm"):
        assert not (study / (DB_NAME + suffix)).exists()  # closed cleanly: all data is in the file
    DAMAGE[damage][0](study / DB_NAME)
    return study


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_store_is_refused_by_every_command_that_reads_it(tmp_path, damage) -> None:
    study = _damaged(tmp_path, damage)
    needle = DAMAGE[damage][1]
    for command in (
        ("study", "status", str(study)),
        ("study", "export", str(study), "--out", str(tmp_path / "data.csv")),
        ("analyze", str(study)),
        ("report", str(study), "--no-gif"),
    ):
        result = morphcomp(*command)
        assert result.returncode == 2, (command, result.stderr)
        assert_one_line_error(result, needle)
    assert not (tmp_path / "data.csv").exists()


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "garbage inside", "other version"])
def test_study_run_refuses_a_damaged_store_and_retrains_nothing(tmp_path, damage) -> None:
    study = _damaged(tmp_path, damage)
    kept = study / "runs" / "an-earlier-run"
    kept.mkdir()
    (kept / "run.json").write_text("{}")
    before = (study / DB_NAME).read_bytes()
    result = morphcomp("study", "run", str(_spec(tmp_path)), "--out", str(study), "--no-progress")
    assert_one_line_error(result, DAMAGE[damage][1])
    assert (study / DB_NAME).read_bytes() == before
    assert sorted(p.name for p in (study / "runs").iterdir()) == ["an-earlier-run"]


def test_a_new_study_refuses_a_folder_that_holds_other_files(tmp_path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("\\begin{document}")
    result = morphcomp("study", "run", str(_spec(tmp_path)), "--out", str(out), "--no-progress")
    assert_one_line_error(result, "is not empty and holds no study (thesis.tex)")
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_a_new_store_appears_whole_and_a_killed_creation_leaves_no_study(tmp_path) -> None:
    study = tmp_path / "study"
    study.mkdir()
    # What a driver killed while building the database leaves behind: the next driver starts over.
    (study / ".study.sqlite.new").write_bytes(b"half")
    (study / ".study.sqlite.new-wal").write_bytes(b"half")
    (study / "runs").mkdir()
    with StudyStore(study, create=True) as store:
        assert store.counts() == {"pending": 0, "running": 0, "done": 0, "failed": 0}
    assert sorted(p.name for p in study.iterdir()) == [".lock", "runs", DB_NAME]
    with sqlite3.connect(study / DB_NAME) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_the_driver_removes_staging_folders_a_killed_driver_left(tmp_path) -> None:
    study = tmp_path / "study"
    _real_store(study, runs=1)
    stale = study / "runs" / ".run-0000.incoming-4194304-x"
    stale.mkdir()
    (stale / "policy_best.zip").write_bytes(b"half")
    with StudyStore(study):  # a reader never cleans: it must not write
        assert stale.exists()
    with StudyStore(study, create=True):
        assert not stale.exists()


@pytest.fixture()
def small_disk(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], check=True)
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


def _fill(disk: Path, leave: int) -> Path:
    """Fills ``disk`` up to ``leave`` free bytes; returns the filler file."""
    filler = disk / "filler"
    stats = os.statvfs(disk)
    filler.write_bytes(b"\0" * max(0, stats.f_bavail * stats.f_frsize - leave))
    return filler


def test_a_full_disk_while_storing_a_run_rolls_back_and_the_study_resumes(small_disk) -> None:
    import io
    import tarfile

    study = small_disk / "study"
    _real_store(study, runs=1)
    store = StudyStore(study, create=True)
    run_key = store.runs()[0].run_key
    store.mark_running(run_key)
    filler = _fill(small_disk, leave=64 << 10)
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:") as tar:
        info = tarfile.TarInfo("policy_best.zip")
        info.size = 512 << 10
        tar.addfile(info, io.BytesIO(b"\1" * info.size))
    result = {"status": "done", "fitness": 1.0, "final_return": 1.0, "obs_dim": 2, "act_dim": 1, "flops": 4,
              "log2_flops": 2.0, "timesteps": 1, "wall_time_s": 1.0, "env_steps_per_s": 1.0,
              "unstable_count": 0, "evals": [[1, 1.0]]}  # fmt: skip
    with pytest.raises(MorphcompError, match=r"No space left on device.*it resumes with this run") as caught:
        store.complete_run(run_key, result, buffer.getvalue())
    assert "\n" not in str(caught.value)
    assert [p.name for p in (study / "runs").iterdir()] == []  # no half-written folder
    assert store.runs()[0].status == "running"
    store.close()
    filler.unlink()
    with StudyStore(study, create=True) as resumed:
        assert resumed.recover_interrupted() == 1
        resumed.mark_running(run_key)
        resumed.complete_run(run_key, result, buffer.getvalue())
        assert resumed.counts()["done"] == 1


@pytest.mark.parametrize("command", ["bodies", "report"])
def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(small_disk, tmp_path, command) -> None:
    if command == "bodies":
        args = ("bodies", "--out", str(small_disk / "out"), "--generations", "2", "--population", "20",
                "--reference", "100", "--no-progress")  # fmt: skip
    else:
        runs, _ = synthetic_study(n_bodies=20, tasks=("Walker-v0",))
        runs.to_csv(tmp_path / "study.csv", index=False)
        args = ("report", str(tmp_path / "study.csv"), "--out", str(small_disk / "out"), "--no-gif")
    _fill(small_disk, leave=16 << 10)
    result = morphcomp(*args)
    assert result.returncode == 2, result.stderr
    assert_one_line_error(result, "No space left on device")
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
