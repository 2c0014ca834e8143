"""Studies end to end on real EvoGym: resume after SIGKILL, worker crashes, the Ray executor, export."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from morphcomp.bodies.body import Body
from morphcomp.dataset.rows import dataset_columns
from morphcomp.studies.driver import run_study
from morphcomp.studies.spec import ExecutorSpec, StudySpec
from tests.cli_helpers import MORPHCOMP, morphcomp
from tests.conftest import tiny_spec
from tests.run_folders import study_fingerprints
from tests.study_workers import crash_for_width_8
from tests.test_fast_training import FAST_SPEC

ROOT = Path(__file__).resolve().parents[1]

SPEC = tiny_spec(controllers="[[8], [16]]", workers=2, extra="max_attempts = {max_attempts}\n")

pytestmark = pytest.mark.slow


def _make_spec(root: Path, max_attempts: int = 3) -> Path:
    (root / "bodies").mkdir(parents=True, exist_ok=True)
    Body.from_text("333/303").save(root / "bodies" / "a.json")
    Body.from_text("34").save(root / "bodies" / "b.json")
    path = root / "spec.toml"
    path.write_text(SPEC.format(max_attempts=max_attempts))
    return path


def _status_counts(db: Path) -> dict[str, int]:
    if not db.exists():
        return {}
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as conn:
        try:
            rows = conn.execute("SELECT status, COUNT(*) FROM runs GROUP BY status").fetchall()
        except sqlite3.OperationalError:  # the driver is still creating the schema
            return {}
    return dict(rows)


def _results(study: Path) -> dict[str, float]:
    with sqlite3.connect(study / "study.sqlite") as conn:
        rows = conn.execute("SELECT run_key, fitness FROM results").fetchall()
    return dict(rows)


def _done_runs(study: Path) -> dict[str, tuple[int, float]]:
    """(attempts, finished_at) of each done run: they change if a done run is ever run again."""
    with sqlite3.connect(study / "study.sqlite") as conn:
        rows = conn.execute(
            "SELECT run_key, attempts, finished_at FROM runs WHERE status = 'done'"
        ).fetchall()
    return {key: (attempts, finished) for key, attempts, finished in rows}


def _kill_when(spec: Path, study: Path, condition, timeout: float = 240) -> dict[str, tuple[int, float]]:
    """Starts the study, SIGKILLs the driver once ``condition(counts)`` holds; returns the done runs then."""
    process = subprocess.Popen([MORPHCOMP, "study", "run", str(spec), "--out", str(study), "--no-progress"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + timeout
    try:
        while not condition(_status_counts(study / "study.sqlite")):
            assert process.poll() is None, "the study ended before the kill point"
            assert time.monotonic() < deadline, "the kill point never came"
            time.sleep(0.1)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait()
    return _done_runs(study)


def test_a_study_killed_twice_resumes_to_the_uninterrupted_result(tmp_path) -> None:
    spec = _make_spec(tmp_path)
    reference = tmp_path / "uninterrupted"
    assert morphcomp("study", "run", str(spec), "--out", str(reference), "--no-progress").returncode == 0
    expected = _results(reference)
    assert len(expected) == 4

    study = tmp_path / "killed"
    # Kill once while the first runs are in flight, and once with a run done and another running.
    assert _kill_when(spec, study, lambda c: c.get("running", 0) >= 1 and not c.get("done")) == {}
    done_before = _kill_when(spec, study, lambda c: c.get("done", 0) >= 1 and c.get("running", 0) >= 1)
    assert done_before
    with sqlite3.connect(study / "study.sqlite") as conn:
        interrupted = conn.execute("SELECT COUNT(*) FROM runs WHERE status = 'running'").fetchone()[0]
    assert interrupted >= 1  # the kill left runs in flight

    result = morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert "4 done, 0 failed" in result.stdout
    _assert_resumed_to(study, reference)
    done_after = _done_runs(study)
    assert {key: done_after[key] for key in done_before} == done_before  # nothing done was run again
    # The runs cut short by the kills were charged interruptions, not attempts.
    assert all(attempts == 1 for attempts, _ in done_after.values())


def _assert_resumed_to(study: Path, reference: Path) -> None:
    """The resumed study holds what the uninterrupted one does, bit for bit: the store's results and
    curves, and in every run folder the weights, evaluations, final return and fitness."""
    assert _results(study) == _results(reference)  # same runs, bit-identical fitness: seeded, one thread
    assert _curves(study) == _curves(reference)
    resumed, uninterrupted = study_fingerprints(study), study_fingerprints(reference)
    assert sorted(resumed) == sorted(uninterrupted)  # no partial or extra folders
    for key, fingerprint in uninterrupted.items():
        assert resumed[key] == fingerprint, key
        assert fingerprint["run.json"]["fitness"] == _results(study)[key]


def _curves(study: Path) -> list[tuple]:
    with sqlite3.connect(study / "study.sqlite") as conn:
        return conn.execute(
            "SELECT run_key, timestep, mean_return FROM evals ORDER BY run_key, timestep"
        ).fetchall()


def test_a_kill_between_the_run_folders_rename_and_the_commit_reruns_that_run(tmp_path) -> None:
    spec = _make_spec(tmp_path)
    reference = tmp_path / "uninterrupted"
    assert morphcomp("study", "run", str(spec), "--out", str(reference), "--no-progress").returncode == 0
    study = tmp_path / "killed"
    killed = subprocess.run(
        [sys.executable, "-c", "import sys; from tests.study_workers import study_run_dying_after_the_first_run_folder as "
         "run; run(sys.argv[1:])", str(spec), "--out", str(study), "--no-progress"],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    # The folder is in place, but the store never recorded the run as done.
    (folder,) = (study / "runs").iterdir()
    assert _status_counts(study / "study.sqlite").get("done", 0) == 0
    assert folder.name in {key for key, (attempts, _) in _running_runs(study).items() if attempts == 1}
    result = morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress")
    assert result.returncode == 0, result.stderr
    _assert_resumed_to(study, reference)


def _running_runs(study: Path) -> dict[str, tuple[int, float]]:
    with sqlite3.connect(study / "study.sqlite") as conn:
        rows = conn.execute(
            "SELECT run_key, attempts, started_at FROM runs WHERE status = 'running'"
        ).fetchall()
    return {key: (attempts, started) for key, attempts, started in rows}


def test_a_fast_study_killed_between_its_batches_resumes_to_the_uninterrupted_result(tmp_path) -> None:
    _make_spec(tmp_path)  # the bodies
    spec = tmp_path / "fast.toml"
    spec.write_text(FAST_SPEC.format(max_attempts=2, algo="ppo"))
    reference = tmp_path / "uninterrupted"
    assert morphcomp("study", "run", str(spec), "--out", str(reference), "--no-progress").returncode == 0
    study = tmp_path / "killed"
    # One batch (a task and an architecture: 2 bodies x 2 seeds) done, the other in flight.
    done_before = _kill_when(spec, study, lambda c: c.get("done", 0) >= 4 and c.get("running", 0) >= 1)
    assert len(done_before) == 4
    result = morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress")
    assert result.returncode == 0, result.stderr
    _assert_resumed_to(study, reference)
    done_after = _done_runs(study)
    assert {key: done_after[key] for key in done_before} == done_before


def test_a_different_spec_on_an_existing_study_is_refused(tmp_path) -> None:
    spec = _make_spec(tmp_path)
    study = tmp_path / "study"
    assert morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress").returncode == 0
    spec.write_text(spec.read_text().replace("timesteps = 256", "timesteps = 512"))
    result = morphcomp("study", "run", str(spec), "--out", str(study))
    assert result.returncode == 2
    assert "different spec" in result.stderr and "Traceback" not in result.stderr
    status = morphcomp("study", "status", str(study))
    assert "done          4" in status.stdout


def test_a_worker_that_dies_fails_only_its_run(tmp_path) -> None:
    spec = StudySpec.load(_make_spec(tmp_path, max_attempts=2))
    study = tmp_path / "study"
    counts = run_study(spec, "", study, progress=False, worker=crash_for_width_8)
    assert counts == {"pending": 0, "running": 0, "done": 2, "failed": 2}
    with sqlite3.connect(study / "study.sqlite") as conn:
        failed = conn.execute(
            "SELECT controller, attempts, error FROM runs WHERE status = 'failed'"
        ).fetchall()
    assert failed == [("8", 2, "worker died from signal SIGKILL")] * 2
    frame = pd.read_csv(_export(study, tmp_path / "data.csv"))
    assert list(frame.columns) == dataset_columns()
    assert sorted(frame["controller"].astype(str)) == ["16", "16"]


def _export(study: Path, out: Path) -> Path:
    """``study export --out --curves``, checked: one row per done run, and every done run's evaluations."""
    curves = out.with_name("curves.csv")
    result = morphcomp("study", "export", str(study), "--out", str(out), "--curves", str(curves))
    assert result.returncode == 0, result.stderr
    with sqlite3.connect(study / "study.sqlite") as conn:
        evals = conn.execute(
            "SELECT e.run_key, e.timestep, e.mean_return FROM evals e JOIN runs r USING (run_key) "
            "WHERE r.status = 'done' ORDER BY e.run_key, e.timestep"
        ).fetchall()
    assert result.stdout.splitlines() == [
        f"wrote {len(_results(study))} rows to {out}",
        f"wrote {len(evals)} learning-curve points to {curves}",
    ]
    exported = pd.read_csv(curves).sort_values(["run_key", "timestep"])
    assert list(exported[["run_key", "timestep", "mean_return"]].itertuples(index=False, name=None)) == evals
    return out


def test_the_study_completes_on_ray_and_a_dying_worker_fails_only_its_run(tmp_path, monkeypatch) -> None:
    import ray

    # The executor starts (and stops) its own local Ray; its workers import tests.study_workers.
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    spec = StudySpec.load(_make_spec(tmp_path, max_attempts=1))
    ray_executor = ExecutorSpec(kind="ray", workers=2, max_attempts=1)
    counts = run_study(spec, "", tmp_path / "ray", executor=ray_executor, progress=False)
    assert counts["done"] == 4
    assert not ray.is_initialized()  # it stopped the instance it started
    local = run_study(spec, "", tmp_path / "local", progress=False)
    assert local["done"] == 4
    assert _results(tmp_path / "ray") == _results(tmp_path / "local")

    crashed = run_study(spec, "", tmp_path / "ray-crash", executor=ray_executor, progress=False,
                        worker=crash_for_width_8)  # fmt: skip
    assert crashed["done"] == 2 and crashed["failed"] == 2
    with sqlite3.connect(tmp_path / "ray-crash" / "study.sqlite") as conn:
        errors = [e for (e,) in conn.execute("SELECT error FROM runs WHERE status = 'failed'")]
    assert all(e.startswith(("WorkerCrashedError", "ActorDiedError", "RayTaskError")) for e in errors), errors


LOCAL_DRIVER = """
from morphcomp.studies.executors import LocalExecutor
from morphcomp.studies.workers import BatchJob
from tests.study_workers import record_pids_then_sleep

LocalExecutor(workers=1, worker=record_pids_then_sleep).run(
    [BatchJob(run_key="batch", backend="fast", runs=())], on_start=print, on_outcome=print
)
"""


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie, dead but not yet reaped, is not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_driver_leaves_no_batch_worker_behind(tmp_path) -> None:
    # A worker's parent is the forkserver, not the driver. An orphaned batch would go on writing the
    # checkpoint folder that the restarted study's retry of it resumes from.
    pids = tmp_path / "worker.pids"
    driver = subprocess.Popen([sys.executable, "-c", LOCAL_DRIVER], cwd=ROOT, stdout=subprocess.DEVNULL,
                              env={**os.environ, "MORPHCOMP_TEST_PID_FILE": str(pids)})  # fmt: skip
    deadline = time.monotonic() + 120
    try:
        while not pids.exists():
            assert driver.poll() is None, "the driver ended before its worker started"
            assert time.monotonic() < deadline, "the worker never started"
            time.sleep(0.1)
        worker, forkserver = map(int, pids.read_text().split())
        assert forkserver != driver.pid and _running(worker) and _running(forkserver)
    finally:
        driver.kill()
        driver.wait()
    deadline = time.monotonic() + 30
    while (_running(worker) or _running(forkserver)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running(worker), "the batch worker outlived its killed driver"
    assert not _running(forkserver), "the forkserver outlived its killed driver"
