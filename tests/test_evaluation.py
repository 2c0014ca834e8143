"""Evaluation of fast-backend runs (PortablePolicy files) in both simulators, and evaluate --backend.

The fast-style run folder here is built from a real, briefly trained SB3 run: its best and final
policies are converted to :class:`PortablePolicy` files, and its fitness and final return are
measured in the fast simulator by a hand-written episode loop (not morphcomp's evaluation code), as
the fast backend records them. That is everything a fast run folder holds that evaluation reads.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation import evaluate_run
from morphcomp.evaluation.replay import build_env, load_policy
from morphcomp.training import RunResult
from morphcomp.training.portable import PortablePolicy
from morphcomp.training.run_folder import PORTABLE_POLICY_FILES, load_run
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.run_folders import episode_by_hand, sb3_run_with_fast_copy

TASK = "Walker-v0"
BODY = "33333/30303/30303"


@dataclasses.dataclass(frozen=True)
class Runs:
    sb3: Path
    fast: Path
    run: dict  # the fast run's run.json
    policy: PortablePolicy  # its best policy
    fast_obs: list[np.ndarray]  # the fast simulator's first 100 observations under it, episode 0
    evogym_return: float  # its return in real EvoGym, episode 0, computed by hand
    evogym_obs: list[np.ndarray]  # EvoGym's observations, the same episode


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    result, sb3, fast = sb3_run_with_fast_copy(tmp_path_factory.mktemp("runs"), body=BODY, task=TASK)
    run = load_run(sb3)
    seed = run["eval_seed"]
    best, final = (PortablePolicy.load(fast / PORTABLE_POLICY_FILES[which]) for which in ("best", "final"))
    # 256 steps are evaluated once, at the end, so the best policy is the final one and one
    # evaluation gives both numbers.
    assert all(
        np.array_equal(a, b)
        for a, b in zip((*best.kernels, *best.biases), (*final.kernels, *final.biases), strict=True)
    )
    # The fast backend's fitness, computed apart from evaluate_policy: the re-evaluation test then
    # compares two independent paths through the fast simulator.
    assert run["settings"]["eval_episodes"] == 1
    fitness, fast_obs = episode_by_hand(best, seed, "fast", task=TASK, body=BODY)
    fast_obs = fast_obs[:100]
    fast_result = dataclasses.replace(
        result, backend="fast", run_dir=str(fast), fitness=fitness, final_return=fitness
    )
    (fast / "run.json").write_text(json.dumps(fast_result.to_json(), indent=2))
    evogym_return, evogym_obs = episode_by_hand(best, seed, "evogym", task=TASK, body=BODY)
    return Runs(
        sb3=sb3,
        fast=fast,
        run=load_run(fast),
        policy=PortablePolicy.load(fast / "policy_best.npz"),
        fast_obs=fast_obs,
        evogym_return=evogym_return,
        evogym_obs=evogym_obs,
    )


def test_the_fast_run_json_has_every_run_result_field(runs) -> None:
    assert set(runs.run) == {f.name for f in dataclasses.fields(RunResult)}
    assert RunResult.from_json(runs.run).backend == "fast"
    # run.json files written before the field existed are EvoGym runs.
    old = {
        key: value
        for key, value in json.loads((runs.sb3 / "run.json").read_text()).items()
        if key != "backend"
    }
    assert RunResult.from_json(old).backend == "evogym"


def test_a_fast_run_reevaluates_to_its_fitness_exactly_in_the_fast_simulator(runs) -> None:
    assert isinstance(load_policy(runs.fast, runs.run, "best"), PortablePolicy)
    # No simulator named: the run's own backend, fast.
    assert evaluate_run(runs.fast) == [runs.run["fitness"]]
    # A fast run's own policy file is its portable one.
    assert evaluate_run(runs.fast, portable=True) == [runs.run["fitness"]]


def test_a_fast_run_evaluated_in_evogym_gets_evogyms_return(runs) -> None:
    """EvoGym's return, and close to the fast simulator's.

    The simulators agree to about 1e-13 m per 100 env steps (docs/simulator.md); over a full
    episode a chaotic gait (contact stick/slip) amplifies that by about e every 7 steps, and returns
    then differ by a few % in EvoGym against itself. This policy, trained 256 steps, still acts
    near its initial mean (a head of gain 0.01): a slow, non-chaotic gait, so the agreement holds
    over the whole episode. Walker-v0's return telescopes to the centre of mass's displacement, so
    its difference is bounded by the position difference at the end, measured 0 to 3e-14 m here;
    the tolerance, 1e-9, leaves four orders of magnitude for another CPU's libm. A chaotic gait
    is the transfer experiment's subject (benchmarks/transfer.py), not a unit test's.
    """
    assert evaluate_run(runs.fast, which="final", simulator="evogym") == [runs.evogym_return]
    assert len(runs.evogym_obs) == 501  # a full Walker-v0 episode
    assert abs(runs.evogym_return - runs.run["fitness"]) <= 1e-9
    # Step by step over the first 100 steps, the observations agree as the parity tests require.
    for k, (fast, evogym) in enumerate(zip(runs.fast_obs, runs.evogym_obs[:100], strict=True)):
        assert np.abs(fast - evogym).max() <= 1e-8, k
    # The conversion keeps the policy: SB3's own (float32) policy got nearly the same return in
    # EvoGym during training. Actions differ by float32 rounding, about 1e-7.
    assert abs(runs.evogym_return - load_run(runs.sb3)["fitness"]) <= 1e-8


def test_evaluate_backend_evogym_json_reports_the_transfer(runs) -> None:
    result = morphcomp("evaluate", str(runs.fast), "--backend", "evogym", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["returns"] == [runs.evogym_return] and data["mean_return"] == runs.evogym_return
    assert data["fitness"] == runs.run["fitness"]
    assert (data["backend"], data["trained_backend"]) == ("evogym", "fast")
    assert data["ratio"] == runs.evogym_return / runs.run["fitness"]
    assert data["equals_run_json"] == (runs.evogym_return == runs.run["fitness"])


def test_evaluate_text_says_trained_on_and_evaluated_in(runs, capsys) -> None:
    from morphcomp.cli import main

    fitness, mean = runs.run["fitness"], runs.evogym_return
    assert main(["evaluate", str(runs.fast), "--backend", "evogym"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"episode 1: return {mean:.6g}",
        f"mean return {mean:.6g} over 1 episode(s) of the best policy; run.json fitness {fitness:.6g} "
        f"(trained on fast; evaluated in evogym: keeps {100 * mean / fitness:.1f}% of it)",
    ]


def test_an_sb3_run_evaluates_in_the_fast_simulator(runs, capsys) -> None:
    from morphcomp.cli import main

    fitness = load_run(runs.sb3)["fitness"]
    assert main(["evaluate", str(runs.sb3), "--backend", "fast", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert (data["backend"], data["trained_backend"]) == ("fast", "evogym")
    # SB3's float32 policy acting in the fast simulator: the physics' agreement, as above.
    assert abs(data["mean_return"] - fitness) <= 1e-9
    assert data["ratio"] == data["mean_return"] / fitness


@pytest.mark.parametrize(
    ("mean", "recorded", "backend", "expected", "ratio"),
    [
        (0.5, 0.5, "evogym", "0.5 (equal exactly)", 1.0),
        (0.25, 0.5, "evogym", "0.5 (differs by -0.25)", 0.5),
        (0.25, 0.5, "fast", "0.5 (trained on evogym; evaluated in fast: keeps 50.0% of it)", 0.5),
        (-0.25, -0.5, "fast", "-0.5 (trained on evogym; evaluated in fast: differs by 0.25)", None),
        (0.25, 0.0, "fast", "0 (trained on evogym; evaluated in fast: differs by 0.25)", None),
        (0.25, None, "fast", "none", None),
    ],
)
def test_the_comparison_line(mean, recorded, backend, expected, ratio) -> None:
    from morphcomp.commands.evaluate import comparison, transfer_ratio

    assert comparison(mean, recorded, backend=backend, trained="evogym") == expected
    assert transfer_ratio(mean, recorded) == ratio


def _broken_copy(runs: Runs, tmp_path: Path, **changes) -> Path:
    folder = tmp_path / "run"
    shutil.copytree(runs.fast, folder)
    run = json.loads((folder / "run.json").read_text())
    run.update(changes)
    (folder / "run.json").write_text(json.dumps(run))
    return folder


def test_a_fast_run_without_its_policy_is_one_line(runs, tmp_path) -> None:
    folder = _broken_copy(runs, tmp_path)
    (folder / "policy_best.npz").unlink()
    assert_one_line_error(
        morphcomp("evaluate", str(folder)), "no portable best policy (policy_best.npz); the run saved none"
    )


def test_a_fast_run_with_nan_weights_is_one_line(runs, tmp_path) -> None:
    folder = _broken_copy(runs, tmp_path)
    policy = runs.policy
    nan_bias = np.full_like(policy.biases[0], np.nan)
    PortablePolicy(**{**_fields(policy), "biases": (nan_bias, *policy.biases[1:])}).save(
        folder / "policy_best.npz"
    )
    with pytest.raises(
        MorphcompError, match=r"policy_best.npz: the policy has non-finite weights \(its training"
    ):
        evaluate_run(folder)


def test_a_policy_of_another_action_convention_is_one_line(runs, tmp_path) -> None:
    folder = _broken_copy(runs, tmp_path)
    PortablePolicy(**{**_fields(runs.policy), "rescale_actions": False}).save(folder / "policy_best.npz")
    with pytest.raises(
        MorphcompError, match=r"rescale_actions=False, run\.json True: the folder mixes two runs"
    ):
        evaluate_run(folder)


def test_an_unknown_backend_in_run_json_is_one_line(runs, tmp_path) -> None:
    folder = _broken_copy(runs, tmp_path, backend="gpu")
    assert_one_line_error(morphcomp("evaluate", str(folder)), "unknown backend 'gpu' in run.json")


def _fields(policy: PortablePolicy) -> dict:
    return {f.name: getattr(policy, f.name) for f in dataclasses.fields(policy)}


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"simulator": "bullet"}, "unknown simulator 'bullet': use one of evogym, fast"),
        ({"simulator": "fast", "render_mode": "rgb_array"}, "the fast simulator cannot render"),
        ({"simulator": "fast", "task": "Climber-v0"}, "the fast simulator has no task 'Climber-v0'"),
    ],
)
def test_build_env_refuses_what_the_fast_simulator_cannot_do(kwargs, needle) -> None:
    args = {"task": TASK, "body": Body.from_text(BODY), "seed": 0, "rescale_actions": True, **kwargs}
    with pytest.raises(MorphcompError, match=needle):
        build_env(**args)


def test_evaluate_run_refuses_an_unknown_simulator(runs) -> None:
    with pytest.raises(MorphcompError, match="unknown simulator 'gpu'"):
        evaluate_run(runs.fast, simulator="gpu")


def test_render_draws_a_fast_run_in_evogym(runs, tmp_path) -> None:
    # render_gif takes its environment and policy from run_env and load_policy: a fast run's
    # portable policy is drawn by EvoGym's renderer, and the episode is its EvoGym evaluation.
    # (Here rather than in tests/test_render.py because it needs this module's fast run.)
    from morphcomp.evaluation.render import render_gif

    rendered = render_gif(runs.fast, tmp_path / "fast.gif", every=50, width=64, height=32)
    assert (rendered.steps, rendered.frames) == (500, 11)
    assert rendered.total_return == runs.evogym_return
    assert rendered.path.stat().st_size > 0
