"""The SQLite store: transactions, resume semantics, spec refusal, atomic run folders, export rows."""

from __future__ import annotations

import json
import sqlite3
import tarfile
from io import BytesIO

import pytest

from morphcomp.bodies.body import Body
from morphcomp.bodies.metrics import compute_metrics
from morphcomp.dataset.rows import dataset_columns, dataset_records
from morphcomp.errors import MorphcompError
from morphcomp.studies.store import MAX_INTERRUPTIONS, StudyStore
from morphcomp.training.run_folder import pack_run_dir


def _store(tmp_path, **spec) -> StudyStore:
    store = StudyStore(tmp_path / "study", create=True)
    store.init_spec(
        spec_hash=spec.get("hash", "h1"),
        spec_text="name = 'x'",
        spec_json="{}",
        version="0",
        fitness_protocol="held-out",
    )
    body = Body.from_text("33/34")
    store.add_bodies(
        [(body.key, body.text, body.grid.tolist(), [0, 1, 2, 0], compute_metrics(body).to_json())]
    )
    store.add_runs([(f"r{i}", body.key, "Walker-v0", "ppo", "16x16", i) for i in range(3)])
    return store


def _result(fitness: float = 1.5) -> dict:
    return {
        "status": "done", "fitness": fitness, "final_return": 1.0, "obs_dim": 20, "act_dim": 3,
        "flops": 2 * (20 * 16 + 16 * 16 + 16 * 3), "log2_flops": 10.3, "timesteps": 256,
        "wall_time_s": 2.0, "env_steps_per_s": 128.0, "unstable_count": 0, "preset": "sane",
        "evals": [[128, 0.5], [256, fitness]],
    }  # fmt: skip


def _tar(files: dict[str, bytes]) -> bytes:
    buffer = BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, BytesIO(data))
    return buffer.getvalue()


def test_a_missing_study_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(MorphcompError, match="is not a study folder"):
        StudyStore(tmp_path / "nothing")


def test_a_different_spec_is_refused(tmp_path) -> None:
    _store(tmp_path).close()
    with StudyStore(tmp_path / "study", create=True) as store:
        store.init_spec(
            spec_hash="h1", spec_text="", spec_json="{}", version="0", fitness_protocol="held-out"
        )  # same: fine
        with pytest.raises(MorphcompError, match="different spec"):
            store.init_spec(
                spec_hash="h2", spec_text="", spec_json="{}", version="0", fitness_protocol="held-out"
            )


def test_runs_are_added_once(tmp_path) -> None:
    with _store(tmp_path) as store:
        body_key = store.runs()[0].body_key
        store.add_runs([("r0", body_key, "Walker-v0", "ppo", "16x16", 0)])
        assert [r.run_key for r in store.runs()] == ["r0", "r1", "r2"]
        assert store.counts() == {"pending": 3, "running": 0, "done": 0, "failed": 0}


def test_complete_run_is_all_or_nothing(tmp_path) -> None:
    with _store(tmp_path) as store:
        store.mark_running("r0")
        bad = _result()
        del bad["flops"]  # a malformed result must leave no half-written state
        with pytest.raises(KeyError):
            store.complete_run("r0", bad, _tar({"run.json": b"{}"}))
        assert store.counts()["running"] == 1
        assert store.done_rows() == []
        store.complete_run("r0", _result(2.5), _tar({"run.json": b"{}", "policies/best.zip": b"zip"}))
        assert store.counts() == {"pending": 2, "running": 0, "done": 1, "failed": 0}
        assert (store.runs_dir / "r0" / "policies" / "best.zip").read_bytes() == b"zip"
        assert [(r["timestep"], r["mean_return"]) for r in store.eval_rows()] == [(128, 0.5), (256, 2.5)]


def test_a_retried_run_replaces_its_folder_and_rows(tmp_path) -> None:
    with _store(tmp_path) as store:
        store.complete_run("r1", _result(1.0), _tar({"a.txt": b"first", "old.txt": b"x"}))
        store.complete_run("r1", _result(3.0), _tar({"a.txt": b"second"}))
        assert (store.runs_dir / "r1" / "a.txt").read_bytes() == b"second"
        assert not (store.runs_dir / "r1" / "old.txt").exists()
        assert [row["fitness"] for row in store.done_rows()] == [3.0]
        assert len(store.eval_rows()) == 2
        assert sorted(p.name for p in store.runs_dir.iterdir()) == ["r1"]


def test_an_interruption_gives_the_attempt_back(tmp_path) -> None:
    with _store(tmp_path) as store:
        store.mark_running("r0")
        store.mark_running("r1")
        store.complete_run("r1", _result(), _tar({}))
        assert store.recover_interrupted() == 1  # r0 was running when the driver died
        [r0] = [r for r in store.runs() if r.run_key == "r0"]
        assert (r0.status, r0.attempts, r0.interruptions) == ("pending", 0, 1)
        assert "interrupted" in r0.error
        assert [r.run_key for r in store.runs_to_start(max_attempts=3)] == ["r0", "r2"]
        store.mark_running("r0")
        store.mark_failed("r0", "worker died from signal SIGSEGV")
        store.mark_running("r0")
        store.mark_failed("r0", "worker died from signal SIGSEGV")
        store.mark_running("r0")
        store.mark_failed("r0", "worker died from signal SIGSEGV")
        assert [r.run_key for r in store.runs_to_start(max_attempts=3)] == ["r2"]


def test_repeated_interruptions_are_bounded(tmp_path) -> None:
    with _store(tmp_path) as store:
        for _ in range(MAX_INTERRUPTIONS - 1):
            store.mark_running("r0")
            store.recover_interrupted()
        [r0] = [r for r in store.runs() if r.run_key == "r0"]
        assert (r0.status, r0.attempts, r0.interruptions) == ("pending", 0, MAX_INTERRUPTIONS - 1)
        store.mark_running("r0")  # the driver dies on this run once more: now it counts
        store.recover_interrupted()
        [r0] = [r for r in store.runs() if r.run_key == "r0"]
        assert (r0.status, r0.attempts, r0.interruptions) == ("failed", 1, MAX_INTERRUPTIONS)
        assert r0.error == f"interrupted {MAX_INTERRUPTIONS} times: the study stopped while it ran"


def test_a_second_driver_is_locked_out(tmp_path) -> None:
    with _store(tmp_path):
        with pytest.raises(MorphcompError, match=r"in use by a running study driver \(pid \d+\)"):
            StudyStore(tmp_path / "study", create=True)
        with StudyStore(tmp_path / "study") as reader:  # readers need no lock
            assert reader.counts()["pending"] == 3
    StudyStore(tmp_path / "study", create=True).close()  # released on close


def test_changed_bodies_are_refused(tmp_path) -> None:
    with _store(tmp_path) as store:
        store.check_bodies(["a", "b"])
        store.check_bodies(["b", "a"])
        with pytest.raises(
            MorphcompError, match=r"bodies .* changed since the study started \(1 added, 1 removed"
        ):
            store.check_bodies(["a", "c"])


def test_a_file_is_not_a_study_folder(tmp_path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(MorphcompError, match="is a file, not a study folder"):
        StudyStore(tmp_path / "file", create=True)


def test_a_failed_training_result_records_its_reason(tmp_path) -> None:
    with _store(tmp_path) as store:
        store.mark_running("r2")
        store.complete_run(
            "r2", {"status": "failed", "error": "NaN observation at step 17"}, _tar({"run.json": b"{}"})
        )
        [r2] = [r for r in store.runs() if r.run_key == "r2"]
        assert (r2.status, r2.error) == ("failed", "NaN observation at step 17")
        assert (store.runs_dir / "r2" / "run.json").exists()


def test_wal_mode_and_readers_during_writes(tmp_path) -> None:
    with _store(tmp_path) as store:
        reader = sqlite3.connect(store.db_path)
        assert reader.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        with store.transaction() as db:
            db.execute("UPDATE runs SET status = 'running' WHERE run_key = 'r0'")
            # A reader (e.g. `morphcomp study status`) sees the last committed state meanwhile.
            assert reader.execute("SELECT status FROM runs WHERE run_key = 'r0'").fetchone()[0] == "pending"
        assert reader.execute("SELECT status FROM runs WHERE run_key = 'r0'").fetchone()[0] == "running"
        reader.close()


def test_dataset_records_have_every_column(tmp_path) -> None:
    with _store(tmp_path) as store:
        store.complete_run("r0", _result(), _tar({}))
        [record] = dataset_records(store)
    assert list(record) == dataset_columns()
    metrics = compute_metrics(Body.from_text("33/34"))
    assert record["composite"] == metrics.composite
    assert record["connectivity_norm"] == metrics.normalized["connectivity"]
    assert (record["heterogeneity_level"], record["symmetry_level"]) == (0, 2)
    assert record["flops"] == 2 * (20 * 16 + 16 * 16 + 16 * 3)
    assert record["preset"] == "sane"
    # A result without a protocol was stored before held-out fitness: its fitness is the best evaluation.
    assert (record["fitness_protocol"], record["best_eval_return"]) == ("best-eval", record["fitness"])


def test_a_held_out_result_exports_its_protocol_and_its_selection_score(tmp_path) -> None:
    result = {**_result(), "fitness": 0.25, "fitness_protocol": "held-out", "best_eval_return": 0.75}
    with _store(tmp_path) as store:
        store.complete_run("r0", result, _tar({}))
        [record] = dataset_records(store)
    assert (record["fitness"], record["best_eval_return"], record["fitness_protocol"]) == (
        0.25,
        0.75,
        "held-out",
    )


def test_a_store_keeps_the_fitness_protocol_it_was_made_with(tmp_path) -> None:
    with StudyStore(tmp_path / "new", create=True) as store:
        made = store.init_spec(
            spec_hash="h", spec_text="", spec_json="{}", version="0", fitness_protocol="held-out"
        )
        assert made == store.fitness_protocol() == "held-out"
    with StudyStore(tmp_path / "old", create=True) as store:
        # A store of the code before protocols: its spec is recorded, its protocol is not.
        with store.transaction() as db:
            db.execute("INSERT INTO meta (key, value) VALUES ('spec_hash', 'h')")
        assert store.fitness_protocol() == "best-eval"
        resumed = store.init_spec(
            spec_hash="h", spec_text="", spec_json="{}", version="0", fitness_protocol="held-out"
        )
        assert resumed == "best-eval"
        assert store.get_meta("fitness_protocol") == "best-eval"


def test_pack_run_dir_round_trips(tmp_path) -> None:
    run = tmp_path / "run"
    (run / "policies").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"a": 1}))
    (run / "policies" / "best.zip").write_bytes(b"\x00\x01")
    with tarfile.open(fileobj=BytesIO(pack_run_dir(run))) as tar:
        assert sorted(tar.getnames()) == ["policies/best.zip", "run.json"]


def test_readers_open_the_store_read_only(tmp_path) -> None:
    _store(tmp_path).close()
    with StudyStore(tmp_path / "study") as reader:
        assert reader.counts()["pending"] == 3
        with pytest.raises(MorphcompError, match="readonly"):
            reader.mark_running("r0")
