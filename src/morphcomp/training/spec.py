"""Controller architecture and its control complexity, measured in FLOPs.

The controller is an MLP with tanh activations; the actor and the critic are separate networks of
the same hidden sizes (the paper: 2 x 256). Control complexity is the cost of one deterministic
forward pass of the **actor only** (the critic is not needed at deployment), at batch 1:

- ``flops = 2 * sum(in * out)`` over the actor's linear layers. This is the convention of
  ``torch.utils.flop_counter.FlopCounterMode`` (one multiply-accumulate = 2 FLOPs; biases and
  activations not counted). For a biased layer it equals the exact count of multiplies and adds
  (``in`` multiplies, ``in - 1`` adds and one bias add per output).
- ``log2_flops = log2(flops)``: about 17.3-17.5 for 2 x 256 actors on 5x5 bodies.
- ``flops_detailed = flops + sum(out)`` (one add per bias) ``+`` one operation per activation
  evaluation (the tanh of every hidden unit, plus the tanh that squashes SAC's and TD3's actions).

See docs/controllers.md for the derivation and the cross-check against FlopCounterMode.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

from morphcomp.errors import MorphcompError

ACTIVATION = "tanh"
"""The activation of every hidden layer, by its name in :data:`TORCH_ACTIVATIONS`."""
TORCH_ACTIVATIONS = {"tanh": "Tanh"}
"""The ``torch.nn`` module class of each activation name."""
MAX_LAYER_SIZE = 4096
"""The widest hidden layer: 16 times the paper's 256."""
MAX_LAYERS = 64
"""The most hidden layers."""
MAX_HIDDEN_WEIGHTS = MAX_LAYER_SIZE * MAX_LAYER_SIZE
"""The most weights between consecutive hidden layers, per network (one 4096 x 4096 pair, 16.8M).

With the actor, the critic and Adam's two moments that is about 1 GB of float32: a larger
controller fails to allocate (``--hidden 100000,100000`` asks for 40 GB) or trains for weeks.
"""


def parse_hidden(text: str) -> tuple[int, ...]:
    """Reads hidden sizes written as ``256,256`` (or ``256x256``); an empty string is a linear policy."""
    text = text.strip()
    if not text:
        return ()
    parts = text.replace("x", ",").split(",")
    try:
        sizes = tuple(int(part) for part in parts)
    except ValueError:
        raise MorphcompError(
            f"cannot read hidden sizes {text!r}: write positive integers separated by commas, e.g. 256,256"
        ) from None
    return validate_hidden(sizes)


def validate_hidden(hidden: tuple[int, ...] | list[int]) -> tuple[int, ...]:
    """Returns ``hidden`` as a tuple, or raises MorphcompError unless every size is a positive integer
    and the controller is within :data:`MAX_LAYER_SIZE`, :data:`MAX_LAYERS` and :data:`MAX_HIDDEN_WEIGHTS`."""
    sizes = tuple(hidden)
    if not all(isinstance(size, int) and not isinstance(size, bool) and size > 0 for size in sizes):
        raise MorphcompError(
            f"hidden sizes must be positive integers, got {_shown_sizes(sizes)}: e.g. 256,256"
        )
    weights = sum(n_in * n_out for n_in, n_out in itertools.pairwise(sizes))
    if max(sizes, default=0) > MAX_LAYER_SIZE or len(sizes) > MAX_LAYERS or weights > MAX_HIDDEN_WEIGHTS:
        raise MorphcompError(
            f"controller {_shown_sizes(sizes)} is too large: at most {MAX_LAYER_SIZE} units per layer, "
            f"{MAX_LAYERS} layers and {MAX_HIDDEN_WEIGHTS:,} weights between hidden layers "
            f"({MAX_LAYER_SIZE}x{MAX_LAYER_SIZE}); e.g. 256,256"
        )
    return sizes


def _shown_sizes(sizes: tuple[object, ...]) -> str:
    """Hidden sizes for a message, cut after a few layers (a 10,000-layer list is not read)."""
    shown = ", ".join(repr(size) for size in sizes[:8])
    return f"[{shown}{', ...' if len(sizes) > 8 else ''}]"


@dataclass(frozen=True, kw_only=True)
class ControllerSpec:
    """The controller's architecture.

    Args:
        hidden: hidden layer sizes of both the actor and the critic; ``()`` is a linear policy.
    """

    hidden: tuple[int, ...] = (256, 256)

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", validate_hidden(self.hidden))

    @property
    def activation(self) -> str:
        """The activation of every hidden layer."""
        return ACTIVATION

    @property
    def name(self) -> str:
        """The hidden sizes as text, e.g. ``256x256`` (``linear`` without hidden layers)."""
        return "x".join(str(size) for size in self.hidden) or "linear"

    @property
    def activation_fn(self) -> type:
        """The ``torch.nn`` module class of :attr:`activation`."""
        import torch

        return getattr(torch.nn, TORCH_ACTIVATIONS[self.activation])

    def policy_kwargs(self, algo: str) -> dict[str, object]:
        """Stable-Baselines3 ``policy_kwargs``: separate actor and critic nets, :attr:`activation_fn`
        (and DDPG's single critic)."""
        critic = "vf" if algo == "ppo" else "qf"
        kwargs: dict[str, object] = {
            "net_arch": {"pi": list(self.hidden), critic: list(self.hidden)},
            "activation_fn": self.activation_fn,
        }
        if algo == "ddpg":
            # SB3's DDPG builds its TD3 policy with one critic; a policy rebuilt to load its weights must too.
            kwargs["n_critics"] = 1
        return kwargs


def layer_sizes(obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> list[tuple[int, int]]:
    """The (in, out) sizes of the actor's linear layers."""
    widths = [obs_dim, *validate_hidden(hidden), act_dim]
    return list(itertools.pairwise(widths))


def _check_dims(obs_dim: int, act_dim: int) -> None:
    if obs_dim < 1 or act_dim < 1:
        raise MorphcompError(f"obs_dim and act_dim must be positive, got {obs_dim} and {act_dim}")


def flops(obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)) -> int:
    """FLOPs of one actor forward pass at batch 1: ``2 * sum(in * out)`` over its linear layers.

    Args:
        obs_dim: observation size.
        act_dim: action size (the body's number of actuators).
        hidden: hidden layer sizes.
    """
    _check_dims(obs_dim, act_dim)
    return 2 * sum(n_in * n_out for n_in, n_out in layer_sizes(obs_dim, act_dim, hidden))


def log2_flops(obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)) -> float:
    """``log2`` of :func:`flops`, the scale the paper reports its β2 on (about 17.3-17.5 for 2 x 256)."""
    return math.log2(flops(obs_dim, act_dim, hidden))


def flops_detailed(
    obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256), *, squash_output: bool = False
) -> int:
    """:func:`flops` plus one add per bias and one operation per activation evaluation.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        hidden: hidden layer sizes (each unit's tanh counts one).
        squash_output: the actor squashes its actions with tanh (SAC, TD3, DDPG), counting ``act_dim``
            more.
    """
    _check_dims(obs_dim, act_dim)
    bias_adds = sum(n_out for _, n_out in layer_sizes(obs_dim, act_dim, hidden))
    activations = sum(hidden) + (act_dim if squash_output else 0)
    return flops(obs_dim, act_dim, hidden) + bias_adds + activations


def env_dims(task: str, body) -> tuple[int, int]:
    """(obs_dim, act_dim) of ``body`` in ``task``, read from the real EvoGym environment.

    Args:
        task: an EvoGym task id.
        body: a :class:`~morphcomp.bodies.body.Body`.
    """
    from morphcomp.tasks import make_env

    env = make_env(task, body, seed=0)
    try:
        return int(env.observation_space.shape[0]), int(env.action_space.shape[0])
    finally:
        env.close()


def actor_network(model):
    """The network a deterministic controller of a trained SB3 ``model`` runs, as one torch module.

    PPO: the actor MLP and its action head (the Gaussian's mean). TD3 and DDPG (SB3's DDPG is its
    TD3 class, with a :class:`TD3Policy`): the actor (ending in tanh).
    SAC: the actor MLP, the mean head and the tanh squash; SB3's SAC also evaluates a log-std head
    on every call, which a deterministic controller does not need and which is left out.

    Args:
        model: a Stable-Baselines3 PPO, SAC, TD3 or DDPG model with an MLP policy, or such a model's
            policy (as :func:`morphcomp.evaluation.replay.load_policy` returns it).
    """
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    policy = getattr(model, "policy", model)
    if isinstance(policy, ActorCriticPolicy):
        return torch.nn.Sequential(policy.mlp_extractor.policy_net, policy.action_net)
    if isinstance(policy, SACPolicy):
        return torch.nn.Sequential(policy.actor.latent_pi, policy.actor.mu, torch.nn.Tanh())
    if isinstance(policy, TD3Policy):
        return policy.actor.mu
    raise MorphcompError(f"no actor network rule for {type(model).__name__}: use PPO, SAC, TD3 or DDPG")


def module_flops(network) -> int:
    """``2 * sum(in * out)`` over the ``torch.nn.Linear`` layers of ``network``."""
    import torch

    return 2 * sum(
        layer.in_features * layer.out_features
        for layer in network.modules()
        if isinstance(layer, torch.nn.Linear)
    )
