"""A run folder is untrusted input: nothing in it runs code, and a tampered one is one clear line.

The exploit of the hardening issue: a pickle whose ``__reduce__`` calls ``os.system``, planted in
``policy_best.zip``'s ``data`` entry, ran under ``evaluate``, ``render`` and ``report`` because they
loaded the zip with SB3's ``load``. Each test first checks that the planted payload is live (SB3's
own ``load`` runs it), so the test fails if the payload rots instead of passing vacuously.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3 import PPO

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.replay import load_policy, run_env
from morphcomp.report.writer import write_report
from morphcomp.training import train
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import load_run
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.run_folders import one_run_report_inputs, plant_pickle_payload, replace_sb3_weights

BODY = "333/343"


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory) -> tuple[Path, str, object]:
    study = tmp_path_factory.mktemp("study")
    run_key = "run"
    result = train(
        body=Body.from_text(BODY),
        task="Walker-v0",
        out_dir=study / "runs" / run_key,
        preset="sane",
        hidden=(8, 8),
        timesteps=128,
        progress=False,
    )
    return study, run_key, result


def _malicious_copy(clean_run, tmp_path: Path, *, in_weights: bool = False) -> tuple[Path, Path, Path]:
    """A copy of the study with a payload in its best policy: (study, run folder, marker file)."""
    study, run_key, _ = clean_run
    copy = tmp_path / "study"
    shutil.copytree(study, copy)
    marker = tmp_path / "payload-ran"
    run_dir = copy / "runs" / run_key
    plant_pickle_payload(run_dir / "policy_best.zip", marker, in_weights=in_weights)
    return copy, run_dir, marker


def _assert_payload_is_live(run_dir: Path, marker: Path) -> None:
    probe = run_dir.parent / "probe.zip"
    shutil.copy(run_dir / "policy_best.zip", probe)
    PPO.load(probe, device="cpu")
    assert marker.exists(), "the planted payload does not run under SB3's load: the test proves nothing"
    marker.unlink()
    probe.unlink()


def test_evaluate_never_runs_the_payload_and_still_reproduces_the_fitness(clean_run, tmp_path) -> None:
    _, _, result = clean_run
    _, run_dir, marker = _malicious_copy(clean_run, tmp_path)
    _assert_payload_is_live(run_dir, marker)
    evaluated = morphcomp("evaluate", str(run_dir), "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    assert not marker.exists()
    # The weights alone rebuild the policy exactly: the recorded fitness, bit for bit.
    assert json.loads(evaluated.stdout)["mean_return"] == result.fitness


@pytest.mark.slow
def test_render_never_runs_the_payload(clean_run, tmp_path) -> None:
    _, run_dir, marker = _malicious_copy(clean_run, tmp_path)
    _assert_payload_is_live(run_dir, marker)
    rendered = morphcomp("render", str(run_dir), "--out", str(tmp_path / "robot.gif"), "--every", "50")
    assert rendered.returncode == 0, rendered.stderr
    assert (tmp_path / "robot.gif").stat().st_size > 0
    assert not marker.exists()


@pytest.mark.slow
def test_report_never_runs_the_payload(clean_run, tmp_path) -> None:
    _, run_key, result = clean_run
    study, run_dir, marker = _malicious_copy(clean_run, tmp_path)
    _assert_payload_is_live(run_dir, marker)
    files = write_report(one_run_report_inputs(result, run_key=run_key, study_dir=study), tmp_path / "report")
    assert tmp_path / "report" / "best" / "Walker-v0.gif" in files.figures, files.notes
    assert not marker.exists()


def test_a_payload_inside_the_weights_is_refused_in_one_line(clean_run, tmp_path) -> None:
    _, run_dir, marker = _malicious_copy(clean_run, tmp_path, in_weights=True)
    assert_one_line_error(morphcomp("evaluate", str(run_dir)), "policy.pth holds more than weights")
    assert not marker.exists()


def _run_copy(clean_run, tmp_path: Path) -> Path:
    study, run_key, _ = clean_run
    run_dir = tmp_path / "run"
    shutil.copytree(study / "runs" / run_key, run_dir)
    return run_dir


def _edit_run_json(run_dir: Path, **changes) -> None:
    run = json.loads((run_dir / "run.json").read_text())
    for dotted, value in changes.items():
        *parents, key = dotted.split("__")
        target = run
        for parent in parents:
            target = target[parent]
        target[key] = value
    (run_dir / "run.json").write_text(json.dumps(run))


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"algo": "sac"}, "do not fit a sac policy"),
        ({"algo": "dqn"}, "algo 'dqn' is none of"),
        ({"eval_seed": "7"}, "eval_seed '7' is not an integer"),
        ({"settings__rescale_actions": "yes"}, "rescale_actions 'yes' is not true or false"),
        ({"body": {"grid": [[9]]}}, "run.json's"),
        ({"hidden": [8, "8"]}, "hidden [8, '8'] is not a list of layer sizes"),
        ({"hidden": [16, 16]}, "do not fit a ppo policy with hidden sizes [16, 16]"),
        ({"obs_dim": 0}, "obs_dim 0 is not a positive integer"),
        ({"task": ["Walker-v0"]}, "is not a task id"),
    ],
)
def test_an_edited_run_json_is_one_line(clean_run, tmp_path, changes, needle) -> None:
    run_dir = _run_copy(clean_run, tmp_path)
    _edit_run_json(run_dir, **changes)
    assert_one_line_error(morphcomp("evaluate", str(run_dir)), needle)


def test_a_body_edited_to_other_dimensions_is_one_line_after_evogyms_banner(clean_run, tmp_path) -> None:
    # Only building the environment tells the observation size, and EvoGym prints its banner then.
    run_dir = _run_copy(clean_run, tmp_path)
    _edit_run_json(run_dir, body={"grid": [[3, 3, 3, 3], [3, 0, 0, 3]]})
    evaluated = morphcomp("evaluate", str(run_dir))
    evaluated.stderr = "".join(
        line
        for line in evaluated.stderr.splitlines(keepends=True)
        if not line.startswith("Using Evolution Gym")
    )
    assert_one_line_error(evaluated, "the run folder was edited")


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"\xff\xfe\x00{", "unreadable run.json"),
        (b"[" * 100_000, "unreadable run.json (nested too deeply)"),
        (b"", "unreadable run.json"),
    ],
)
def test_an_unreadable_run_json_is_one_line(clean_run, tmp_path, content, needle) -> None:
    run_dir = _run_copy(clean_run, tmp_path)
    (run_dir / "run.json").write_bytes(content)
    assert_one_line_error(morphcomp("evaluate", str(run_dir)), needle)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"", "not a readable zip"),
        (b"PK\x03\x04 truncated", "not a readable zip"),
        (None, "no policy.pth in the zip"),
    ],
)
def test_a_corrupt_or_empty_policy_zip_is_one_line(clean_run, tmp_path, content, needle) -> None:
    run_dir = _run_copy(clean_run, tmp_path)
    zip_path = run_dir / "policy_best.zip"
    if content is None:
        with zipfile.ZipFile(zip_path, "w") as archive:
            archive.writestr("data", "{}")
    else:
        zip_path.write_bytes(content)
    assert_one_line_error(morphcomp("evaluate", str(run_dir)), needle)


def test_weights_of_another_architecture_are_one_line(clean_run, tmp_path) -> None:
    run_dir = _run_copy(clean_run, tmp_path)
    replace_sb3_weights(run_dir / "policy_best.zip", {"action_net.weight": torch.zeros(2, 2)})
    assert_one_line_error(morphcomp("evaluate", str(run_dir)), "do not fit a ppo policy")


def test_load_policy_returns_the_trained_weights(clean_run) -> None:
    study, run_key, _ = clean_run
    run_dir = study / "runs" / run_key
    policy = load_policy(run_dir, load_run(run_dir), "final")
    trusted = PPO.load(run_dir / "policy_final.zip", device="cpu")  # our own file: safe to unpickle
    mine, theirs = policy.state_dict(), trusted.policy.state_dict()
    assert mine.keys() == theirs.keys()
    assert all(torch.equal(mine[key], theirs[key]) for key in mine)


# --- fuzzing: whatever a run folder holds, loading it succeeds or is one MorphcompError line ----------

_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5)
    ),
    max_leaves=20,
)
_FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _load_everything(run_dir: Path) -> None:
    """What evaluate does before the first step: run.json, the policy, the environment."""
    try:
        run = load_run(run_dir)
        load_policy(run_dir, run, "best")
        run_env(run).close()
    except MorphcompError as err:
        assert "\n" not in str(err) and str(err)


@contextmanager
def _fuzz_copy(clean_run) -> Iterator[Path]:
    study, run_key, _ = clean_run
    with tempfile.TemporaryDirectory() as scratch:
        run_dir = Path(scratch) / "run"
        shutil.copytree(study / "runs" / run_key, run_dir)
        yield run_dir


@_FUZZ
@given(data=st.binary(max_size=4000))
def test_fuzz_run_json_bytes(clean_run, data) -> None:
    with _fuzz_copy(clean_run) as run_dir:
        (run_dir / "run.json").write_bytes(data)
        _load_everything(run_dir)


@_FUZZ
@given(key=st.sampled_from(["task", "algo", "body", "eval_seed", "settings", "hidden", "obs_dim", "act_dim",
                            "backend", "sim_padding"]), value=_JSON)  # fmt: skip
def test_fuzz_one_run_json_field(clean_run, key, value) -> None:
    with _fuzz_copy(clean_run) as run_dir:
        _edit_run_json(run_dir, **{key: value})
        _load_everything(run_dir)


@_FUZZ
@given(document=_JSON)
def test_fuzz_run_json_structure(clean_run, document) -> None:
    with _fuzz_copy(clean_run) as run_dir:
        (run_dir / "run.json").write_text(json.dumps(document))
        _load_everything(run_dir)


@_FUZZ
@given(data=st.binary(max_size=4000), as_entry=st.booleans())
def test_fuzz_policy_zip(clean_run, data, as_entry) -> None:
    with _fuzz_copy(clean_run) as run_dir:
        zip_path = run_dir / "policy_best.zip"
        if as_entry:  # a well-formed zip whose policy.pth is random
            replace_entry = {"policy.pth": data}
            with zipfile.ZipFile(zip_path) as archive:
                entries = {name: archive.read(name) for name in archive.namelist()} | replace_entry
            with zipfile.ZipFile(zip_path, "w") as archive:
                for name, content in entries.items():
                    archive.writestr(name, content)
        else:
            zip_path.write_bytes(data)
        _load_everything(run_dir)


@_FUZZ
@given(data=st.binary(max_size=4000))
def test_fuzz_portable_policy_file(tmp_path, data) -> None:
    path = tmp_path / "policy_best.npz"
    path.write_bytes(data)
    try:
        PortablePolicy.load(path)
    except MorphcompError as err:
        assert "\n" not in str(err) and str(err)
