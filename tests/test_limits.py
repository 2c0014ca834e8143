"""Every size is bounded before anything is allocated (morphcomp.limits), and refused in one line.

The rows are those of the second hardening probe: one flag or one spec field that took all memory
or ran for ever, and small files that inflate to gigabytes. Each refusal is made by the real CLI
under a memory limit (:data:`DATA_LIMIT`), whose peak resident memory is measured from a parent of
its own; the functions that refuse are timed in-process too, since the acceptance asks for a
refusal within seconds.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from morphcomp import limits
from morphcomp.bodies.body import Body, InvalidBodyError
from morphcomp.errors import MorphcompError
from morphcomp.fileio import UnreadableArchive, read_plain_npz
from morphcomp.studies.spec import StudySpec
from tests.bombs import npy_header, zip_of_zeros
from tests.cli_helpers import MORPHCOMP, assert_one_line_error

GIB = 1 << 30
# The data segment a refused command may have at most (RLIMIT_DATA: the heap and private
# mappings, where numpy puts its arrays). A command importing torch, JAX and matplotlib runs well
# within it; an allocation of a gigabyte or more on top fails with a MemoryError, a traceback.
DATA_LIMIT = 3 * GIB // 2
# Runs a command under that limit and prints its exit status, stderr and peak RSS (KiB) as JSON: a
# parent of its own, so that no other child of the test process counts towards the peak.
_MEASURE = f"""
import json, resource, subprocess, sys
limit = lambda: resource.setrlimit(resource.RLIMIT_DATA, ({DATA_LIMIT}, {DATA_LIMIT}))
child = subprocess.run(sys.argv[1:], capture_output=True, text=True, preexec_fn=limit)
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({{"rc": child.returncode, "stderr": child.stderr, "peak_kib": peak}}))
"""


def _measured(*args: str, cwd: Path | None = None) -> tuple[subprocess.CompletedProcess[str], int]:
    """Runs ``morphcomp args``; returns its result and its peak resident memory in bytes."""
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE, MORPHCOMP, *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )
    data = json.loads(out.stdout)
    result = subprocess.CompletedProcess(args, data["rc"], "", data["stderr"])
    return result, data["peak_kib"] * 1024


def test_the_memory_limit_stops_an_allocation_of_two_gigabytes() -> None:
    # The control: under the limit the refusals run in, a 2 GiB array fails (so those tests can fail).
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE, sys.executable, "-c", "import numpy as np; np.ones(1 << 28)"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    data = json.loads(out.stdout)
    assert data["rc"] != 0 and "MemoryError" in data["stderr"]


def _assert_refused_small(result: subprocess.CompletedProcess[str], peak: int, *needles: str) -> None:
    assert_one_line_error(result, *needles)
    # The peak includes the libraries the command imported (torch, JAX and EvoGym together come to
    # about 1 GiB on CI's machine); the data-segment limit is what bounds any allocation on top.
    assert peak < DATA_LIMIT, f"peak RSS {peak / GIB:.2f} GiB"


def _timed_refusal(call, *args, error=MorphcompError, **kwargs) -> str:
    start = time.perf_counter()
    with pytest.raises(error) as raised:
        call(*args, **kwargs)
    elapsed = time.perf_counter() - start
    assert elapsed < 5, f"refused after {elapsed:.1f} s"
    message = str(raised.value)
    assert len(message.splitlines()) == 1, message
    return message


# --- row 2: one flag --------------------------------------------------------------------------


def test_row_2_a_hundred_million_envs_is_refused_before_anything_is_allocated(tmp_path) -> None:
    result, peak = _measured(
        "train", "--task", "Walker-v0", "--body", "333/343", "--backend", "fast",
        "--n-envs", "100000000", "--timesteps", "128", "--out", str(tmp_path / "x"),
    )  # fmt: skip
    _assert_refused_small(result, peak, "--n-envs is 100,000,000", "MORPHCOMP_LIMIT_ENVS")
    assert not (tmp_path / "x").exists()


# --- row 4: decompression bombs ---------------------------------------------------------------


def test_row_4_an_npz_that_inflates_past_the_limit_is_refused_unread(tmp_path) -> None:
    bomb = tmp_path / "policy.npz"
    zip_of_zeros(bomb, "weights.npy", limits.FILE_BYTES.value + (64 << 20))
    assert bomb.stat().st_size < 4 << 20
    message = _timed_refusal(read_plain_npz, bomb, error=UnreadableArchive)
    assert "over the limit" in message and "MORPHCOMP_LIMIT_FILE_BYTES" in message


def test_row_4_an_array_header_claiming_more_than_its_entry_is_refused(tmp_path) -> None:
    claims = tmp_path / "claims.npz"
    with zipfile.ZipFile(claims, "w") as archive:
        archive.writestr("metadata.npy", npy_header((10**14,), "<f8") + bytes(64))
    assert "over the limit" in _timed_refusal(read_plain_npz, claims, error=UnreadableArchive)
    modest = tmp_path / "modest.npz"
    with zipfile.ZipFile(modest, "w") as archive:
        archive.writestr("weights.npy", npy_header((1000,), "<f8") + bytes(64))
    assert "more than its entry holds" in _timed_refusal(read_plain_npz, modest, error=UnreadableArchive)


def test_row_4_a_huge_body_npz_is_refused_from_its_header(tmp_path) -> None:
    body = tmp_path / "huge.npz"
    zip_of_zeros(body, "structure.npy", 12000 * 12000, header=npy_header((12000, 12000), "|i1"))
    assert body.stat().st_size < 2 << 20
    assert "over the limit of 4,096" in _timed_refusal(Body.load, body, error=InvalidBodyError)
    result, peak = _measured("validate", str(body))
    _assert_refused_small(result, peak, "not a readable .npz file")


def test_row_4_a_zip_nested_in_policy_pth_counts_its_inflated_size(tmp_path, tiny_run) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    inner = tmp_path / "policy.pth"
    zip_of_zeros(inner, "archive/data/0", 300 << 20)
    for name in ("policy_best.zip", "policy_final.zip"):
        with zipfile.ZipFile(run / name) as archive:
            entries = {n: archive.read(n) for n in archive.namelist() if n != "policy.pth"}
        with zipfile.ZipFile(run / name, "w") as archive:
            for entry, data in entries.items():
                archive.writestr(entry, data)
            archive.writestr("policy.pth", inner.read_bytes())
    result, peak = _measured("evaluate", str(run))
    _assert_refused_small(result, peak, "policy.pth inflates to", "over 256 MiB")


def test_row_12_numpys_three_line_header_message_is_one_line(tmp_path) -> None:
    # An .npy header past numpy's 10,000-byte safety bound gets a message of three lines from numpy.
    text = npy_header((2, 2), "|i1")[10:].rstrip()  # the header's dict, after magic and length
    long_header = text.ljust(19_999) + b"\n"
    body = tmp_path / "long-header.npz"
    with zipfile.ZipFile(body, "w") as archive:
        archive.writestr(
            "structure.npy",
            np.lib.format.magic(2, 0) + len(long_header).to_bytes(4, "little") + long_header + bytes(4),
        )
    with (
        pytest.raises(ValueError) as numpy_says,
        zipfile.ZipFile(body) as archive,
        archive.open("structure.npy") as member,
    ):
        np.lib.format.read_array(member)
    assert len(str(numpy_says.value).splitlines()) == 3
    message = _timed_refusal(Body.load, body, error=InvalidBodyError)
    assert "not a readable .npz file" in message and "is large and may not be safe" in message


def test_row_2_the_envs_bound_is_checked_before_anything_is_built() -> None:
    from morphcomp.training.ppo_config import PPOConfig

    message = _timed_refusal(PPOConfig, hidden=(8,), n_envs=100_000_000, n_steps=128, batch_size=128)
    assert "n_envs is 100,000,000" in message


# --- row 5: sizes in specs and flags ----------------------------------------------------------

_SPEC = """
name = "bounded"
tasks = ["Walker-v0"]
controllers = [[8]]
backend = "{backend}"
{extra}

[bodies]
source = "{source}"
{bodies}
"""


def _spec(tmp_path: Path, *, extra: str = "", backend: str = "evogym", archive: str = "") -> Path:
    (tmp_path / "bodies").mkdir(exist_ok=True)
    Body.from_text("333/303").save(tmp_path / "bodies" / "a.json")
    source, bodies = (
        ("map_elites", f"[bodies.map_elites]\n{archive}") if archive else ("folder", 'path = "bodies"')
    )
    path = tmp_path / "spec.toml"
    path.write_text(_SPEC.format(backend=backend, extra=extra, source=source, bodies=bodies))
    return path


@pytest.mark.parametrize(
    ("extra", "archive", "backend", "needle"),
    [
        (f"seeds = {list(range(200_000))}", "", "evogym", "the number of seeds is 200,000"),
        ("", "generations = 1000000000", "evogym", "generations is 1,000,000,000"),
        ("", "per_cell = 1000000000", "evogym", "per_cell is 1,000,000,000"),
        ("", 'grid = "10000x10000"', "evogym", "grid is 10,000, over the limit of 64"),
        ("[overrides]\nn_steps = 100000000", "", "fast", "n_steps is 100,000,000"),
        ("[overrides]\neval_episodes = 1000000000", "", "evogym", "eval_episodes is 1,000,000,000"),
    ],
    ids=["seeds", "generations", "per_cell", "grid", "n_steps", "eval_episodes"],
)
def test_row_5_a_spec_over_a_limit_is_refused_on_load(tmp_path, extra, archive, backend, needle) -> None:
    path = _spec(tmp_path, extra=extra, backend=backend, archive=archive)
    message = _timed_refusal(StudySpec.load, path)
    assert needle in message and "MORPHCOMP_LIMIT_" in message, message


def test_row_5_a_limit_is_raised_by_its_variable_and_a_bad_variable_is_one_line(monkeypatch) -> None:
    with pytest.raises(MorphcompError, match="over the limit of 10,000 seeds"):
        limits.SEEDS.check(10_001)
    monkeypatch.setenv("MORPHCOMP_LIMIT_SEEDS", "20000")
    limits.SEEDS.check(10_001)
    monkeypatch.setenv("MORPHCOMP_LIMIT_SEEDS", "many")
    with pytest.raises(MorphcompError, match="MORPHCOMP_LIMIT_SEEDS must be a positive integer"):
        limits.SEEDS.check(1)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("bodies", "--generations", "1000000000"), "generations is 1,000,000,000"),
        (("bodies", "--grid", "10000x10000"), "over the limit of 64 voxels"),
        (("train", "--task", "Walker-v0", "--body", "33", "--set", "eval_episodes=1000000000"),
         "eval_episodes is 1,000,000,000"),
    ],
    ids=["generations", "grid", "eval_episodes"],
)  # fmt: skip
def test_row_5_a_flag_over_a_limit_is_one_line(tmp_path, args, needle) -> None:
    result, peak = _measured(*args, "--out", str(tmp_path / "out"))
    _assert_refused_small(result, peak, needle)
    assert not (tmp_path / "out").exists()


def test_row_5_a_run_json_asking_for_a_billion_episodes_is_refused(tmp_path, tiny_run) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    data = json.loads((run / "run.json").read_text())
    data["settings"]["eval_episodes"] = 1_000_000_000
    (run / "run.json").write_text(json.dumps(data))
    result, peak = _measured("evaluate", str(run), "--energy")
    _assert_refused_small(result, peak, "episodes is 1,000,000,000")
