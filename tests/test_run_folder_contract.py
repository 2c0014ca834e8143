"""Run folders keep their files and values across refactors of the training code.

``tests/data/golden_*.json`` were recorded from these same two runs by the code before the
training-contract refactor (commit 36f2e8a), with ``python -m tests.test_run_folder_contract``.
Each holds a run folder's run.json (less clocks and package versions), the SHA-256 of every
policy weight, its evaluation and episode tables and its file names. A change that moves any of
them, by a bit, fails here; re-record only for a change meant to alter what training computes.

The bits also depend on the machine, so there is one set per kind of machine
(``tests.run_folders.GOLDEN_MACHINES``). For a new kind, record its set with the code of commit
276cd17 (a ``git worktree`` of it, run with ``PYTHONPATH=<worktree>/src:<worktree>``, writes
``<worktree>/tests/data``), check that the current code matches it, and add it with its machine.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd
import pytest

from morphcomp.bodies.body import Body
from morphcomp.training import train
from morphcomp.training.fast import train_fast
from morphcomp.training.run_folder import PORTABLE_POLICY_FILES, BatchRun
from tests.run_folders import (
    assert_matches_golden,
    assert_portable_copies,
    golden_fingerprint,
    golden_path,
    machine_class,
)

pytestmark = pytest.mark.slow


def _train_evogym(out_dir: Path) -> Path:
    train(body=Body.from_text("333/343"), task="Walker-v0", out_dir=out_dir, preset="sane", timesteps=128,
          progress=False)  # fmt: skip
    return out_dir


def _train_fast(out_dir: Path) -> Path:
    train_fast(runs=[BatchRun(body=Body.from_text("34"), seed=0, out_dir=out_dir)], task="Walker-v0",
               preset="sane", hidden=(8, 8), timesteps=256, overrides={"eval_interval": 128}, progress=False)  # fmt: skip
    return out_dir


def test_an_evogym_run_folder_is_what_it_was_and_gains_portable_policies(tmp_path) -> None:
    run_dir = _train_evogym(tmp_path / "run")
    assert_portable_copies(run_dir)  # checked before the golden, which skips on a machine unlike its own
    assert_matches_golden(run_dir, "golden_evogym_run", new_files=tuple(PORTABLE_POLICY_FILES.values()))


def test_a_fast_run_folder_is_what_it_was_and_gains_a_training_log(tmp_path) -> None:
    run_dir = _train_fast(tmp_path / "run")
    assert_matches_golden(run_dir, "golden_fast_run", new_files=("progress.csv",))
    # One row per update (2 rollouts of 128 steps), in the columns SB3's progress.csv has; the
    # values themselves are compared with SB3's logger in tests/test_ppo_jax.py.
    log = pd.read_csv(run_dir / "progress.csv")
    assert list(log["time/total_timesteps"]) == [128, 256]
    assert list(log["train/n_updates"]) == [4, 8]  # n_epochs per update, as SB3 counts
    sb3_columns = {"train/policy_gradient_loss", "train/value_loss", "train/entropy_loss", "train/approx_kl",
                   "train/clip_fraction", "train/explained_variance", "train/std", "time/fps"}  # fmt: skip
    assert sb3_columns <= set(log.columns)
    assert log[sorted(sb3_columns - {"time/fps"})].notna().all().all()
    assert ((log["train/clip_fraction"] >= 0) & (log["train/clip_fraction"] <= 1)).all()


def _record(root: Path) -> None:
    """Re-records this machine's set, for a change meant to alter what training computes."""
    for name, make in (("golden_evogym_run", _train_evogym), ("golden_fast_run", _train_fast)):
        path = golden_path(name)
        if path is None:
            sys.exit(
                f"this machine ({machine_class()}) is not in tests.run_folders.GOLDEN_MACHINES: add it first"
            )
        fingerprint = golden_fingerprint(make(root / name))
        path.write_text(json.dumps(fingerprint, indent=1, sort_keys=True) + "\n")
        print(f"recorded {path}", file=sys.stderr)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as scratch:
        _record(Path(scratch))
