"""Training on real EvoGym with real SB3: the paper preset on each task, best-checkpoint bookkeeping,
determinism, failures and bad input, SAC/TD3/DDPG, and the train/evaluate commands."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import evogym.envs  # noqa: F401  (registers the EvoGym ids)
import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation import evaluate_run
from morphcomp.evaluation.replay import load_policy
from morphcomp.tasks import EvoGymTaskWrapper, has_random_goals
from morphcomp.training import RunResult, flops, train
from morphcomp.training.presets import GOAL_TASK_EPISODES
from morphcomp.training.run_folder import load_run
from morphcomp.training.spec import actor_network
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.run_folders import assert_portable_copies, replace_sb3_weights

# The paper's table (EvoGym's v2 PPO defaults), gae_lambda being EvoGym's and SB3's default.
PAPER_PPO = {
    "learning_rate": 2.5e-4,
    "n_steps": 128,
    "batch_size": 4,
    "n_epochs": 4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "clip_range": 0.1,
    "max_grad_norm": 0.5,
}
# One body per task, so the acceptance runs also cover several bodies.
ACCEPTANCE = {
    "Walker-v0": "33333/30303/30303",
    "BidirectionalWalker-v0": "3434/1243",
    "ObstacleTraverser-v1": "444/303",
}
OUTPUTS = {
    "run.json",
    "body.json",
    "evals.csv",
    "train_episodes.csv",
    "learning_curve.png",
    "policy_best.zip",
    "policy_final.zip",
    "policy_best.npz",
    "policy_final.npz",
    "progress.csv",
}
# Measured at most 2.5e-9 on these short runs (AMD EPYC with AVX-512): float64 NumPy against float32 torch.
PORTABLE_RETURN_GAP = 1e-6


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory) -> dict[str, tuple[Path, RunResult]]:
    """A 5,000-step paper-preset PPO run on each task (the acceptance criterion)."""
    root = tmp_path_factory.mktemp("paper")
    runs = {}
    for task, text in ACCEPTANCE.items():
        out = root / task
        runs[task] = (
            out,
            train(body=Body.from_text(text), task=task, out_dir=out, timesteps=5000, progress=False),
        )
    return runs


def _raw_dims(task: str, text: str) -> tuple[int, int]:
    env = gym.make(task, body=Body.from_text(text).grid.astype(float))
    dims = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    return dims


@pytest.mark.parametrize("task", ACCEPTANCE)
def test_paper_run_completes_and_writes_every_output(paper_runs, task) -> None:
    out, result = paper_runs[task]
    assert {p.name for p in out.iterdir()} == OUTPUTS
    assert not list(out.parent.glob(f".{task}.*")), "temporary folder left behind"
    run = json.loads((out / "run.json").read_text())
    assert run == json.loads(json.dumps(result.to_json()))
    assert RunResult.from_json(run) == result
    assert (run["status"], run["error"], run["task"], run["algo"], run["preset"]) == (
        "done",
        None,
        task,
        "ppo",
        "paper",
    )
    assert run["hyperparameters"] == PAPER_PPO
    # Held-out fitness: 10 goal sequences to select by and 10 others to measure on where the task
    # draws goals, one episode each on a deterministic task (docs/controllers.md).
    episodes = GOAL_TASK_EPISODES if has_random_goals(task) else 1
    assert run["settings"]["eval_interval"] == 100_000 and run["settings"]["eval_episodes"] == episodes
    assert run["settings"]["heldout_episodes"] == episodes == len(run["heldout_returns"])
    assert run["settings"]["rescale_actions"] is False
    # PPO collects whole rollouts of 128 steps: ceil(5000 / 128) = 40 rollouts.
    assert (run["timesteps_requested"], run["timesteps"]) == (5000, 5120)
    # Shorter than the evaluation interval, so the one evaluation is made at the end.
    assert len(run["evals"]) == 1 and run["evals"][0][0] == 5120
    assert run["best_eval_return"] == run["final_return"] == run["evals"][0][1]
    assert run["fitness"] == sum(run["heldout_returns"]) / len(run["heldout_returns"])
    if not has_random_goals(task):  # every episode of a deterministic task is the same one
        assert run["fitness"] == run["best_eval_return"]
    assert run["best_timestep"] == 5120
    obs_dim, act_dim = _raw_dims(task, ACCEPTANCE[task])
    assert (run["obs_dim"], run["act_dim"]) == (obs_dim, act_dim)
    assert run["flops"] == 2 * (obs_dim * 256 + 256 * 256 + 256 * act_dim)
    assert run["log2_flops"] == math.log2(run["flops"])
    assert run["body"] == Body.from_text(ACCEPTANCE[task]).to_json() and run["body_text"] == ACCEPTANCE[task]
    assert run["controller"] == "256x256" and run["seed"] == 0
    assert set(run["versions"]) >= {"python", "evogym", "stable-baselines3", "torch", "gymnasium", "numpy"}
    assert 0 < run["train_time_s"] < run["wall_time_s"]
    assert run["env_steps_per_s"] == pytest.approx(run["timesteps"] / run["train_time_s"])
    assert run["unstable_count"] == 0 and run["eval_unstable_count"] == 0
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "evals.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [(int(r["timestep"]), float(r["mean_return"])) for r in rows] == [tuple(e) for e in run["evals"]]
    with open(out / "train_episodes.csv") as handle:
        episodes = list(csv.DictReader(handle))
    assert len(episodes) == run["train_episodes"] >= 5000 // 1000
    assert sum(int(e["length"]) for e in episodes) <= run["timesteps"]
    assert all(int(e["length"]) == gym.spec(task).max_episode_steps for e in episodes)


@pytest.mark.parametrize("task", ACCEPTANCE)
def test_paper_run_fitness_equals_a_reevaluation_of_the_best_policy(paper_runs, task) -> None:
    out, result = paper_runs[task]
    # Each played on the episodes it was measured on: the fitness on the held-out ones.
    assert evaluate_run(out, which="best") == result.heldout_returns
    final = evaluate_run(out, which="final")
    assert sum(final) / len(final) == result.final_return
    _assert_the_portable_copy_plays_what_sb3_played(out, result)


def _assert_the_portable_copy_plays_what_sb3_played(out: Path, result: RunResult) -> None:
    """The run's portable actor holds the zip's weights, and replaying it (float64 NumPy, not float32
    torch) gives the fitness within :data:`PORTABLE_RETURN_GAP`."""
    assert_portable_copies(out)
    portable = evaluate_run(out, which="best", portable=True)
    gap = abs(sum(portable) / len(portable) - result.fitness)
    assert gap <= PORTABLE_RETURN_GAP


@pytest.mark.parametrize("task", ACCEPTANCE)
def test_flops_match_flop_counter_mode_on_the_trained_actor(paper_runs, task) -> None:
    out, result = paper_runs[task]
    model = _policy(out, "best")
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model._predict(torch.zeros(1, result.obs_dim), deterministic=True)
    assert counter.get_total_flops() == result.flops == flops(result.obs_dim, result.act_dim, (256, 256))
    # The saved actor has exactly the hidden sizes of the run.
    linears = [m for m in actor_network(model).modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [
        (result.obs_dim, 256),
        (256, 256),
        (256, result.act_dim),
    ]


def _policy(run_dir: Path, which: str):
    """A run's SB3 policy, loaded as evaluate loads it (no unpickling)."""
    return load_policy(run_dir, load_run(run_dir), which)


def _params(run_dir: Path, which: str = "final") -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in _policy(run_dir, which).parameters()]


def _short(tmp_path: Path, name: str, **kwargs) -> RunResult:
    kwargs.setdefault("body", Body.from_text("333/343"))
    kwargs.setdefault("task", "Walker-v0")
    kwargs.setdefault("preset", "sane")
    return train(out_dir=tmp_path / name, progress=False, **kwargs)


def test_best_policy_is_saved_at_the_best_of_several_evaluations(tmp_path, small_run) -> None:
    result = _short(tmp_path, "run", timesteps=512, overrides={"eval_interval": "128"})
    steps = [t for t, _ in result.evals]
    returns = [r for _, r in result.evals]
    # Every 128 steps, the last one on the final policy after learn() returns.
    assert steps == [128, 256, 384, 512]
    # The evaluation at 128 sees the policy after the first rollout's update, which is the final
    # policy of a 128-step run with the same seed (small_run); SB3 calls _on_step before that update.
    assert returns[0] == json.loads((small_run / "run.json").read_text())["final_return"]
    assert result.fitness == max(returns)
    assert result.best_timestep == steps[returns.index(max(returns))]
    assert result.final_return == returns[-1]
    out = tmp_path / "run"
    assert evaluate_run(out) == [result.fitness]
    assert evaluate_run(out, which="final") == [result.final_return]
    # Walker's physics does not depend on the reset seed: more episodes repeat the same return.
    assert evaluate_run(out, episodes=2) == [result.fitness] * 2


def test_same_seed_same_run_and_another_seed_differs(tmp_path) -> None:
    # BidirectionalWalker: its goals come from Python's random in EvoGym, seeded here. 1024 steps
    # complete one 1000-step training episode and give an evaluation mid-training (512) and at the end.
    # Two goal sequences per evaluation, not the task's ten, and a small network: what is tested is
    # that the seed decides every bit, which as few episodes show as many (and in a tenth of the time).
    common = {
        "task": "BidirectionalWalker-v0",
        "body": Body.from_text("3434/1243"),
        "timesteps": 1024,
        "hidden": (16, 16),
        "overrides": {"eval_interval": "512", "eval_episodes": "2", "heldout_episodes": "2"},
    }
    first, again = _short(tmp_path, "a", seed=5, **common), _short(tmp_path, "b", seed=5, **common)
    # Half as long: its final evaluation is at 512 too, after the same number of updates.
    other = _short(tmp_path, "c", seed=6, **{**common, "timesteps": 512})
    assert first.evals == again.evals and [t for t, _ in first.evals] == [512, 1024]
    assert first.train_episodes == again.train_episodes == 1
    for x, y in zip(_params(tmp_path / "a"), _params(tmp_path / "b"), strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(_params(tmp_path / "a", "best"), _params(tmp_path / "b", "best"), strict=True):
        np.testing.assert_array_equal(x, y)
    # Identical files with rows in them, not only their headers.
    for name, rows in (("evals.csv", 2), ("train_episodes.csv", 1)):
        text = (tmp_path / "a" / name).read_text()
        assert text == (tmp_path / "b" / name).read_text()
        assert len(text.splitlines()) == 1 + rows
    assert any(
        not np.array_equal(x, y)
        for x, y in zip(_params(tmp_path / "a"), _params(tmp_path / "c"), strict=True)
    )
    assert first.evals != other.evals
    assert first.evals[0][0] == other.evals[-1][0] == 512 and first.evals[0] != other.evals[-1]


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"task": "Walker-v9"}, "unknown task 'Walker-v9'"),
        ({"algo": "a2c"}, "unknown algorithm 'a2c'"),
        ({"preset": "fast"}, "unknown preset 'fast'"),
        ({"overrides": {"batch_sise": "32"}}, "unknown --set key 'batch_sise'"),
        ({"overrides": {"n_steps": "many"}}, "--set n_steps needs an integer"),
        ({"overrides": {"eval_interval": "0"}}, "eval_interval must be a whole number of at least 1"),
        ({"overrides": {"batch_size": "1"}}, "invalid ppo hyperparameters"),
        ({"overrides": {"use_sde": "true"}}, "--set use_sde=true (gSDE exploration) is not supported"),
        (
            {"algo": "sac", "overrides": {"use_sde": True}},
            "--set use_sde=True (gSDE exploration) is not supported",
        ),
        ({"hidden": (256, 0)}, "hidden sizes must be positive"),
        ({"timesteps": 0}, "timesteps must be a whole number of at least 1"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"seed": 2**32}, "seed must be a non-negative integer below 2**32"),
        ({"body": [[3, 0, 3]]}, "train needs a morphcomp Body"),
        ({"task": "ObstacleTraverser-v1", "body": Body.from_text("3" * 43)}, "cannot be placed"),
    ],
)
def test_bad_input_raises_before_anything_is_trained(tmp_path, kwargs, needle) -> None:
    with pytest.raises(MorphcompError) as err:
        _short(tmp_path, "run", **{"timesteps": 256, **kwargs})
    assert needle in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_run_folder_is_never_overwritten(tmp_path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text("{}")
    with pytest.raises(MorphcompError, match="already exists and is not empty"):
        _short(tmp_path, "run", timesteps=128)
    assert (tmp_path / "run" / "run.json").read_text() == "{}"


def test_a_nan_observation_fails_the_run_with_a_reason(tmp_path, monkeypatch) -> None:
    # EvoGym cannot be made to diverge on demand, so the real stack gets one corrupted observation
    # at the 300th step the simulator takes.
    real_step = EvoGymTaskWrapper.step
    calls = {"n": 0}

    def corrupting_step(self, action):
        obs, reward, terminated, truncated, info = real_step(self, action)
        calls["n"] += 1
        if calls["n"] == 300:
            obs = np.full_like(obs, np.nan)
        return obs, reward, terminated, truncated, info

    monkeypatch.setattr(EvoGymTaskWrapper, "step", corrupting_step)
    result = _short(tmp_path, "run", timesteps=512)
    assert result.status == "failed"
    assert "non-finite observation" in result.error and "timestep 299" in result.error
    assert result.fitness is None and result.final_return is None and result.evals == []
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["status"] == "failed" and run["error"] == result.error
    assert (tmp_path / "run" / "policy_final.zip").is_file()


def test_a_nan_observation_at_the_first_reset_fails_the_run_with_a_reason(tmp_path, monkeypatch) -> None:
    # SB3 resets the env before the callback's training start: closing the callback must still work.
    real_reset = EvoGymTaskWrapper.reset

    def corrupting_reset(self, **kwargs):
        obs, info = real_reset(self, **kwargs)
        return np.full_like(obs, np.nan), info

    monkeypatch.setattr(EvoGymTaskWrapper, "reset", corrupting_reset)
    result = _short(tmp_path, "run", timesteps=128)
    assert (result.status, result.timesteps, result.evals) == ("failed", 0, [])
    assert result.error == "non-finite observation after reset (at timestep 0)"
    assert json.loads((tmp_path / "run" / "run.json").read_text())["error"] == result.error


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_sac_td3_and_ddpg_train_and_reevaluate(tmp_path, algo) -> None:
    common = {"algo": algo, "preset": "paper", "hidden": (64, 64)}
    result = _short(tmp_path, algo, timesteps=300, overrides={"eval_interval": "150"}, **common)
    assert result.status == "done" and result.timesteps == 300
    assert [t for t, _ in result.evals] == [150, 300]
    if algo == "sac":  # TD3 and DDPG run the same off-policy loop; one of them keeps the test short.
        # The evaluation at 150 sees the policy after every update on the first 150 steps: that of a
        # 150-step run at its end (SB3 trains after each step's collection, learning_starts 100).
        shorter = _short(tmp_path, f"{algo}-150", timesteps=150, **common)
        assert result.evals[0] == (150, shorter.final_return)
    assert result.hyperparameters["buffer_size"] == 300  # capped at the run's length
    assert result.flops == 2 * (result.obs_dim * 64 + 64 * 64 + 64 * result.act_dim)
    assert result.flops_detailed == result.flops + (64 + 64 + result.act_dim) + (128 + result.act_dim)
    assert evaluate_run(tmp_path / algo) == [result.fitness]
    _assert_the_portable_copy_plays_what_sb3_played(tmp_path / algo, result)
    model = _policy(tmp_path / algo, "best")
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        actor_network(model)(torch.zeros(1, result.obs_dim))
    assert counter.get_total_flops() == result.flops


def test_train_and_evaluate_commands(tmp_path) -> None:
    out = tmp_path / "run"
    args = ["--task", "Walker-v0", "--body", "33/34", "--preset", "sane", "--timesteps", "256", "--seed", "3"]
    result = morphcomp("train", *args, "--out", str(out), "--set", "n_epochs=2", "--no-progress")
    assert result.returncode == 0, result.stderr
    run = json.loads((out / "run.json").read_text())
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith(f"done  Walker-v0 ppo/sane 256x256 seed 3: fitness {run['fitness']:.6g}")
    assert f"{run['flops']:,} FLOPs" in lines[1] and lines[2] == f"  wrote {out}"
    assert [t for t, _ in run["evals"]] == [256] and run["hyperparameters"]["n_epochs"] == 2
    evaluated = morphcomp("evaluate", str(out), "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    data = json.loads(evaluated.stdout)
    assert data["returns"] == [run["fitness"]] and data["fitness"] == run["fitness"]
    assert data["equals_run_json"] is True and data["portable"] is False
    portable = morphcomp("evaluate", str(out), "--portable", "--json")
    assert portable.returncode == 0, portable.stderr
    data = json.loads(portable.stdout)
    assert data["portable"] is True and abs(data["mean_return"] - run["fitness"]) <= PORTABLE_RETURN_GAP
    assert_one_line_error(morphcomp("evaluate", str(out), "--portable", "--energy"), "--portable is for")
    (out / "policy_best.npz").unlink()  # as in a run folder from before SB3 runs kept a portable copy
    assert_one_line_error(
        morphcomp("evaluate", str(out), "--portable"), "no portable best policy (policy_best.npz)"
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "batch_size"], "write KEY=VALUE"),
        (["--algo", "dqn"], "unknown algorithm 'dqn'"),
        (["--timesteps", "1.5"], "--timesteps needs a positive whole number"),
        (["--body", "303"], "body is disconnected"),
    ],
)
def test_train_command_bad_input_is_one_line(tmp_path, args, needle) -> None:
    base = {"--task": "Walker-v0", "--body": "33", "--out": str(tmp_path / "run"), "--timesteps": "128"}
    for flag, value in zip(args[::2], args[1::2], strict=True):
        base[flag] = value
    result = morphcomp("train", *[x for pair in base.items() for x in pair])
    assert_one_line_error(result, needle)
    assert not (tmp_path / "run").exists()


def test_evaluate_command_on_a_folder_that_is_no_run(tmp_path) -> None:
    assert_one_line_error(morphcomp("evaluate", str(tmp_path)), "not a run directory")


class SquareWave:
    """A scripted controller: two steps fully contracted, two fully expanded, repeated."""

    def __init__(self, n_actuators: int) -> None:
        self.n_actuators, self.calls = n_actuators, 0

    def predict(self, obs, deterministic: bool = True):
        action = np.full(self.n_actuators, 1.6 if (self.calls // 2) % 2 else 0.6)
        self.calls += 1
        return action, None


def test_an_evaluation_episode_counts_the_last_steps_reward_and_the_instability() -> None:
    from morphcomp.evaluation.replay import build_env
    from morphcomp.tasks import make_env
    from morphcomp.training.episodes import run_episode

    # This body and controller make EvoGym's simulator go unstable at step 449 (see test_tasks.py).
    body = Body.from_text("4/4/4/4/4")
    env = build_env("Walker-v0", body, seed=0, rescale_actions=False)
    episode = run_episode(SquareWave(body.n_actuators), env, seed=0)
    env.close()
    # The same actions straight through make_env, summing every reward by hand.
    raw = make_env("Walker-v0", body, seed=0)
    raw.reset(seed=0)
    controller, rewards = SquareWave(body.n_actuators), []
    while True:
        _, reward, terminated, truncated, _ = raw.step(controller.predict(None)[0])
        rewards.append(float(reward))
        if terminated or truncated:
            break
    raw.close()
    assert (episode.length, episode.unstable) == (450, True)
    assert episode.total_return == sum(rewards)
    # EvoGym's example drops the last step's reward, here the -3 instability penalty.
    assert rewards[-1] == pytest.approx(-3.0, abs=0.01)
    assert episode.total_return < sum(rewards[:-1]) - 2.9


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    """``morphcomp ARGS`` in this process (so a test can patch EvoGym), as (rc, stdout, stderr)."""
    from morphcomp.cli import main

    rc = main(list(args))
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _assert_one_line(rc: int, err: str, needle: str) -> None:
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and needle in lines[0], err


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("small") / "run"
    train(
        body=Body.from_text("333/343"),
        task="Walker-v0",
        out_dir=out,
        preset="sane",
        timesteps=128,
        progress=False,
    )
    return out


@pytest.mark.parametrize("key", ["settings", "eval_seed"])
def test_evaluate_of_a_run_json_without_what_replay_needs_is_one_line(
    small_run, tmp_path, capsys, key
) -> None:
    import shutil

    broken = tmp_path / "run"
    shutil.copytree(small_run, broken)
    run = json.loads((broken / "run.json").read_text())
    del run[key]
    (broken / "run.json").write_text(json.dumps(run))
    rc, _, err = _cli(capsys, "evaluate", str(broken))
    _assert_one_line(rc, err, f"run.json lacks {key}")


def test_evaluate_with_a_diverging_simulation_is_one_line(small_run, capsys, monkeypatch) -> None:
    real_step = EvoGymTaskWrapper.step

    def corrupting_step(self, action):
        obs, reward, terminated, truncated, info = real_step(self, action)
        return np.full_like(obs, np.nan), reward, terminated, truncated, info

    monkeypatch.setattr(EvoGymTaskWrapper, "step", corrupting_step)
    rc, _, err = _cli(capsys, "evaluate", str(small_run))
    _assert_one_line(rc, err, "re-evaluating the best policy failed: non-finite observation")


def test_evaluate_of_a_policy_with_nan_weights_is_one_line(small_run, tmp_path, capsys) -> None:
    import shutil

    broken = tmp_path / "run"
    shutil.copytree(small_run, broken)
    policy = _policy(broken, "best")
    with torch.no_grad():
        policy.action_net.bias.fill_(float("nan"))
    replace_sb3_weights(broken / "policy_best.zip", policy.state_dict())
    rc, _, err = _cli(capsys, "evaluate", str(broken))
    _assert_one_line(rc, err, "the policy has non-finite weights")


def test_evaluate_says_whether_the_reevaluation_equals_run_json_exactly(small_run, tmp_path, capsys) -> None:
    import shutil

    fitness = json.loads((small_run / "run.json").read_text())["fitness"]
    rc, out, _ = _cli(capsys, "evaluate", str(small_run))
    assert rc == 0
    assert out.splitlines()[-1] == (
        f"mean return {fitness:.6g} over 1 episode(s) of the best policy; "
        f"run.json fitness {fitness:.6g} (equal exactly)"
    )
    # One unit in the last place apart: the same six digits, but not equal.
    tampered = tmp_path / "run"
    shutil.copytree(small_run, tampered)
    run = json.loads((tampered / "run.json").read_text())
    run["fitness"] = math.nextafter(fitness, math.inf)
    (tampered / "run.json").write_text(json.dumps(run))
    rc, out, _ = _cli(capsys, "evaluate", str(tampered))
    assert rc == 0
    assert out.splitlines()[-1].endswith(
        f"run.json fitness {fitness:.6g} (differs by {fitness - run['fitness']:.3g})"
    )
