"""Tampering with run folders as an attacker or a careless hand would, a one-run report, and a fast
run folder copied from a real SB3 run.

An SB3 zip holds ``data`` (JSON whose ``:serialized:`` values are base64 cloudpickles) and
``policy.pth`` (the policy's ``state_dict``, a torch zip). :func:`plant_pickle_payload` puts a pickle
that runs a shell command into both places, the issue's exploit and its variant inside the weights.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import shutil
import zipfile
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from morphcomp.bodies.metrics import METRIC_NAMES, compute_metrics
from morphcomp.dataset.validated import prepare_dataset
from morphcomp.report.inputs import ReportInputs


class _RunsShell:
    """Unpickling this runs ``touch <marker>``: the payload of a malicious policy file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.system, (f"touch {self.marker}",)


def _rewrite_zip(path: Path, replacements: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries.update(replacements)
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def plant_pickle_payload(zip_path: Path, marker: Path, *, in_weights: bool = False) -> None:
    """Makes loading ``zip_path`` the SB3 way run ``touch marker``.

    By default the payload goes into ``data['ep_success_buffer'][':serialized:']``, which SB3's
    ``load`` unpickles; with ``in_weights`` it is pickled into ``policy.pth`` beside the weights.
    """
    with zipfile.ZipFile(zip_path) as archive:
        data = json.loads(archive.read("data"))
        weights = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
    if in_weights:
        weights["payload"] = _RunsShell(marker)
        buffer = io.BytesIO()
        torch.save(weights, buffer)
        _rewrite_zip(zip_path, {"policy.pth": buffer.getvalue()})
        return
    payload = base64.b64encode(pickle.dumps(_RunsShell(marker))).decode()
    data["ep_success_buffer"] = {":type:": "<class 'collections.deque'>", ":serialized:": payload}
    _rewrite_zip(zip_path, {"data": json.dumps(data).encode()})


def replace_sb3_weights(zip_path: Path, state_dict: dict[str, torch.Tensor]) -> None:
    """Writes ``state_dict`` as the zip's ``policy.pth``, leaving its other entries as they are."""
    buffer = io.BytesIO()
    torch.save(state_dict, buffer)
    _rewrite_zip(zip_path, {"policy.pth": buffer.getvalue()})


def one_run_report_inputs(result: Any, *, run_key: str, study_dir: Path) -> ReportInputs:
    """Report inputs of a dataset holding the one run ``result`` (a RunResult) of ``study_dir``."""
    from morphcomp.bodies.body import Body

    metrics = compute_metrics(Body.from_text(result.body_text))
    row = {
        "run_key": run_key,
        "task": result.task,
        "controller": result.controller,
        "seed": result.seed,
        "body_key": result.body_key,
        "body": result.body_text,
        **{f"{name}_norm": metrics.normalized[name] for name in METRIC_NAMES},
        "composite": metrics.composite,
        "obs_dim": result.obs_dim,
        "act_dim": result.act_dim,
        "flops": result.flops,
        "log2_flops": result.log2_flops,
        "fitness": result.fitness,
    }
    curves = pd.DataFrame(
        [
            {
                "run_key": run_key,
                "task": result.task,
                "controller": result.controller,
                "timestep": t,
                "mean_return": r,
            }
            for t, r in result.evals
        ]
    )
    return ReportInputs(
        dataset=prepare_dataset(pd.DataFrame([row]), source="run"),
        title="one run",
        curves=curves,
        study_dir=study_dir,
    )


# What differs between two runs of the same seeded training: clocks, and where the folder is.
_UNREPRODUCIBLE = {"wall_time_s", "train_time_s", "env_steps_per_s", "started_at", "finished_at", "run_dir"}


def run_folder_fingerprint(run_dir: Path) -> dict[str, Any]:
    """Everything a run folder holds that a resumed study must reproduce bit for bit: run.json (less
    clocks and its own path), every policy's weights, the evaluation and episode tables."""
    import numpy as np

    run_dir = Path(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    fingerprint: dict[str, Any] = {"run.json": {k: v for k, v in run.items() if k not in _UNREPRODUCIBLE}}
    for path in sorted(run_dir.glob("policy_*.zip")):
        with zipfile.ZipFile(path) as archive:
            weights = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
        fingerprint[path.name] = {key: value.numpy().tobytes() for key, value in weights.items()}
    for path in sorted(run_dir.glob("policy_*.npz")):
        with np.load(path, allow_pickle=False) as arrays:
            fingerprint[path.name] = {key: arrays[key].tobytes() for key in arrays.files}
    for name in ("evals.csv", "train_episodes.csv", "body.json"):
        fingerprint[name] = (run_dir / name).read_text()
    return fingerprint


def study_fingerprints(study_dir: Path) -> dict[str, dict[str, Any]]:
    """:func:`run_folder_fingerprint` of every run folder of a study, by run key."""
    return {path.name: run_folder_fingerprint(path) for path in sorted((Path(study_dir) / "runs").iterdir())}


GOLDEN_DIR = Path(__file__).parent / "data"
GOLDEN_MACHINES: tuple[tuple[str, dict[str, str]], ...] = (
    # Recorded on 2026-12-16 on the 2-core Intel Xeon (AVX-512); its BLAS kernel was not noted.
    ("", {"vendor": "GenuineIntel"}),
    # Recorded on 2026-12-21 on the 2-core AMD EPYC, by the same commit's code (276cd17): the
    # current code gave these same bits there, so the refactor's contract holds on both machines.
    (".amd-haswell", {"vendor": "AuthenticAMD", "blas": "Haswell", "torch": "AVX512"}),
)
"""The machines the golden run folders were recorded on: a file's suffix, and what the machine must
match. Training's last bits depend on the machine (SB3's weights on torch's CPU kernels, an
evaluation's return on OpenBLAS's, which ``OPENBLAS_CORETYPE`` picks), so each has its own."""


def machine_class() -> dict[str, str]:
    """The CPU vendor, the OpenBLAS kernel numpy runs and torch's CPU capability."""
    import re

    import threadpoolctl

    vendor = re.search(r"^vendor_id\s*:\s*(\S+)", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
    blas = [
        info.get("architecture", "") for info in threadpoolctl.threadpool_info() if info["user_api"] == "blas"
    ]
    return {
        "vendor": vendor.group(1) if vendor else "unknown",
        "blas": blas[0] if blas else "unknown",
        "torch": torch.backends.cpu.get_cpu_capability(),
    }


def golden_path(name: str) -> Path | None:
    """``tests/data/<name><suffix>.json`` for this machine, or None where none was recorded on one like it."""
    machine = machine_class()
    for suffix, recorded_on in GOLDEN_MACHINES:
        if recorded_on.items() <= machine.items():
            return GOLDEN_DIR / f"{name}{suffix}.json"
    return None


def golden_fingerprint(run_dir: Path) -> dict[str, Any]:
    """:func:`run_folder_fingerprint` as JSON-able text (weights as SHA-256), less package versions,
    plus the folder's file names: what a refactor of the training code must leave unchanged."""
    import hashlib

    fingerprint = run_folder_fingerprint(run_dir)
    fingerprint["run.json"].pop("versions")
    for name, value in fingerprint.items():
        if name.startswith("policy_"):
            fingerprint[name] = {key: hashlib.sha256(data).hexdigest() for key, data in value.items()}
    fingerprint["files"] = sorted(p.name for p in Path(run_dir).iterdir())
    return json.loads(json.dumps(fingerprint))  # tuples as lists, as the stored file has them


def assert_matches_golden(run_dir: Path, name: str, *, new_files: tuple[str, ...] = ()) -> None:
    """The run folder equals the one recorded in ``tests/data/<name>.json`` before the training
    code's refactor (clocks and package versions aside); ``new_files`` may have appeared since. On
    a machine unlike every one in :data:`GOLDEN_MACHINES` the test skips, saying how to record one."""
    import pytest

    path = golden_path(name)
    if path is None:
        pytest.skip(f"no golden run folder recorded on a machine like this one ({machine_class()}): "
                    "see tests/test_run_folder_contract.py")  # fmt: skip
    expected = json.loads(path.read_text())
    actual = golden_fingerprint(run_dir)
    actual["files"] = [f for f in actual["files"] if f not in new_files]
    for new_file in new_files:  # a new policy file also adds its weights' fingerprint
        actual.pop(new_file, None)
    _check_heldout_fields(actual["run.json"])
    assert actual == expected


def _check_heldout_fields(run: dict[str, Any]) -> None:
    """Checks, and removes, the run.json fields the golden folders predate: the held-out fitness.

    Both golden runs are Walker-v0, which is deterministic, so the one held-out episode replays the
    best evaluation's exactly and the fitness (held-out) equals the best evaluation return, as the
    golden's ``fitness`` recorded it.
    """
    settings = run["settings"]
    assert (run.pop("fitness_protocol"), settings.pop("fitness_protocol")) == ("held-out", "held-out")
    assert settings.pop("heldout_episodes") == 1
    assert run.pop("heldout_seed") == run["seed"] + 2_000_000
    assert run.pop("heldout_returns") == [run["fitness"]]
    assert run.pop("best_eval_return") == run["fitness"]


def sb3_run_with_fast_copy(
    root: Path, *, body: str, task: str, overrides: dict[str, Any] | None = None
) -> tuple[Any, Path, Path]:
    """A real 256-step SB3 run (preset ``sane``, 2×16) in ``root/sb3``, and ``root/fast`` holding its
    best and final policies' portable copies (checked by :func:`assert_portable_copies`), the way a
    fast-backend run keeps them.

    ``root/fast`` has no run.json yet: what fitness it records is the caller's to measure. Returns the
    SB3 run's RunResult and the two folders.
    """
    from morphcomp.bodies.body import Body
    from morphcomp.training import train
    from morphcomp.training.run_folder import PORTABLE_POLICY_FILES, load_run

    sb3, fast = root / "sb3", root / "fast"
    result = train(
        body=Body.from_text(body), task=task, out_dir=sb3, preset="sane", hidden=(16, 16), timesteps=256,
        overrides=overrides, progress=False,
    )  # fmt: skip
    assert load_run(sb3)["settings"]["rescale_actions"]  # the sane preset
    assert_portable_copies(sb3)
    fast.mkdir()
    for name in PORTABLE_POLICY_FILES.values():
        shutil.copyfile(sb3 / name, fast / name)
    return result, sb3, fast


def assert_portable_copies(run_dir: Path) -> None:
    """Each SB3 policy of a run folder has its portable copy beside it (``policy_*.npz``), written at
    training time: the zip's actor, every weight the same number."""
    from morphcomp.evaluation.replay import load_policy
    from morphcomp.training.portable import PortablePolicy
    from morphcomp.training.run_folder import PORTABLE_POLICY_FILES, load_run

    run = load_run(run_dir)
    for which, name in PORTABLE_POLICY_FILES.items():
        rescale = run["settings"]["rescale_actions"]
        expected = PortablePolicy.from_sb3(load_policy(run_dir, run, which), rescale_actions=rescale)
        written = PortablePolicy.load(Path(run_dir) / name)
        assert (written.output, written.rescale_actions, written.activation) == (
            expected.output,
            expected.rescale_actions,
            expected.activation,
        )
        assert [a.tobytes() for a in _weights(written)] == [a.tobytes() for a in _weights(expected)]


def _weights(policy: Any) -> list[Any]:
    return [*policy.kernels, *policy.biases, *(() if policy.log_std is None else (policy.log_std,))]


def episode_by_hand(
    policy: Any, seed: int, simulator: str, *, task: str, body: str
) -> tuple[float, list[Any]]:
    """One episode of ``policy`` (a PortablePolicy) by hand, apart from morphcomp's evaluation code:
    the simulator's own env, RescaleAction, the actor's mean clipped to [-1, 1], every reward summed.
    Returns the return and the observations."""
    import gymnasium as gym
    import numpy as np

    from morphcomp.bodies.body import Body
    from morphcomp.tasks import make_env

    grid = Body.from_text(body)
    if simulator == "evogym":
        inner = make_env(task, grid, seed=seed)
    else:
        import morphcomp.sim  # noqa: F401  (registers the morphcomp/<task> ids)

        inner = gym.make(f"morphcomp/{task}", body=grid.grid)
    env = gym.wrappers.RescaleAction(inner, -1.0, 1.0)
    try:
        obs, _ = env.reset(seed=seed)
        total, observations = 0.0, [obs]
        while True:
            action = np.clip(policy.mean_action(obs), -1.0, 1.0)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            observations.append(obs)
            if terminated or truncated:
                return total, observations
    finally:
        env.close()
