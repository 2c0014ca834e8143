"""Batch checkpoints of the fast backend: a batch SIGKILLed mid-training resumes from its last
checkpoint to the bits of a batch never stopped, losing one checkpoint interval at most, in a
study too; `study status` shows where it is; a checkpoint that cannot be used is refused with one
line and the batch trains afresh."""

from __future__ import annotations

import dataclasses
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.studies.driver import CHECKPOINTS_DIR, BatchTicker, batch_runs, open_study, run_study
from morphcomp.studies.spec import StudySpec, plan_runs
from morphcomp.studies.workers import WORKER_LOG, BatchJob, execute
from morphcomp.training import fast_loop
from morphcomp.training.backends import get_backend
from morphcomp.training.batch_checkpoint import (
    CHECKPOINT_FILE,
    CheckpointError,
)
from morphcomp.training.batch_progress import read_progress, write_progress
from morphcomp.training.fast import train_fast
from morphcomp.training.run_folder import BatchRun
from tests.checkpoint_helpers import IDENTITY, UPDATES, load_synthetic, save_synthetic, synthetic_batch
from tests.cli_helpers import morphcomp
from tests.run_folders import run_folder_fingerprint

ROOT = Path(__file__).resolve().parents[1]
# Two bodies of different sizes (so one lane is padded), 5 updates of 32 steps, evaluations after
# updates 2 and 4 and at the end, a checkpoint every 2 updates. The kill comes as update 4 is being
# recorded, just before its checkpoint: the worst moment, which loses the 2 updates since update 2's.
BODIES = ("34", "33/34")
EVERY, KILL_AT = 2, 4
SPEC = f"""
name = "checkpoints"
tasks = ["Walker-v0"]
controllers = [[8]]
preset = "sane"
backend = "fast"
timesteps = {32 * UPDATES}
seeds = [0]

[bodies]
source = "folder"
path = "bodies"

[overrides]
n_steps = 32
n_epochs = 1
eval_interval = 64
"""
GARBAGE = b"PK\x03\x04 not a checkpoint"


def _spec(root: Path) -> StudySpec:
    (root / "bodies").mkdir(parents=True, exist_ok=True)
    for i, text in enumerate(BODIES):
        Body.from_text(text).save(root / "bodies" / f"{i}.json")
    (root / "spec.toml").write_text(SPEC)
    return StudySpec.load(root / "spec.toml")


def _batch(spec: StudySpec, study: Path) -> BatchJob:
    """The study's one batch (as its driver forms it), checkpointing every 2 updates."""
    opened = open_study(spec, SPEC, study, progress=False)
    opened.store.close()
    (batch,) = batch_runs(
        get_backend("fast"), opened.planned, opened.planned, checkpoints_dir=study / CHECKPOINTS_DIR
    )
    schedule = dataclasses.replace(batch.checkpoints, every_s=None, every_updates=EVERY)
    return dataclasses.replace(batch, checkpoints=schedule)


def train_then_die_mid_batch(root: str) -> None:
    """Run as a child process by the tests. Trains the batch of the study in ROOT/study without
    checkpoints into ROOT/uninterrupted, then as the study's worker does, with a garbage file where
    its checkpoint goes, and SIGKILLs its own process as update :data:`KILL_AT` is being recorded."""
    folder = Path(root)
    batch = _batch(_spec(folder), folder / "study")
    first = batch.runs[0]
    train_fast(
        runs=[BatchRun(body=Body.from_grid(t.grid), seed=t.seed, out_dir=folder / "uninterrupted" / t.run_key) for t in batch.runs],
        task=first.task, preset=first.preset, hidden=first.hidden, timesteps=first.timesteps,
        overrides=first.overrides, padding=batch.padding, progress=False,
    )  # fmt: skip
    record_update = fast_loop._record_update

    def record_or_die(*args: object, iteration: int, **kwargs: object) -> None:
        if iteration == KILL_AT:
            os.kill(os.getpid(), signal.SIGKILL)
        record_update(*args, iteration=iteration, **kwargs)

    fast_loop._record_update = record_or_die
    batch.checkpoints.folder.mkdir(parents=True)
    batch.checkpoints.path.write_bytes(GARBAGE)
    execute(batch)


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> tuple[Path, BatchJob]:
    """The folder of :func:`train_then_die_mid_batch` after its process died, and the batch."""
    root = tmp_path_factory.mktemp("batch")
    (root / "tmp").mkdir()  # the worker's temporary folder, which a SIGKILL leaves behind
    child = subprocess.run(
        [sys.executable, "-c", "import sys; from tests.test_batch_checkpoints import train_then_die_mid_batch "
         "as train; train(sys.argv[1])", str(root)],
        cwd=ROOT, capture_output=True, text=True, check=False, env={**os.environ, "TMPDIR": str(root / "tmp")},
    )  # fmt: skip
    assert child.returncode == -signal.SIGKILL, child.stderr
    return root, _batch(StudySpec.load(root / "spec.toml"), root / "study")


def test_a_garbage_checkpoint_is_refused_in_one_line_and_the_batch_trains_afresh(killed) -> None:
    root, batch = killed
    (log,) = (root / "tmp").glob(f"*/{WORKER_LOG}")
    (aside,) = batch.checkpoints.folder.glob(f"{CHECKPOINT_FILE}.damaged-*")
    assert aside.read_bytes() == GARBAGE  # kept for a look, never read again
    assert [line for line in log.read_text().splitlines() if "checkpoint" in line] == [
        f"morphcomp: ignoring {batch.checkpoints.path}: not a readable checkpoint (File is not a zip file) "
        f"(set aside as {aside.name}); training the batch from the start"
    ]
    # It trained from update 0: its checkpoint of update 2 replaced the garbage, and it said so.
    assert batch.checkpoints.path.read_bytes() != GARBAGE
    progress = read_progress(batch.checkpoints.folder)
    assert progress is not None and (progress.checkpoint_update, progress.updates) == (EVERY, UPDATES)


def test_study_status_shows_how_far_a_batch_cut_short_is(killed) -> None:
    root, batch = killed
    result = morphcomp("study", "status", str(root / "study"))
    assert result.returncode == 0, result.stderr
    # The progress file is written at each checkpoint and every few seconds: update 2 or 3 then.
    pattern = (
        rf"batch   {batch.run_key}: update ([23]) of 5 \((40|60) %\), (64|96) of 160 steps for each of 2 runs; "
        r"checkpoint at update 2; written \d+m \d\ds ago"
    )
    assert re.search(pattern, result.stdout), result.stdout


def test_the_study_bar_shows_each_training_batchs_update(tmp_path) -> None:
    from tqdm import tqdm

    folder = tmp_path / CHECKPOINTS_DIR / "batch-Walker-v0-ppo-8-4runs-0123456789ab"
    folder.mkdir(parents=True)
    write_progress(folder, update=3, updates=10, lanes=4, steps_per_update=128, checkpoint_update=None)
    bar = tqdm(total=4, file=io.StringIO())
    ticker = BatchTicker(bar, tmp_path, every_s=0.01)
    ticker.show("running=4 failed=0 pending=0")
    assert bar.postfix == "running=4 failed=0 pending=0 | Walker-v0-ppo-8-4runs: update 3/10"
    ticker.start()  # the thread rereads the progress file while the batch trains
    write_progress(folder, update=7, updates=10, lanes=4, steps_per_update=128, checkpoint_update=5)
    deadline = time.monotonic() + 10
    while bar.postfix.endswith("3/10") and time.monotonic() < deadline:
        time.sleep(0.01)
    ticker.stop()
    assert bar.postfix == "running=4 failed=0 pending=0 | Walker-v0-ppo-8-4runs: update 7/10"


def test_a_study_resumes_a_killed_batch_to_the_uninterrupted_bits_losing_one_interval_at_most(
    killed, tmp_path
) -> None:
    root, batch = killed
    study = tmp_path / "study"
    shutil.copytree(root / "study", study)
    counts = run_study(StudySpec.load(root / "spec.toml"), SPEC, study, progress=False)
    assert counts["done"] == 2
    for task in batch.runs:
        run_dir = study / "runs" / task.run_key
        # Killed during update 4 and resumed from update 2, the last checkpoint: the work lost is
        # the 2 updates since, one interval.
        log = (run_dir / WORKER_LOG).read_text()
        assert f"resuming the batch from its checkpoint at update {KILL_AT - EVERY} of {UPDATES}" in log
        # Every weight of both policies, every evaluation, the fitness, the training episodes.
        reference = root / "uninterrupted" / task.run_key
        assert run_folder_fingerprint(run_dir) == run_folder_fingerprint(reference)
        assert _log(run_dir) == _log(reference)
    assert not (study / CHECKPOINTS_DIR).exists()  # removed once the runs were committed


def test_a_batch_checkpoints_in_a_folder_of_its_own_runs(tmp_path) -> None:
    spec = _spec(tmp_path)
    planned = plan_runs(spec, [Body.from_text(text) for text in BODIES])
    folder = tmp_path / CHECKPOINTS_DIR
    (whole,) = batch_runs(
        get_backend("fast"), planned, planned, checkpoints_dir=folder, checkpoint_every_s=60
    )
    (again,) = batch_runs(
        get_backend("fast"), list(planned), planned, checkpoints_dir=folder, checkpoint_every_s=60
    )
    (part,) = batch_runs(get_backend("fast"), planned[:1], planned, checkpoints_dir=folder)
    assert whole.checkpoints == again.checkpoints
    assert (whole.checkpoints.folder, whole.checkpoints.every_s) == (folder / whole.run_key, 60)
    assert part.checkpoints.folder == folder / part.run_key != whole.checkpoints.folder
    evogym = batch_runs(get_backend("evogym"), planned, planned, checkpoints_dir=folder)
    assert all(b.checkpoints is None for b in evogym)


def _log(run_dir: Path) -> list[list[str]]:
    """The training log (progress.csv) less its clock column."""
    rows = [line.split(",") for line in (run_dir / "progress.csv").read_text().splitlines()]
    clock = rows[0].index("time/fps")
    return [row[:clock] + row[clock + 1 :] for row in rows]


def test_a_checkpoint_gives_back_every_array_and_record_exactly(tmp_path) -> None:
    import jax

    states, lanes = synthetic_batch()
    path = tmp_path / CHECKPOINT_FILE
    save_synthetic(path, states, lanes)
    loaded = load_synthetic(path, states)
    assert (loaded.update, loaded.next_eval, loaded.clocks["eval_s"]) == (2, 128, 0.25)
    np.testing.assert_array_equal(loaded.states["w"], states["w"])
    assert loaded.states["t"].dtype == states["t"].dtype
    np.testing.assert_array_equal(
        jax.random.key_data(loaded.states["key"]), jax.random.key_data(states["key"])
    )
    for ours, theirs in zip(loaded.lanes, lanes, strict=True):
        # repr: the log's NaN equals itself only as text; repr of a float keeps every bit.
        assert repr(ours.record) == repr(theirs.record)
        assert (ours.error, ours.failed_at) == (theirs.error, theirs.failed_at)
    best, policy = loaded.lanes[0].best_policy, lanes[0].best_policy
    for a, b in zip(
        (*best.kernels, *best.biases, best.log_std),
        (*policy.kernels, *policy.biases, policy.log_std),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert loaded.lanes[1].best_policy is None
    assert load_synthetic(tmp_path / "absent.npz", states) is None


def _with_array(path: Path, name: str, value: np.ndarray) -> None:
    with np.load(path, allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    arrays[name] = value
    np.savez(path, **arrays)


def test_an_unusable_checkpoint_is_refused_in_one_line_naming_the_file(tmp_path) -> None:
    states, lanes = synthetic_batch()
    good = tmp_path / "good.npz"
    save_synthetic(good, states, lanes)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    other_batch = tmp_path / "other.npz"
    save_synthetic(other_batch, states, lanes, identity={**IDENTITY, "lanes": [["abc", 0], ["abc", 2]]})
    reshaped = tmp_path / "reshaped.npz"
    shutil.copyfile(good, reshaped)
    _with_array(reshaped, "state.2", np.zeros((3, 3, 2), np.float32))  # leaves: key, t, w
    fewer_lanes = tmp_path / "fewer.npz"
    save_synthetic(fewer_lanes, states, lanes[:1])
    cases = {
        truncated: "not a readable checkpoint",
        other_batch: "the checkpoint of another batch",
        reshaped: "state array 2 has shape (3, 3, 2) and dtype float32, this batch's (2, 3, 2) and float32",
        fewer_lanes: "1 lanes, this batch has 2",
    }
    for path, reason in cases.items():
        with pytest.raises(CheckpointError) as caught:
            load_synthetic(path, states)
        message = str(caught.value)
        assert message.startswith(f"{path}: ") and reason in message and "\n" not in message, message
