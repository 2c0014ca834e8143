"""A trained actor as plain float64 NumPy arrays: runnable, saveable and loadable without torch or JAX.

Every backend saves its policies in this format: the fast backend (JAX PPO on :mod:`morphcomp.sim`)
natively, the EvoGym backend beside SB3's ``.zip`` (:meth:`PortablePolicy.from_sb3` converts a PPO,
SAC, TD3 or DDPG actor, weights copied exactly). The network is the actor of
:mod:`morphcomp.training.spec`: hidden layers with the activation and a linear output layer, read
by :data:`OUTPUTS`: PPO's Gaussian mean with a state-independent log-std, or SAC's, TD3's and
DDPG's tanh-squashed action.

File format (``.npz``, written atomically): ``actor.<i>.kernel`` (``(in, out)``) and
``actor.<i>.bias`` for each linear layer ``i`` in order, ``log_std`` (Gaussian outputs only), and
``metadata``, a JSON string holding ``format``, ``version``, ``layers``, ``activation``,
``rescale_actions`` and, for a tanh output only, ``"output": "tanh"`` (files without it are
Gaussian, as every file before it was; a morphcomp that predates it refuses a tanh file, which has no
``log_std``, rather than misreading it). Nothing is pickled.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from morphcomp.errors import MorphcompError
from morphcomp.fileio import UnreadableArchive, read_plain_npz
from morphcomp.sim.constants import ACTION_HIGH, ACTION_LOW
from morphcomp.training.spec import ACTIVATION, TORCH_ACTIVATIONS

FORMAT = "morphcomp.portable_policy"
FORMAT_VERSION = 1
_ACTIVATIONS = {"tanh": np.tanh}
GAUSSIAN, TANH = "gaussian", "tanh"
OUTPUTS = (GAUSSIAN, TANH)
"""How the last layer becomes an action. ``gaussian`` (PPO): it is the Gaussian's mean, and the
deterministic action is that mean clipped to the action box, as ``PPO.predict`` clips. ``tanh`` (SAC,
TD3, DDPG): the action is ``tanh`` of it, mapped linearly from [-1, 1] onto the box, as SB3's
``unscale_action`` maps a squashed action."""


def _frozen(array: Any, name: str) -> np.ndarray:
    try:
        out = np.array(array, dtype=np.float64)  # a copy: the caller's array cannot change the policy
    except (TypeError, ValueError) as err:
        raise MorphcompError(f"policy {name} is not an array of numbers ({err})") from None
    out.setflags(write=False)
    return out


# eq=False: field-wise == of NumPy arrays has no truth value; policies compare (and hash) by identity.
@dataclass(frozen=True, kw_only=True, eq=False)
class PortablePolicy:
    """An actor MLP as float64 arrays; duck-types Stable-Baselines3's deterministic ``predict``.

    Args:
        kernels: the linear layers' weights, each ``(in, out)``; the first takes the observation,
            the last gives the action mean.
        biases: the linear layers' biases, each ``(out,)``.
        log_std: the Gaussian's state-independent log standard deviation, ``(act_dim,)``; None
            for a tanh output (SAC's log-std depends on the state, and no deterministic action uses it).
        activation: the hidden layers' activation, by its name in :mod:`morphcomp.training.spec`.
        rescale_actions: the policy acts in [-1, 1] (the env is wrapped in ``RescaleAction``);
            otherwise in EvoGym's own action box [0.6, 1.6].
        output: one of :data:`OUTPUTS`.

    Raises:
        MorphcompError: the shapes do not make a chain of layers, or the activation is unknown.
    """

    kernels: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    log_std: np.ndarray | None
    activation: str = ACTIVATION
    rescale_actions: bool
    output: str = GAUSSIAN

    def __post_init__(self) -> None:
        kernels = tuple(_frozen(k, f"kernel {i}") for i, k in enumerate(self.kernels))
        biases = tuple(_frozen(b, f"bias {i}") for i, b in enumerate(self.biases))
        if self.output not in OUTPUTS:
            raise MorphcompError(f"unknown policy output {self.output!r}: use one of {', '.join(OUTPUTS)}")
        log_std = None if self.log_std is None else _frozen(self.log_std, "log_std")
        if not kernels or len(kernels) != len(biases):
            raise MorphcompError(
                f"a policy needs one bias per kernel and at least one layer, got {len(kernels)} kernels "
                f"and {len(biases)} biases"
            )
        width = None
        for i, (kernel, bias) in enumerate(zip(kernels, biases, strict=True)):
            if kernel.ndim != 2 or min(kernel.shape) < 1 or (width is not None and kernel.shape[0] != width):
                expected = f"({width}, out)" if width is not None else "(in, out)"
                raise MorphcompError(f"policy layer {i}: kernel of shape {kernel.shape}, expected {expected}")
            if bias.shape != (kernel.shape[1],):
                raise MorphcompError(
                    f"policy layer {i}: bias of shape {bias.shape}, expected ({kernel.shape[1]},)"
                )
            width = kernel.shape[1]
        if self.output == GAUSSIAN and (log_std is None or log_std.shape != (width,)):
            shape = None if log_std is None else log_std.shape
            raise MorphcompError(f"policy log_std of shape {shape}, expected ({width},) (act_dim)")
        if self.output == TANH and log_std is not None:
            raise MorphcompError("a tanh-output policy has no log_std: pass log_std=None")
        if self.activation not in _ACTIVATIONS:
            raise MorphcompError(
                f"unknown activation {self.activation!r}: use one of {', '.join(sorted(_ACTIVATIONS))}"
            )
        if not isinstance(self.rescale_actions, bool | np.bool_):
            raise MorphcompError(f"rescale_actions must be True or False, got {self.rescale_actions!r}")
        object.__setattr__(self, "kernels", kernels)
        object.__setattr__(self, "biases", biases)
        object.__setattr__(self, "log_std", log_std)
        object.__setattr__(self, "rescale_actions", bool(self.rescale_actions))

    @property
    def obs_dim(self) -> int:
        """Observation size."""
        return int(self.kernels[0].shape[0])

    @property
    def act_dim(self) -> int:
        """Action size."""
        return int(self.kernels[-1].shape[1])

    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer sizes (``()`` for a linear policy)."""
        return tuple(int(k.shape[1]) for k in self.kernels[:-1])

    @property
    def flops(self) -> int:
        """``2 * sum(in * out)`` over the layers, as :func:`morphcomp.training.spec.flops`."""
        return 2 * sum(int(k.shape[0]) * int(k.shape[1]) for k in self.kernels)

    @property
    def finite(self) -> bool:
        """Whether every weight is finite (a diverged training leaves NaNs)."""
        extra = () if self.log_std is None else (self.log_std,)
        return all(bool(np.isfinite(a).all()) for a in (*self.kernels, *self.biases, *extra))

    @property
    def action_bounds(self) -> tuple[float, float]:
        """The action box the policy acts in: [-1, 1] with rescaled actions, else EvoGym's [0.6, 1.6]."""
        return (-1.0, 1.0) if self.rescale_actions else (ACTION_LOW, ACTION_HIGH)

    def mean_action(self, obs: Any) -> np.ndarray:
        """The last layer's output (the Gaussian's mean, or the value tanh squashes), not yet
        clipped or squashed, for ``(obs_dim,)`` or ``(N, obs_dim)``."""
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_dim:
            raise MorphcompError(
                f"observation of shape {x.shape}, the policy takes ({self.obs_dim},) or (N, {self.obs_dim}): "
                "is this policy for this body and task?"
            )
        act = _ACTIVATIONS[self.activation]
        for kernel, bias in zip(self.kernels[:-1], self.biases[:-1], strict=True):
            x = act(x @ kernel + bias)
        return x @ self.kernels[-1] + self.biases[-1]

    def predict(self, obs: Any, deterministic: bool = True) -> tuple[np.ndarray, None]:
        """SB3's ``predict`` for the deterministic policy, in :attr:`action_bounds` (:data:`OUTPUTS`).

        Returns ``(action, None)`` (no recurrent state), the form ``model.predict`` returns.
        """
        if not deterministic:
            raise MorphcompError(
                "a PortablePolicy runs only the deterministic policy: call predict(obs, deterministic=True)"
            )
        low, high = self.action_bounds
        if self.output == TANH:
            return low + 0.5 * (np.tanh(self.mean_action(obs)) + 1.0) * (high - low), None
        return np.clip(self.mean_action(obs), low, high), None

    def save(self, path: Path) -> None:
        """Writes the policy to ``path`` (``.npz``) atomically."""
        from morphcomp.fileio import atomic_write_bytes

        arrays = {}
        for i, (kernel, bias) in enumerate(zip(self.kernels, self.biases, strict=True)):
            arrays[f"actor.{i}.kernel"] = kernel
            arrays[f"actor.{i}.bias"] = bias
        metadata: dict[str, Any] = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "layers": len(self.kernels),
            "activation": self.activation,
            "rescale_actions": self.rescale_actions,
        }
        if self.log_std is not None:
            arrays["log_std"] = self.log_std
        if self.output != GAUSSIAN:
            metadata["output"] = self.output
        arrays["metadata"] = np.array(json.dumps(metadata))
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        atomic_write_bytes(Path(path), buffer.getvalue())

    @classmethod
    def load(cls, path: Path) -> PortablePolicy:
        """Reads a file :meth:`save` wrote.

        Raises:
            MorphcompError: the file is missing, corrupt, of another format version, holds arrays
                of the wrong shapes, or non-finite weights.
        """
        path = Path(path)
        if not path.is_file():
            raise MorphcompError(f"{path}: no such policy file")
        try:
            arrays = read_plain_npz(path)
        except UnreadableArchive as err:
            raise MorphcompError(f"{path}: not a readable policy file ({err}); train the run again") from None
        try:
            metadata = json.loads(str(arrays.pop("metadata")[()]))
            if metadata.get("format") != FORMAT:
                raise ValueError(f"format {metadata.get('format')!r}")
        except (KeyError, ValueError, TypeError, AttributeError, IndexError) as err:
            raise MorphcompError(
                f"{path}: not a morphcomp portable policy (no valid metadata: {err}); train the run again"
            ) from None
        if metadata.get("version") != FORMAT_VERSION:
            raise MorphcompError(
                f"{path}: portable policy format version {metadata.get('version')!r}, this morphcomp reads "
                f"version {FORMAT_VERSION}: use the morphcomp that wrote it, or train the run again"
            )
        layers = metadata.get("layers")
        output = metadata.get("output", GAUSSIAN)
        count = layers if isinstance(layers, int) else 0
        expected = {f"actor.{i}.{p}" for i in range(count) for p in ("kernel", "bias")}
        expected |= {"log_std"} if output == GAUSSIAN else set()
        if not isinstance(layers, int) or set(arrays) != expected:
            raise MorphcompError(
                f"{path}: policy arrays {sorted(arrays)} do not match its {layers!r} layers; train the run again"
            )
        try:
            policy = cls(
                kernels=tuple(arrays[f"actor.{i}.kernel"] for i in range(layers)),
                biases=tuple(arrays[f"actor.{i}.bias"] for i in range(layers)),
                log_std=arrays.get("log_std"),
                activation=metadata.get("activation"),
                rescale_actions=metadata.get("rescale_actions"),
                output=output,
            )
        except MorphcompError as err:
            raise MorphcompError(f"{path}: {err}") from None
        if not policy.finite:
            raise MorphcompError(f"{path}: the policy has non-finite weights (its training diverged)")
        return policy

    @classmethod
    def from_sb3(cls, model: Any, *, rescale_actions: bool) -> PortablePolicy:
        """Converts the actor of a Stable-Baselines3 ``MlpPolicy`` (weights copied exactly).

        PPO (a Gaussian, Box-action policy): the actor MLP and its mean head, with the log-std.
        SAC: the actor MLP and its mean head, squashed by tanh (its log-std head is left out).
        TD3 and DDPG (SB3's DDPG is its TD3 class): the actor, whose last module is the tanh.

        Args:
            model: an SB3 ``PPO``, ``SAC``, ``TD3`` or ``DDPG``, or its policy.
            rescale_actions: whether the model acts in [-1, 1] (the run's ``rescale_actions``).
        """
        import torch
        from stable_baselines3.common.distributions import DiagGaussianDistribution
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor
        from stable_baselines3.sac.policies import SACPolicy
        from stable_baselines3.td3.policies import TD3Policy

        policy = getattr(model, "policy", model)
        if isinstance(policy, ActorCriticPolicy) and isinstance(policy.action_dist, DiagGaussianDistribution):
            extractor, modules, output = (
                policy.pi_features_extractor,
                [*policy.mlp_extractor.policy_net],
                GAUSSIAN,
            )
            modules.append(policy.action_net)
        elif isinstance(policy, SACPolicy) and not policy.actor.use_sde:
            extractor, modules, output = policy.actor.features_extractor, [*policy.actor.latent_pi], TANH
            modules.append(policy.actor.mu)
        elif isinstance(policy, TD3Policy) and isinstance(policy.actor.mu[-1], torch.nn.Tanh):
            extractor, modules, output = policy.actor.features_extractor, [*policy.actor.mu][:-1], TANH
        else:
            raise MorphcompError(
                "from_sb3 converts a PPO with a Gaussian (Box-action) policy, or a SAC (without gSDE), "
                f"TD3 or DDPG actor, got {type(model).__name__}"
            )
        if not isinstance(extractor, FlattenExtractor):
            raise MorphcompError(
                f"from_sb3 needs the MlpPolicy's flatten features extractor, got {type(extractor).__name__}"
            )
        names = {getattr(torch.nn, cls_name): name for name, cls_name in TORCH_ACTIVATIONS.items()}
        linears, activations = [], set()
        for module in modules:
            if isinstance(module, torch.nn.Linear):
                linears.append(module)
            elif type(module) in names:
                activations.add(names[type(module)])
            else:
                raise MorphcompError(f"from_sb3: unsupported layer {type(module).__name__} in the actor")
        if len(activations) > 1:
            raise MorphcompError(f"from_sb3: the actor mixes activations {sorted(activations)}")

        def numpy(tensor: Any) -> np.ndarray:
            return tensor.detach().cpu().double().numpy()

        return cls(
            # torch stores a Linear's weight as (out, in).
            kernels=tuple(numpy(layer.weight).T for layer in linears),
            biases=tuple(numpy(layer.bias) for layer in linears),
            log_std=numpy(policy.log_std) if output == GAUSSIAN else None,
            activation=activations.pop() if activations else ACTIVATION,
            rescale_actions=rescale_actions,
            output=output,
        )
