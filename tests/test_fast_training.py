"""The fast backend end to end: a batch of runs trained at once, their folders, exact
re-evaluation, the evaluation schedule of the SB3 path, the CLI and a fast study."""

from __future__ import annotations

import json
import re
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.replay import evaluate_run
from morphcomp.sim.env import BatchedTask
from morphcomp.studies.driver import run_study, study_status
from morphcomp.studies.spec import SpecError, StudySpec
from morphcomp.training import train
from morphcomp.training.fast import train_fast
from morphcomp.training.fast_evaluation import portable_policy
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.ppo_jax import PPOConfig, make_train
from morphcomp.training.run_folder import BatchRun
from morphcomp.training.spec import env_dims, flops
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.run_folders import run_folder_fingerprint
from tests.study_workers import crash_for_width_8

BODIES = ("333/343", "34", "40404/43434")
# 4 rollouts of 128 steps; an interval that is not a multiple of them: evaluations at 256 and 512
BUDGET = {"timesteps": 512, "overrides": {"eval_interval": 200}}


@pytest.fixture(scope="module")
def batch(tmp_path_factory) -> list:
    root = tmp_path_factory.mktemp("fast")
    runs = [BatchRun(body=Body.from_text(BODIES[0]), seed=s, out_dir=root / f"a{s}") for s in (0, 1)]
    runs += [
        BatchRun(body=Body.from_text(text), seed=0, out_dir=root / f"b{i}")
        for i, text in enumerate(BODIES[1:])
    ]
    return train_fast(runs=runs, task="Walker-v0", preset="sane", hidden=(8, 8), progress=False, **BUDGET)


def test_each_run_of_a_batch_writes_a_complete_run_folder(batch) -> None:
    for result in batch:
        folder = Path(result.run_dir)
        names = {p.name for p in folder.iterdir()}
        assert {"run.json", "policy_best.npz", "policy_final.npz", "evals.csv", "body.json"} <= names
        run = json.loads((folder / "run.json").read_text())
        assert (run["backend"], run["status"], run["algo"], run["hidden"]) == ("fast", "done", "ppo", [8, 8])
        body = Body.from_json(run["body"])
        assert (run["obs_dim"], run["act_dim"]) == env_dims("Walker-v0", body)  # real EvoGym's
        policy = PortablePolicy.load(folder / "policy_best.npz")
        assert (policy.obs_dim, policy.act_dim, policy.hidden) == (run["obs_dim"], run["act_dim"], (8, 8))
        assert run["flops"] == policy.flops == flops(run["obs_dim"], run["act_dim"], (8, 8))
        assert run["fitness"] == max(r for _, r in run["evals"])
        assert run["timesteps"] == 512 and run["sim_padding"]["points"] >= (run["obs_dim"] - 2) // 2


def test_training_moves_every_layer_of_every_run_from_its_initial_weights(batch) -> None:
    # Different seeds differ before any training, so the test below holds for untrained weights too;
    # this one would not. Initial weights are drawn at a body's true sizes, whatever the padding.
    bodies = [Body.from_text(text) for text in BODIES]
    sim = BatchedTask.build("Walker-v0", [body.grid for body in bodies])
    body_index = np.array([BODIES.index(result.body_text) for result in batch])
    initial = make_train(PPOConfig(hidden=(8, 8)), sim, body_index).initial_params(
        np.array([result.seed for result in batch])
    )
    for lane, result in enumerate(batch):
        before = portable_policy(initial, lane, obs_dim=result.obs_dim, act_dim=result.act_dim, rescale=True)
        after = PortablePolicy.load(Path(result.run_dir) / "policy_final.npz")
        for old, new in zip(
            (*before.kernels, *before.biases, before.log_std),
            (*after.kernels, *after.biases, after.log_std),
            strict=True,
        ):
            assert np.max(np.abs(new - old)) > 1e-3  # measured: 3e-3 to 1e-2


def test_seeds_give_different_controllers_of_the_same_body(batch) -> None:
    first, second = (PortablePolicy.load(Path(r.run_dir) / "policy_final.npz") for r in batch[:2])
    assert not np.array_equal(first.kernels[0], second.kernels[0])


def test_a_fast_run_reevaluates_to_its_fitness_exactly_and_transfers_to_evogym(batch) -> None:
    for result in batch:
        assert evaluate_run(Path(result.run_dir)) == [result.fitness]
        assert evaluate_run(Path(result.run_dir), which="final") == [result.final_return]
    # A controller trained 512 steps barely moves its body: a slow, non-chaotic gait, on which the
    # two simulators agree to ~1e-13 m (see tests/test_evaluation.py for the tolerance's reasoning).
    transferred = evaluate_run(Path(batch[0].run_dir), simulator="evogym")[0]
    assert abs(transferred - batch[0].fitness) <= 1e-9


def test_lanes_evaluated_side_by_side_give_the_bits_of_lanes_evaluated_one_by_one(batch, tmp_path) -> None:
    # The fixture evaluates its lanes in a thread per core (eval_workers=None); here one thread.
    runs = [
        BatchRun(body=Body.from_text(r.body_text), seed=r.seed, out_dir=tmp_path / str(i))
        for i, r in enumerate(batch)
    ]
    one_by_one = train_fast(
        runs=runs, task="Walker-v0", preset="sane", hidden=(8, 8), progress=False, eval_workers=1, **BUDGET
    )
    for threaded, serial in zip(batch, one_by_one, strict=True):
        assert run_folder_fingerprint(Path(threaded.run_dir)) == run_folder_fingerprint(Path(serial.run_dir))


def test_the_evaluation_schedule_is_the_sb3_paths(batch, tmp_path) -> None:
    sb3 = train(
        body=Body.from_text(BODIES[0]), task="Walker-v0", out_dir=tmp_path / "sb3", preset="sane",
        hidden=(8, 8), progress=False, **BUDGET,
    )  # fmt: skip
    assert [t for t, _ in batch[0].evals] == [t for t, _ in sb3.evals] == [256, 512]


def test_bad_batches_are_refused_before_training(tmp_path) -> None:
    body = Body.from_text("34")
    one = [BatchRun(body=body, seed=0, out_dir=tmp_path / "x")]
    with pytest.raises(MorphcompError, match="PPO only"):
        train_fast(runs=one, task="Walker-v0", algo="sac", hidden=(8,), progress=False)
    with pytest.raises(MorphcompError, match="has no task"):
        train_fast(runs=one, task="Climber-v0", hidden=(8,), progress=False)
    with pytest.raises(MorphcompError, match="same folder"):
        train_fast(runs=one * 2, task="Walker-v0", hidden=(8,), progress=False)
    with pytest.raises(MorphcompError, match="eval_workers must be a positive integer"):
        train_fast(runs=one, task="Walker-v0", hidden=(8,), progress=False, eval_workers=0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "f").write_text("x")
    with pytest.raises(MorphcompError, match="not empty"):
        train_fast(
            runs=[BatchRun(body=body, seed=0, out_dir=tmp_path / "full")], task="Walker-v0", hidden=(8,)
        )
    assert not (tmp_path / "x").exists()


def test_train_backend_fast_from_the_command_line(tmp_path) -> None:
    out = tmp_path / "run"
    result = morphcomp(
        "train", "--task", "Walker-v0", "--body", "34", "--out", str(out), "--backend", "fast",
        "--preset", "sane", "--hidden", "8", "--timesteps", "128", "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "(fast backend)" in result.stdout.splitlines()[0]
    evaluated = morphcomp("evaluate", str(out), "--json")
    assert json.loads(evaluated.stdout)["equals_run_json"] is True
    refused = morphcomp(
        "train", "--task", "Walker-v0", "--body", "34", "--out", str(tmp_path / "y"), "--n-envs", "2"
    )
    assert_one_line_error(refused, "--n-envs")


FAST_SPEC = """
name = "tiny-fast"
tasks = ["Walker-v0"]
controllers = [[8], [16]]
preset = "sane"
algo = "{algo}"
backend = "fast"
timesteps = 128
seeds = [0, 1]

[bodies]
source = "folder"
path = "bodies"

[executor]
max_attempts = {max_attempts}
"""


def _fast_spec(root: Path, max_attempts: int = 2, algo: str = "ppo") -> StudySpec:
    (root / "bodies").mkdir(parents=True, exist_ok=True)
    Body.from_text("333/303").save(root / "bodies" / "a.json")
    Body.from_text("34").save(root / "bodies" / "b.json")
    path = root / "spec.toml"
    path.write_text(FAST_SPEC.format(max_attempts=max_attempts, algo=algo))
    return StudySpec.load(path)


def test_a_fast_study_trains_batches_and_a_dead_batch_fails_each_of_its_runs(tmp_path) -> None:
    spec = _fast_spec(tmp_path, max_attempts=2)
    counts = run_study(spec, "", tmp_path / "study", progress=False, worker=crash_for_width_8)
    assert counts == {"pending": 0, "running": 0, "done": 4, "failed": 4}
    with sqlite3.connect(tmp_path / "study" / "study.sqlite") as conn:
        failed = conn.execute(
            "SELECT controller, attempts, error FROM runs WHERE status = 'failed'"
        ).fetchall()
    assert failed == [("8", 2, "worker died from signal SIGKILL")] * 4
    runs = sorted((tmp_path / "study" / "runs").iterdir())
    assert len(runs) == 4  # 2 bodies x 2 seeds of the 16-wide batch
    for folder in runs:
        run = json.loads((folder / "run.json").read_text())
        assert (run["backend"], run["hidden"]) == ("fast", [16])
        assert evaluate_run(folder) == [run["fitness"]]
    # The spec text was not stored ("" above), so status assumes the default 3 attempts: the
    # 8-wide runs (2 attempts) may start once more, as one batch, which takes one batch's time.
    status = study_status(tmp_path / "study")
    assert status.workers == 1 and status.eta_s == pytest.approx(status.mean_run_s)
    assert status.batched and status.remaining_batches == 1
    printed = morphcomp("study", "status", str(tmp_path / "study")).stdout
    assert re.search(
        r"^mean batch \d+m \d\ds \(its runs train together\); ETA \d+m \d\ds for the remaining 1 batch at 1 worker$",
        printed,
        re.MULTILINE,
    ), printed


def test_a_fast_spec_is_checked_against_what_the_fast_backend_can_do(tmp_path) -> None:
    with pytest.raises(SpecError, match="PPO only"):
        _fast_spec(tmp_path, algo="sac")
    path = tmp_path / "spec.toml"
    path.write_text(path.read_text().replace('backend = "fast"', 'backend = "gpu"'))
    with pytest.raises(SpecError, match='"backend" must be one of'):
        StudySpec.load(path)
