"""Fuzzing the files a study keeps: the store's JSON columns, a batch's checkpoint and its progress
file. Whatever they hold, reading them gives a value or one line naming the problem, never a
traceback, and never runs code (every reader here parses JSON or plain arrays only)."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from morphcomp.dataset.rows import dataset_records, outcome_records
from morphcomp.errors import MorphcompError
from morphcomp.studies.store import StudyStore
from morphcomp.training.batch_checkpoint import CheckpointError
from morphcomp.training.batch_progress import PROGRESS_FILE, BatchProgress, read_progress

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=5)
    ),
    max_leaves=25,
)
# Text that is JSON of any shape, JSON close to what the store writes, or not JSON at all.
stored_texts = (
    json_values.map(json.dumps)
    | st.text(max_size=60)
    | st.sampled_from(["[" * 50_000, "{}", "[]", "null", "NaN", '{"normalized": 1}', "1e999"])
)


def _one_line(err: MorphcompError) -> None:
    assert str(err).strip() and len(str(err).splitlines()) == 1, str(err)


@FUZZ
@given(
    column=st.sampled_from(
        ["bodies.metrics_json", "bodies.cell_json", "results.result_json", "outcomes.values_json"]
    ),
    text=stored_texts,
)
def test_any_text_in_a_stored_json_column_reads_or_is_one_line(
    tmp_path_factory, tiny_study, column, text
) -> None:
    study = Path(shutil.copytree(tiny_study, tmp_path_factory.mktemp("fuzz") / "study"))
    table, name = column.split(".")
    with sqlite3.connect(study / "study.sqlite") as db:
        if table == "outcomes":
            (key,) = db.execute("SELECT run_key FROM runs").fetchone()
            db.execute(
                "INSERT INTO outcomes (run_key, outcome_group, status, attempts, values_json, computed_at) "
                "VALUES (?, 'energy', 'done', 1, ?, 0)",
                (key, text),
            )
        else:
            db.execute(f"UPDATE {table} SET {name} = ?", (text,))
    try:
        with StudyStore(study) as store:
            records = dataset_records(store)
            outcome_records(store)
    except MorphcompError as err:
        _one_line(err)
    else:
        assert len(records) == 1


@FUZZ
@given(text=stored_texts | json_values.map(lambda v: json.dumps({"update": v, "updates": 5})))
def test_any_progress_file_reads_or_is_ignored(tmp_path_factory, text) -> None:
    folder = tmp_path_factory.mktemp("progress")
    (folder / PROGRESS_FILE).write_text(text)
    assert read_progress(folder) is None or isinstance(read_progress(folder), BatchProgress)


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory) -> tuple[bytes, dict]:
    from tests.checkpoint_helpers import save_synthetic, synthetic_batch

    states, lanes = synthetic_batch()
    path = tmp_path_factory.mktemp("checkpoint") / "checkpoint.npz"
    save_synthetic(path, states, lanes)
    return path.read_bytes(), states


@FUZZ
@given(data=st.data())
def test_any_damage_to_a_checkpoint_is_refused_in_one_line(tmp_path_factory, checkpoint_bytes, data) -> None:
    from tests.checkpoint_helpers import load_synthetic

    good, states = checkpoint_bytes
    damaged = bytearray(good)
    for _ in range(data.draw(st.integers(1, 8))):
        at = data.draw(st.integers(0, len(damaged) - 1))
        damaged[at] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(len(damaged) // 2, len(damaged)))
    path = tmp_path_factory.mktemp("damaged") / "checkpoint.npz"
    path.write_bytes(bytes(damaged[:cut]))
    try:
        load_synthetic(path, states)
    except CheckpointError as err:
        _one_line(err)
