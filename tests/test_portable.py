"""PortablePolicy: the SB3 conversion against SB3 itself, the file round trip, and bad input."""

from __future__ import annotations

import copy
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from morphcomp.bodies.body import Body
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.replay import build_env
from morphcomp.sim.constants import ACTION_HIGH, ACTION_LOW
from morphcomp.training.portable import FORMAT_VERSION, PortablePolicy
from morphcomp.training.spec import ControllerSpec, actor_network, flops

BODY = "33/33"  # Walker-v0: obs_dim 22, act_dim 4


def _sb3_ppo(rescale: bool, hidden: tuple[int, ...] = (16, 16)):
    from stable_baselines3 import PPO

    env = build_env("Walker-v0", Body.from_text(BODY), seed=0, rescale_actions=rescale)
    model = PPO(
        "MlpPolicy",
        env,
        seed=0,
        device="cpu",
        policy_kwargs=ControllerSpec(hidden=hidden).policy_kwargs("ppo"),
    )
    # A fresh actor's head has gain 0.01, so its actions sit near 0 and never reach the bound in
    # [-1, 1]; random weights of unit scale make many actions clip, on both sides.
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in model.policy.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator))
    return model, env


def _float64_reference(model, obs: np.ndarray, low: float, high: float) -> np.ndarray:
    """SB3's own actor modules run in float64, clipped as ``PPO.predict`` clips."""
    policy = copy.deepcopy(model.policy).double()
    with torch.no_grad():
        mean = policy.action_net(policy.mlp_extractor.forward_actor(torch.as_tensor(obs))).numpy()
    return np.clip(mean, low, high)


@pytest.mark.parametrize("rescale", [True, False])
def test_from_sb3_predicts_what_sb3_predicts(rescale) -> None:
    model, env = _sb3_ppo(rescale)
    try:
        policy = PortablePolicy.from_sb3(model, rescale_actions=rescale)
        low, high = (-1.0, 1.0) if rescale else (ACTION_LOW, ACTION_HIGH)
        assert (float(env.action_space.low[0]), float(env.action_space.high[0])) == (low, high)
        assert policy.action_bounds == (low, high)
        obs = np.random.default_rng(0).normal(scale=2.0, size=(2000, env.observation_space.shape[0]))
        # Real observations too, from the env's first steps.
        first, _ = env.reset(seed=0)
        obs = np.vstack([obs, first])
        ours, state = policy.predict(obs, deterministic=True)
        assert state is None
        mean = policy.mean_action(obs)
        clipped = (mean < low) | (mean > high)
        assert 0.2 < clipped.mean() < 0.9, clipped.mean()  # both regimes are exercised
        assert ((mean < low) & clipped).any() and ((mean > high) & clipped).any()

        # Exact arithmetic check: the same network in float64 through torch (another matmul, another
        # summation order) agrees to rounding.
        reference = _float64_reference(model, obs, low, high)
        assert np.abs(ours - reference).max() <= 1e-12

        # SB3's predict casts observations and runs the network in float32 (preprocess_obs calls
        # .float()), so it cannot agree to 1e-12; it agrees to float32 rounding (eps 6e-8) grown
        # through three layers of width 16 at unit-scale weights, and clipped actions are equal.
        theirs, _ = model.predict(obs, deterministic=True)
        assert theirs.shape == ours.shape
        assert np.abs(ours - theirs).max() <= 1e-4 * (1 + np.abs(mean).max())
        far = (mean < low - 1e-3) | (mean > high + 1e-3)
        assert np.array_equal(ours[far], theirs[far])
        # One observation at a time, as run_episode calls it.
        single, _ = policy.predict(obs[0])
        assert single.shape == (policy.act_dim,)
        assert np.array_equal(single, ours[0])
    finally:
        env.close()


def test_from_sb3_dimensions_activation_and_flops() -> None:
    model, env = _sb3_ppo(True, hidden=(16, 8))
    try:
        policy = PortablePolicy.from_sb3(model, rescale_actions=True)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        assert (policy.obs_dim, policy.act_dim, policy.hidden) == (obs_dim, act_dim, (16, 8))
        assert [k.shape for k in policy.kernels] == [(obs_dim, 16), (16, 8), (8, act_dim)]
        assert policy.activation == "tanh"
        assert np.array_equal(policy.log_std, model.policy.log_std.detach().double().numpy())
        assert policy.flops == flops(obs_dim, act_dim, (16, 8)) == 2 * (obs_dim * 16 + 16 * 8 + 8 * act_dim)
    finally:
        env.close()


def test_from_sb3_of_a_linear_policy() -> None:
    model, env = _sb3_ppo(True, hidden=())
    try:
        policy = PortablePolicy.from_sb3(model, rescale_actions=True)
        obs = np.random.default_rng(2).normal(size=(50, policy.obs_dim))
        weight = model.policy.action_net.weight.detach().double().numpy()
        bias = model.policy.action_net.bias.detach().double().numpy()
        assert policy.hidden == ()
        np.testing.assert_allclose(policy.mean_action(obs), obs @ weight.T + bias, rtol=0, atol=1e-12)
    finally:
        env.close()


def _sb3_off_policy(algo: str, rescale: bool, **kwargs):
    """An SB3 SAC, TD3 or DDPG actor of 2x16 units with random weights of unit scale."""
    from morphcomp.training.presets import algo_class

    env = build_env("Walker-v0", Body.from_text(BODY), seed=0, rescale_actions=rescale)
    model = algo_class(algo)(
        "MlpPolicy",
        env,
        seed=0,
        device="cpu",
        buffer_size=10,
        policy_kwargs=ControllerSpec(hidden=(16, 16)).policy_kwargs(algo),
        **kwargs,
    )
    generator = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for parameter in model.policy.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator))
    return model, env


@pytest.mark.parametrize("rescale", [True, False])
@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_from_sb3_of_an_off_policy_actor_predicts_what_sb3_predicts(algo, rescale) -> None:
    model, env = _sb3_off_policy(algo, rescale)
    try:
        policy = PortablePolicy.from_sb3(model, rescale_actions=rescale)
        assert (policy.output, policy.log_std, policy.hidden) == ("tanh", None, (16, 16))
        assert policy.flops == flops(policy.obs_dim, policy.act_dim, (16, 16))
        low, high = policy.action_bounds
        obs = np.random.default_rng(0).normal(scale=2.0, size=(2000, policy.obs_dim))
        ours, _ = policy.predict(obs)
        # The same actor in float64 through torch (actor_network: latent, mean head and tanh for
        # SAC, the actor ending in tanh for TD3 and DDPG), mapped onto the box as SB3 maps it.
        network = copy.deepcopy(actor_network(model)).double()
        with torch.no_grad():
            squashed = network(torch.as_tensor(obs)).numpy()
        reference = low + 0.5 * (squashed + 1.0) * (high - low)
        assert np.abs(ours - reference).max() <= 1e-12
        assert low <= ours.min() and ours.max() <= high
        assert ((ours - low) < 0.05 * (high - low)).any() and ((high - ours) < 0.05 * (high - low)).any()
        # SB3's predict runs float32: agreement to its rounding through three layers.
        theirs, _ = model.predict(obs, deterministic=True)
        assert theirs.shape == ours.shape
        assert np.abs(ours - theirs).max() <= 1e-5 * (high - low)
    finally:
        env.close()


def test_from_sb3_refuses_what_it_cannot_convert() -> None:
    sde, env = _sb3_off_policy("sac", True, use_sde=True)
    try:
        with pytest.raises(MorphcompError, match=r"converts a PPO .* SAC \(without gSDE\)"):
            PortablePolicy.from_sb3(sde, rescale_actions=True)
        with pytest.raises(MorphcompError, match="got str"):
            PortablePolicy.from_sb3("policy.zip", rescale_actions=True)
    finally:
        env.close()


def _hand_policy() -> PortablePolicy:
    """obs_dim 2, hidden 3, act_dim 1, with numbers small enough to work by hand."""
    return PortablePolicy(
        kernels=(np.array([[1.0, 0.0, -1.0], [0.5, 2.0, 0.0]]), np.array([[1.0], [-1.0], [0.5]])),
        biases=(np.array([0.0, 0.0, 0.25]), np.array([0.1])),
        log_std=np.zeros(1),
        rescale_actions=True,
    )


def test_mean_action_and_predict_by_hand() -> None:
    policy = _hand_policy()
    obs = np.array([0.2, -0.4])
    hidden = np.tanh([0.2 - 0.2, -0.8, -0.2 + 0.25])
    expected = hidden[0] - hidden[1] + 0.5 * hidden[2] + 0.1
    assert policy.mean_action(obs) == pytest.approx([expected], abs=1e-15)
    assert policy.predict(obs)[0] == pytest.approx([expected], abs=1e-15)  # 0.77: inside [-1, 1]
    high = np.array([10.0, -10.0])  # hidden pre-activations (5, -20, -9.75): mean about 1.6
    assert policy.mean_action(high)[0] == pytest.approx(np.tanh(5) + np.tanh(20) - 0.5 * np.tanh(9.75) + 0.1)
    assert policy.predict(high)[0][0] == 1.0
    far = np.array([-10.0, 0.0])  # hidden (tanh -10, 0, tanh 10.25): mean -1 + 0.5 + 0.1 = -0.4
    assert policy.mean_action(far)[0] == pytest.approx(np.tanh(-10) + 0.5 * np.tanh(10.25) + 0.1)
    assert PortablePolicy(**{**_fields(policy), "rescale_actions": False}).predict(far)[0][0] == ACTION_LOW
    assert policy.flops == 2 * (2 * 3 + 3 * 1)
    with pytest.raises(MorphcompError, match="deterministic"):
        policy.predict(obs, deterministic=False)
    with pytest.raises(MorphcompError, match=r"shape \(3,\).*\(2,\)"):
        policy.predict(np.zeros(3))


def test_a_tanh_output_by_hand() -> None:
    policy = PortablePolicy(**{**_fields(_hand_policy()), "log_std": None, "output": "tanh"})
    obs = np.array([0.2, -0.4])
    hidden = np.tanh([0.2 - 0.2, -0.8, -0.2 + 0.25])
    pre = hidden[0] - hidden[1] + 0.5 * hidden[2] + 0.1
    assert policy.mean_action(obs) == pytest.approx([pre], abs=1e-15)
    assert policy.predict(obs)[0] == pytest.approx([np.tanh(pre)], abs=1e-15)  # [-1, 1]: tanh itself
    in_evogym_box = PortablePolicy(**{**_fields(policy), "rescale_actions": False})
    expected = ACTION_LOW + 0.5 * (np.tanh(pre) + 1.0) * (ACTION_HIGH - ACTION_LOW)
    assert in_evogym_box.predict(obs)[0] == pytest.approx([expected], abs=1e-15)
    # Where the Gaussian's mean (about 1.6) is clipped to 1, the tanh output squashes it.
    high = np.array([10.0, -10.0])
    squashed = policy.predict(high)[0][0]
    assert squashed == pytest.approx(np.tanh(policy.mean_action(high)[0]), abs=1e-15) and squashed < 0.93


def _arrays(policy: PortablePolicy) -> tuple[np.ndarray, ...]:
    return (*policy.kernels, *policy.biases, *(() if policy.log_std is None else (policy.log_std,)))


def _fields(policy: PortablePolicy) -> dict:
    return {
        "kernels": policy.kernels,
        "biases": policy.biases,
        "log_std": policy.log_std,
        "activation": policy.activation,
        "rescale_actions": policy.rescale_actions,
        "output": policy.output,
    }


def test_the_policy_is_frozen_and_owns_its_arrays() -> None:
    kernel = np.ones((2, 1))
    policy = PortablePolicy(
        kernels=(kernel,), biases=(np.zeros(1),), log_std=np.zeros(1), rescale_actions=True
    )
    kernel[0, 0] = 5.0
    assert policy.kernels[0][0, 0] == 1.0
    assert policy.kernels[0].dtype == np.float64
    with pytest.raises(ValueError):
        policy.kernels[0][0, 0] = 2.0
    with pytest.raises(AttributeError):
        policy.rescale_actions = False  # type: ignore[misc]
    # Comparison and hashing by identity (field-wise == of arrays would raise).
    assert policy == policy and policy != _hand_policy() and len({policy, policy}) == 1


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"kernels": ()}, "at least one layer"),
        ({"biases": (np.zeros(3),)}, "one bias per kernel"),
        (
            {"kernels": (np.zeros((2, 3)), np.zeros((4, 1)))},
            r"layer 1: kernel of shape \(4, 1\), expected \(3, out\)",
        ),
        ({"kernels": (np.zeros(6), np.zeros((3, 1)))}, r"layer 0: kernel of shape \(6,\)"),
        ({"biases": (np.zeros(2), np.zeros(1))}, r"layer 0: bias of shape \(2,\), expected \(3,\)"),
        ({"log_std": np.zeros(2)}, r"log_std of shape \(2,\), expected \(1,\)"),
        ({"activation": "relu"}, "unknown activation 'relu'"),
        ({"rescale_actions": "yes"}, "rescale_actions must be True or False"),
        ({"log_std": ["a"]}, "not an array of numbers"),
        ({"log_std": None}, r"log_std of shape None, expected \(1,\)"),
        ({"output": "tanh"}, "a tanh-output policy has no log_std"),
        ({"output": "softmax"}, "unknown policy output 'softmax'"),
    ],
)
def test_bad_shapes_are_one_line_errors(change, needle) -> None:
    with pytest.raises(MorphcompError, match=needle) as error:
        PortablePolicy(**{**_fields(_hand_policy()), **change})
    assert "\n" not in str(error.value)


@settings(max_examples=25, deadline=None)
@given(
    widths=st.lists(st.integers(1, 6), min_size=2, max_size=4),
    rescale=st.booleans(),
    output=st.sampled_from(["gaussian", "tanh"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_save_load_round_trip_is_bit_exact(tmp_path_factory, widths, rescale, output, seed) -> None:
    rng = np.random.default_rng(seed)
    policy = PortablePolicy(
        kernels=tuple(rng.normal(size=(a, b)) for a, b in itertools.pairwise(widths)),
        biases=tuple(rng.normal(size=b) for b in widths[1:]),
        log_std=rng.normal(size=widths[-1]) if output == "gaussian" else None,
        rescale_actions=rescale,
        output=output,
    )
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    policy.save(path)
    loaded = PortablePolicy.load(path)
    assert loaded.rescale_actions == rescale and loaded.activation == policy.activation
    assert loaded.output == output and (loaded.log_std is None) == (output == "tanh")
    for a, b in zip(_arrays(loaded), _arrays(policy), strict=True):
        assert a.dtype == np.float64 and a.shape == b.shape and a.tobytes() == b.tobytes()
    assert not any(p.name.endswith(".tmp") for p in path.parent.iterdir())  # atomic: no temp left


def test_the_file_holds_the_documented_keys(tmp_path) -> None:
    path = tmp_path / "p.npz"
    _hand_policy().save(path)
    with np.load(path, allow_pickle=False) as data:
        assert set(data.files) == {
            "actor.0.kernel",
            "actor.0.bias",
            "actor.1.kernel",
            "actor.1.bias",
            "log_std",
            "metadata",
        }
        metadata = json.loads(str(data["metadata"]))
    assert metadata == {
        "format": "morphcomp.portable_policy",
        "version": FORMAT_VERSION,
        "layers": 2,
        "activation": "tanh",
        "rescale_actions": True,
    }
    # A tanh output names itself and has no log_std; a morphcomp that predates it refuses the file
    # (its arrays lack log_std) rather than reading it as a Gaussian.
    tanh = tmp_path / "tanh.npz"
    PortablePolicy(**{**_fields(_hand_policy()), "log_std": None, "output": "tanh"}).save(tanh)
    with np.load(tanh, allow_pickle=False) as data:
        assert "log_std" not in data.files
        assert json.loads(str(data["metadata"]))["output"] == "tanh"


def _rewrite(path: Path, **changes) -> None:
    with np.load(path, allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    arrays.update(changes)
    arrays = {key: value for key, value in arrays.items() if value is not None}
    np.savez(path, **arrays)


def _metadata(path: Path, **changes) -> np.ndarray:
    with np.load(path, allow_pickle=False) as data:
        metadata = json.loads(str(data["metadata"]))
    return np.array(json.dumps({**metadata, **changes}))


@pytest.mark.parametrize(
    ("damage", "needle"),
    [
        ("missing", "no such policy file"),
        ("truncated", "not a readable policy file"),
        ("text", "not a readable policy file"),
        ("npy", "a single array, not an .npz archive"),
        ("no metadata", "not a morphcomp portable policy"),
        ("other format", "not a morphcomp portable policy"),
        ("version", "format version 99, this morphcomp reads version 1"),
        ("missing layer", "do not match its 2 layers"),
        ("bad layer count", "do not match its [2] layers"),
        ("wrong shape", "layer 1: kernel of shape (4, 1), expected (3, out)"),
        ("nan", "the policy has non-finite weights (its training diverged)"),
        ("inf", "the policy has non-finite weights (its training diverged)"),
    ],
)
def test_a_damaged_file_is_a_one_line_error(tmp_path, damage, needle) -> None:
    path = tmp_path / "policy.npz"
    _hand_policy().save(path)
    if damage == "missing":
        path.unlink()
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "text":
        path.write_text("not a policy\n")
    elif damage == "npy":
        np.save(path.with_suffix(".npy"), np.zeros(3))
        path.with_suffix(".npy").rename(path)
    elif damage == "no metadata":
        _rewrite(path, metadata=None)
    elif damage == "other format":
        _rewrite(path, metadata=_metadata(path, format="something else"))
    elif damage == "version":
        _rewrite(path, metadata=_metadata(path, version=99))
    elif damage == "bad layer count":
        _rewrite(path, metadata=_metadata(path, layers=[2]))
    elif damage == "missing layer":
        _rewrite(path, **{"actor.1.bias": None})
    elif damage == "wrong shape":
        _rewrite(path, **{"actor.1.kernel": np.zeros((4, 1))})
    elif damage == "nan":
        _rewrite(path, **{"actor.0.bias": np.array([0.0, np.nan, 0.0])})
    elif damage == "inf":
        _rewrite(path, log_std=np.array([np.inf]))
    with pytest.raises(MorphcompError) as error:
        PortablePolicy.load(path)
    message = str(error.value)
    assert needle in message and "\n" not in message
    assert message.startswith(str(path))
