"""A study folder someone sent you, as an attacker or a careless hand left it: the second hardening
probe's rows, each reproduced through the real CLI on a real EvoGym study (``tiny_study``).

Row 1: code planted in the working folder never runs in any child process. Row 3: a symbolic link
never carries a local file into a report. Rows 6–8: a damaged checkpoint, progress file or run
folder costs that batch or run only. Row 9 and 13: Ray. Rows 10–12: every odd input is one line.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import sqlite3
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from morphcomp.errors import MorphcompError
from morphcomp.sim.padding import checked_padding
from morphcomp.studies.schema import is_run_key
from morphcomp.training.batch_checkpoint import CheckpointError
from morphcomp.training.batch_progress import PROGRESS_FILE, read_progress
from tests.bombs import npy_header, zip_of_zeros
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.conftest import TINY_STUDY_SPEC

PLANTED_MODULES = ("json.py", "multiprocessing/__init__.py")


def _copy(study: Path, to: Path) -> Path:
    shutil.copytree(study, to, symlinks=True)
    return to


def _plant(folder: Path, marker: Path) -> None:
    """Modules that, imported from ``folder``, write ``marker``: a stdlib module every child imports,
    and the package the forkserver's ``python -c`` imports first."""
    for name in PLANTED_MODULES:
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"open({str(marker)!r}, 'a').write({name!r} + '\\n')\n")


def _only_run(study: Path) -> Path:
    (run,) = (study / "runs").iterdir()
    return run


def _planted_spec(root: Path, bodies: tuple[str, ...] = ("333/303",), outcomes: str = "") -> Path:
    from morphcomp.bodies.body import Body

    (root / "bodies").mkdir(parents=True, exist_ok=True)
    for i, text in enumerate(bodies):
        Body.from_text(text).save(root / "bodies" / f"b{i}.json")
    spec = root / "spec.toml"
    spec.write_text(TINY_STUDY_SPEC + outcomes)
    return spec


# --- row 1: no code from the working folder ---------------------------------------------------


@pytest.mark.parametrize("command", ["report", "study-local", "study-ray", "render", "evaluate"])
def test_row_1_code_planted_in_the_working_folder_never_runs(tmp_path, tiny_study, command) -> None:
    marker = tmp_path / "pwned"
    here = tmp_path / "sent"
    study = _copy(tiny_study, here / "study")
    _plant(here, marker)
    spec = _planted_spec(tmp_path / "spec")
    args = {
        "report": ["report", "study"],
        "study-local": ["study", "run", str(spec), "--out", str(tmp_path / "new"), "--no-progress"],
        "study-ray": ["study", "run", str(spec), "--out", str(tmp_path / "new"), "--no-progress",
                      "--executor", "ray"],
        "render": ["render", str(_only_run(study)), "--out", str(tmp_path / "robot.gif"), "--every", "50"],
        "evaluate": ["evaluate", str(_only_run(study)), "--energy"],
    }[command]  # fmt: skip
    result = morphcomp(*args, cwd=here)
    assert result.returncode == 0, result.stderr
    assert not marker.exists(), marker.read_text()
    if command == "report":
        html = (study / "report" / "report.html").read_text()
        assert "data:image/gif;base64," in html, "the GIF child did not render: it ran nothing to test"


def test_row_1_the_planted_modules_do_run_where_python_puts_the_working_folder_first(tmp_path) -> None:
    # The control: without safe-path mode, `python -c` imports them (so the test above can fail).
    marker = tmp_path / "pwned"
    _plant(tmp_path, marker)
    subprocess.run(["python3", "-c", "import json, multiprocessing"], cwd=tmp_path, check=False,
                   env={k: v for k, v in os.environ.items() if k != "PYTHONSAFEPATH"})  # fmt: skip
    assert sorted(marker.read_text().split()) == sorted(PLANTED_MODULES)


# --- row 3: symbolic links --------------------------------------------------------------------


def test_row_3_a_symlinked_file_in_a_study_never_appears_in_its_report(tmp_path, tiny_study) -> None:
    study = _copy(tiny_study, tmp_path / "study")
    (study / "bodies").mkdir()
    secret = tmp_path / "secret.txt"
    secret.write_bytes(b"root:x:0:0:the secret:/root:/bin/bash\n" * 20)
    (study / "bodies" / "gallery.png").symlink_to(secret)
    # A real figure beside it still shows: the section works, and leaves out only the link.
    shutil.copyfile(_only_run(study) / "learning_curve.png", study / "bodies" / "archive.png")
    result = morphcomp("report", str(study), "--no-gif")
    assert result.returncode == 0, result.stderr
    assert "gallery.png is a symbolic link" in result.stdout + result.stderr
    html = (study / "report" / "report.html").read_text()
    assert base64.b64encode(secret.read_bytes()[:30]).decode()[:36] not in html
    assert base64.b64encode((study / "bodies" / "archive.png").read_bytes()).decode() in html


def test_row_3_a_symlinked_run_file_is_not_rendered_and_a_symlinked_report_folder_is_refused(
    tmp_path, tiny_study
) -> None:
    study = _copy(tiny_study, tmp_path / "study")
    run = _only_run(study)
    (run / "run.json").rename(tmp_path / "run.json")
    (run / "run.json").symlink_to(tmp_path / "run.json")
    result = morphcomp("report", str(study))
    assert result.returncode == 0, result.stderr
    assert "run.json is a symbolic link" in result.stdout + result.stderr
    shutil.rmtree(study / "report")
    (tmp_path / "elsewhere").mkdir()
    (study / "report").symlink_to(tmp_path / "elsewhere")
    assert_one_line_error(morphcomp("report", str(study), "--no-gif"), "report is a symbolic link")
    assert not any((tmp_path / "elsewhere").iterdir())


# --- rows 6 and 7: checkpoints and progress files ---------------------------------------------


def test_row_6_a_checkpoint_with_a_huge_clock_or_array_header_is_refused_not_raised(tmp_path) -> None:
    from tests.checkpoint_helpers import load_synthetic, save_synthetic, synthetic_batch

    states, lanes = synthetic_batch()
    good = tmp_path / "good.npz"
    save_synthetic(good, states, lanes)
    with np.load(good, allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    metadata = json.loads(str(arrays["metadata"][()]))
    metadata["clocks"] = {name: int("9" * 400) for name in metadata["clocks"]}
    clock = tmp_path / "clock.npz"
    np.savez(clock, **{**arrays, "metadata": np.array(json.dumps(metadata))})
    header = tmp_path / "header.npz"
    shutil.copyfile(good, header)
    zip_of_zeros(header, "huge.npy", 64, header=npy_header((10**14,), "<f8"), mode="a")
    for path in (clock, header):
        with pytest.raises(CheckpointError) as caught:
            load_synthetic(path, states)
        assert str(caught.value).startswith(f"{path}: ") and "\n" not in str(caught.value)
    link = tmp_path / "link.npz"
    link.symlink_to(good)
    with pytest.raises(CheckpointError, match="a symbolic link"):
        load_synthetic(link, states)


def test_row_6_a_refused_checkpoint_is_set_aside_with_one_warning(tmp_path, capfd) -> None:
    from types import SimpleNamespace

    from morphcomp.training.batch_checkpoint import CHECKPOINT_FILE, CheckpointSchedule
    from morphcomp.training.fast_loop import _resume

    schedule = CheckpointSchedule(folder=tmp_path, every_s=60)
    (tmp_path / CHECKPOINT_FILE).write_bytes(b"not a checkpoint")
    trainer = SimpleNamespace(config=SimpleNamespace(hidden=(8,), rescale_actions=True))
    assert _resume(schedule, {}, 5, {}, [], trainer) is None
    assert not (tmp_path / CHECKPOINT_FILE).exists()
    (aside,) = tmp_path.glob(f"{CHECKPOINT_FILE}.damaged-*")
    assert aside.read_bytes() == b"not a checkpoint"
    warning = capfd.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and f"set aside as {aside.name}" in warning[0], warning


@pytest.mark.parametrize("text", ['{"update": Infinity}', "[" * 100_000, '{"update": 1e999}', "\xff\xfe"])
def test_row_7_a_bad_progress_file_is_ignored_by_status_and_run(tmp_path, tiny_study, text) -> None:
    study = _copy(tiny_study, tmp_path / "study")
    batch = study / ".checkpoints" / "some-batch"
    batch.mkdir(parents=True)
    (batch / PROGRESS_FILE).write_text(text, errors="surrogateescape")
    assert read_progress(batch) is None
    result = morphcomp("study", "status", str(study))
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    result = morphcomp(
        "study", "run", str(tiny_study.parent / "spec.toml"), "--out", str(study), "--no-progress"
    )
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr


# --- row 8: one run's damage fails that run only ----------------------------------------------


def test_row_8_a_link_in_one_run_folder_fails_that_runs_outcomes_only(tmp_path) -> None:
    spec = _planted_spec(tmp_path, bodies=("333/303", "34"), outcomes="\n[outcomes]\nenergy = true\n")
    study = tmp_path / "study"
    assert morphcomp("study", "run", str(spec), "--out", str(study), "--no-progress").returncode == 0
    with sqlite3.connect(study / "study.sqlite") as db:
        db.execute("DELETE FROM outcomes")
    damaged, clean = sorted((study / "runs").iterdir())
    (damaged / "notes.txt").symlink_to("/etc/hostname")
    result = morphcomp("study", "run", str(spec), "--out", str(study), "--outcomes-only", "--no-progress")
    assert "Traceback" not in result.stderr, result.stderr
    with sqlite3.connect(study / "study.sqlite") as db:
        rows = dict(db.execute("SELECT run_key, COALESCE(error, 'ok') FROM outcomes").fetchall())
    assert rows[clean.name] == "ok"
    assert "is a symbolic link" in rows[damaged.name]


# --- rows 9 and 13: Ray -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("address", "needle"),
    [("127.0.0.1:1", "cannot reach the Ray cluster at '127.0.0.1:1'"), ("💥://::::", "is not host:port")],
)
def test_row_9_a_bad_ray_address_is_one_line_within_seconds(tmp_path, address, needle) -> None:
    spec = _planted_spec(tmp_path)
    start = time.monotonic()
    result = morphcomp(
        "study", "run", str(spec), "--out", str(tmp_path / "s"), "--ray-address", address, timeout=60
    )
    assert time.monotonic() - start < 30
    assert_one_line_error(result, needle)
    assert not (tmp_path / "s").exists()


def test_row_13_a_ray_study_leaves_no_temp_folder(tmp_path) -> None:
    spec = _planted_spec(tmp_path)
    # Short: Ray's socket paths inside must stay under 108 bytes.
    ray_tmp = Path(tempfile.mkdtemp(prefix="mc-ray-", dir="/tmp"))
    result = subprocess.run(
        [Path(os.sys.executable).with_name("morphcomp"), "study", "run", str(spec), "--out", str(tmp_path / "s"),
         "--executor", "ray", "--no-progress"],
        capture_output=True, text=True, env={**os.environ, "RAY_TMPDIR": str(ray_tmp)}, timeout=600, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    deadline = time.monotonic() + 10  # the watchdog removes it as it exits
    while list(ray_tmp.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert list(ray_tmp.iterdir()) == []
    ray_tmp.rmdir()


# --- rows 10 to 12: one line for every odd input ----------------------------------------------


@pytest.mark.parametrize(
    ("table", "column", "commands"),
    [
        ("bodies", "metrics_json", ("export", "analyze", "report")),
        ("results", "result_json", ("export", "analyze", "report")),
        ("meta", "spec_json", ("status",)),
    ],
)
def test_row_10_bad_json_in_the_store_is_one_line(tmp_path, tiny_study, table, column, commands) -> None:
    study = _copy(tiny_study, tmp_path / "study")
    with sqlite3.connect(study / "study.sqlite") as db:
        if table == "meta":
            db.execute("UPDATE meta SET value = '{not json' WHERE key = 'spec_json'")
        else:
            db.execute(f"UPDATE {table} SET {column} = '[' || {column}")
    argv = {
        "export": ["study", "export", str(study), "--out", str(tmp_path / "d.csv")],
        "analyze": ["analyze", str(study)],
        "report": ["report", str(study), "--no-gif"],
        "status": ["study", "status", str(study)],
    }
    for command in commands:
        assert_one_line_error(morphcomp(*argv[command]), "is not valid JSON", "restore it from a backup")


@pytest.mark.parametrize("fitness", ["0.5", [0.5], {"a": 1}])
def test_row_10_a_run_json_fitness_that_is_no_number_is_one_line(tmp_path, tiny_run, fitness) -> None:
    run = shutil.copytree(tiny_run, tmp_path / "run")
    data = json.loads((run / "run.json").read_text())
    data["fitness"] = fitness
    (run / "run.json").write_text(json.dumps(data))
    assert_one_line_error(morphcomp("evaluate", str(run)), "fitness", "is not a number")


@pytest.mark.parametrize("value", [float("inf"), 10**11, -1, 2.5, "3"])
def test_row_10_a_sim_padding_that_is_no_size_is_one_line(value) -> None:
    sizes = {"points": 40, "edges": 100, "actuators": 4, "voxels": 9, "waves": 1, "wave_width": 1}
    assert checked_padding(sizes).points == 40
    with pytest.raises(MorphcompError) as caught:
        checked_padding({**sizes, "points": value})
    assert "sim_padding points" in str(caught.value) and "\n" not in str(caught.value)


def test_row_10_deeply_nested_edges_json_is_one_line(tmp_path) -> None:
    (tmp_path / "deep.json").write_text("[" * 100_000)
    result = morphcomp(
        "bodies", "--bins", "fixed", "--edges", str(tmp_path / "deep.json"), "--out", str(tmp_path / "b")
    )
    assert_one_line_error(result, "nested too deeply")


def test_row_10_a_very_long_task_name_in_a_csv_makes_a_report(tmp_path, tiny_study) -> None:
    data = tmp_path / "data.csv"
    assert morphcomp("study", "export", str(tiny_study), "--out", str(data)).returncode == 0
    frame = pd.read_csv(data)
    frame["task"] = "🦾" * 90
    frame.to_csv(data, index=False)
    result = morphcomp("report", str(data), "--out", str(tmp_path / "report"))
    assert result.returncode == 0, result.stderr
    assert all(len(p.name.encode()) < 255 for p in (tmp_path / "report").rglob("*"))


def test_row_10_an_unwritable_out_is_one_line(tmp_path, tiny_study, tiny_run) -> None:
    under_a_file = tmp_path / "file.txt"
    under_a_file.write_text("x")
    for out in ("/proc/x/y", str(under_a_file / "out")):
        for argv in (
            ["train", "--task", "Walker-v0", "--body", "33", "--timesteps", "64", "--out", out],
            ["render", str(tiny_run), "--out", f"{out}.gif", "--every", "50"],
            ["report", str(tiny_study), "--no-gif", "--out", out],
            ["analyze", str(tiny_study), "--budget-sensitivity", "--figure", f"{out}.png"],
        ):
            assert_one_line_error(morphcomp(*argv), f"cannot write {out}", "choose another")


def test_row_11_a_run_key_that_is_a_path_is_never_read(tmp_path, tiny_study) -> None:
    study = _copy(tiny_study, tmp_path / "a" / "b" / "study")
    outside = tmp_path / "x"
    shutil.copytree(_only_run(study), outside)
    key = _only_run(study).name
    with sqlite3.connect(study / "study.sqlite") as db:
        for table in ("runs", "results", "evals"):
            db.execute(f"UPDATE {table} SET run_key = '../../../x' WHERE run_key = ?", (key,))
    result = morphcomp("report", str(study))
    assert result.returncode == 0, result.stderr
    assert "is not a run key" in result.stdout + result.stderr
    assert not list((study / "report").rglob("*.gif"))
    assert not is_run_key("../../../x") and not is_run_key("/etc") and is_run_key(key)


@pytest.mark.parametrize(
    "argv",
    [
        ["study", "run", "s.toml", "--out", "o", "--workers", "nan"],
        ["train", "--task", "Walker-v0", "--body", "33", "--out", "o", "--seed", "nan"],
        ["render", "run", "--out", "o.gif", "--fps", "abc"],
        ["bodies", "--levels", "nan"],
        ["no-such-command"],
    ],
)
def test_row_12_argparse_errors_are_one_line(argv) -> None:
    assert_one_line_error(morphcomp(*argv), "error:", "--help")
