"""FLOPs of the actor: exact hand-computed values, FlopCounterMode on independent MLPs and on real SB3
actors, and ``morphcomp flops`` against the real environment's dimensions."""

from __future__ import annotations

import itertools
import json
import math
from math import prod

import evogym.envs  # noqa: F401  (registers the EvoGym ids)
import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch.utils.flop_counter import FlopCounterMode

from morphcomp.bodies.body import Body
from morphcomp.cli import main
from morphcomp.errors import MorphcompError
from morphcomp.tasks import make_env
from morphcomp.training import ControllerSpec, env_dims, flops, flops_detailed, log2_flops, parse_hidden
from morphcomp.training.spec import actor_network, module_flops
from tests.cli_helpers import assert_one_line_error, morphcomp
from tests.conftest import valid_grids

# (obs, act, hidden) -> 2 * sum(in * out), worked out by hand.
EXACT = [
    # 2 * (17*256 + 256*256 + 256*6) = 2 * (4352 + 65536 + 1536): flops.md's HalfCheetah actor.
    ((17, 6, (256, 256)), 142_848),
    # 2 * (376*256 + 65536 + 256*17) = 2 * (96256 + 65536 + 4352): Humanoid.
    ((376, 17, (256, 256)), 332_288),
    # Walker-v0, full 5x5 body: obs 74, act 25: 2 * (18944 + 65536 + 6400).
    ((74, 25, (256, 256)), 181_760),
    # 2 * (4*8 + 8*2)
    ((4, 2, (8,)), 96),
    # A linear policy: 2 * 3 * 1.
    ((3, 1, ()), 6),
    # 2 * (10*64 + 64*32 + 32*16 + 16*5) = 2 * (640 + 2048 + 512 + 80)
    ((10, 5, (64, 32, 16)), 6_560),
]


@pytest.mark.parametrize(("args", "expected"), EXACT)
def test_flops_exact_values(args, expected) -> None:
    assert flops(*args) == expected
    assert log2_flops(*args) == math.log2(expected)


def test_flops_detailed_exact_values() -> None:
    # (4, 2, (8,)): 96 + bias adds (8 + 2) + tanh on the 8 hidden units = 114; tanh on the 2 outputs too: 116.
    assert flops_detailed(4, 2, (8,)) == 114
    assert flops_detailed(4, 2, (8,), squash_output=True) == 116
    # 17-256-256-6: 142848 + (256 + 256 + 6) + 512 = 143878.
    assert flops_detailed(17, 6, (256, 256)) == 143_878


def test_paper_scale_is_17_to_18() -> None:
    # The paper's log2 FLOPs of about 17-18 for 2 x 256 actors on EvoGym's 5x5 bodies.
    assert 17 < log2_flops(50, 8) < log2_flops(90, 25) < 18


def _mlp(obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> torch.nn.Module:
    widths = [obs_dim, *hidden, act_dim]
    layers: list[torch.nn.Module] = []
    for i, (n_in, n_out) in enumerate(itertools.pairwise(widths)):
        layers.append(torch.nn.Linear(n_in, n_out))
        if i < len(hidden):
            layers.append(torch.nn.Tanh())
    return torch.nn.Sequential(*layers)


def _counted(network: torch.nn.Module, obs_dim: int, custom_mapping=None) -> int:
    with FlopCounterMode(display=False, custom_mapping=custom_mapping or {}) as counter, torch.no_grad():
        network(torch.zeros(1, obs_dim))
    return counter.get_total_flops()


def _addmm_with_bias(bias_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
    # 2 m n k for the product plus one add per output element for the bias.
    m, k = a_shape
    _, n = b_shape
    return 2 * m * n * k + m * n


def _pointwise(*args, out_shape=None, **kwargs) -> int:
    return prod(out_shape)


@settings(max_examples=40, deadline=None)
@given(
    obs_dim=st.integers(1, 120),
    act_dim=st.integers(1, 30),
    hidden=st.lists(st.integers(1, 300), max_size=3).map(tuple),
)
def test_flops_equals_flop_counter_mode_on_a_torch_mlp(obs_dim, act_dim, hidden) -> None:
    network = _mlp(obs_dim, act_dim, hidden)
    assert _counted(network, obs_dim) == flops(obs_dim, act_dim, hidden)
    detailed = _counted(
        network,
        obs_dim,
        {torch.ops.aten.addmm: _addmm_with_bias, torch.ops.aten.tanh: _pointwise},
    )
    assert detailed == flops_detailed(obs_dim, act_dim, hidden)


def _sb3_model(algo: str, env: gym.Env, hidden: tuple[int, ...]):
    from stable_baselines3 import PPO, SAC, TD3

    cls = {"ppo": PPO, "sac": SAC, "td3": TD3}[algo]
    extra = {} if algo == "ppo" else {"buffer_size": 10}
    return cls(
        "MlpPolicy",
        env,
        seed=0,
        device="cpu",
        policy_kwargs=ControllerSpec(hidden=hidden).policy_kwargs(algo),
        **extra,
    )


CASES = [
    ("Walker-v0", "33333/30303/30303", (256, 256), "ppo"),
    ("BidirectionalWalker-v0", "3434/1243", (64, 32), "ppo"),
    ("ObstacleTraverser-v1", "333/040", (128,), "ppo"),
    ("Walker-v0", "30/34", (256, 256), "sac"),
    ("ObstacleTraverser-v1", "4444/3333", (32, 32, 32), "td3"),
]


@pytest.mark.parametrize(("task", "text", "hidden", "algo"), CASES)
def test_flops_equals_flop_counter_mode_on_the_sb3_actor(task, text, hidden, algo) -> None:
    env = make_env(task, Body.from_text(text), seed=0)
    try:
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        model = _sb3_model(algo, env, hidden)
        expected = flops(obs_dim, act_dim, hidden)
        obs = torch.as_tensor(env.reset(seed=0)[0], dtype=torch.float32)[None]
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            if algo == "sac":
                # SB3's SAC actor also evaluates a log-std head; the deterministic controller does not.
                actor_network(model)(obs)
            else:
                model.policy._predict(obs, deterministic=True)
        assert counter.get_total_flops() == expected
        assert module_flops(actor_network(model)) == expected
        # The critic is not counted: the policy holds more linear layers than the actor.
        assert module_flops(model.policy) > expected
        # Every hidden layer of the actor is followed by the spec's activation, tanh, and by no other.
        spec = ControllerSpec(hidden=hidden)
        assert spec.activation == "tanh" and spec.activation_fn is torch.nn.Tanh
        layers = list(actor_network(model).modules())
        activations = [m for m in layers if not isinstance(m, torch.nn.Linear | torch.nn.Sequential)]
        squash = 0 if algo == "ppo" else 1
        assert len(activations) == len(hidden) + squash
        assert all(isinstance(m, torch.nn.Tanh) for m in activations)
    finally:
        env.close()


def test_env_dims_are_the_real_environment_sizes() -> None:
    body = Body.from_text("33333/33333/33333/33333/33333")
    # Walker: 2 + 2n with n = 36 corner points; BidirectionalWalker: 5 + 2n; ObstacleTraverser: 14 + 2n.
    assert env_dims("Walker-v0", body) == (74, 25)
    assert env_dims("BidirectionalWalker-v0", body) == (77, 25)
    assert env_dims("ObstacleTraverser-v1", body) == (86, 25)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    grid=valid_grids(max_side=5),
    task=st.sampled_from(["Walker-v0", "BidirectionalWalker-v0", "ObstacleTraverser-v1"]),
)
def test_flops_command_agrees_with_the_formula_for_any_body(capsys, grid, task) -> None:
    body = Body.from_grid(grid)
    assert main(["flops", "--task", task, "--body", body.text, "--hidden", "256,256", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    # Dimensions straight from EvoGym, independently of morphcomp's wrappers.
    env = gym.make(task, body=grid.astype(np.float64))
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    assert set(data) == {"task", "obs_dim", "act_dim", "hidden", "flops", "log2_flops", "flops_detailed"}
    assert (data["task"], data["obs_dim"], data["act_dim"], data["hidden"]) == (
        task,
        obs_dim,
        act_dim,
        [256, 256],
    )
    assert data["flops"] == 2 * (obs_dim * 256 + 256 * 256 + 256 * act_dim)
    assert data["log2_flops"] == math.log2(data["flops"])
    assert data["flops_detailed"] == data["flops"] + (256 + 256 + act_dim) + 512


def test_flops_command_as_a_user_runs_it() -> None:
    result = morphcomp(
        "flops", "--task", "Walker-v0", "--body", "33333/30303/30303", "--hidden", "64,64", "--json"
    )
    assert result.returncode == 0, result.stderr
    # EvoGym's banner goes to stderr, so stdout is exactly one JSON object.
    data = json.loads(result.stdout)
    # obs 50 (2 + 2 * 24 points), act 11: 2 * (50*64 + 64*64 + 64*11).
    assert (data["obs_dim"], data["act_dim"], data["flops"]) == (50, 11, 2 * (3200 + 4096 + 704))
    text = morphcomp("flops", "--task", "Walker-v0", "--body", "33333/30303/30303")
    assert text.returncode == 0
    assert "162,304 FLOPs (log2 17.308)" in text.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--task", "Walker-v0", "--body", "303"], "body is disconnected"),
        (["--task", "Runner-v9", "--body", "33"], "unknown task 'Runner-v9'"),
        (["--task", "Walker-v0", "--body", "33", "--hidden", "256,a"], "cannot read hidden sizes"),
        (["--task", "Walker-v0", "--body", "33", "--hidden", "256,0"], "hidden sizes must be positive"),
    ],
)
def test_flops_command_bad_input_is_one_line(args, needle) -> None:
    assert_one_line_error(morphcomp("flops", *args), needle)


def test_parse_hidden() -> None:
    assert parse_hidden("256,256") == (256, 256)
    assert parse_hidden("64x32") == (64, 32)
    assert parse_hidden("") == ()
    with pytest.raises(MorphcompError, match="positive"):
        ControllerSpec(hidden=(256, -1))
    assert ControllerSpec().name == "256x256" and ControllerSpec(hidden=()).name == "linear"
