"""Training: controllers and their FLOPs, presets, the trainers of every backend, and run folders.

It owns :class:`ControllerSpec` and the FLOPs count (``spec``), the presets (``presets``), the
backend registry (``backends``), Stable-Baselines3 on EvoGym (``sb3``: :func:`train`), the batched
JAX PPO on the fast simulator (``fast``, ``ppo_jax``, ``ppo_config``, ``batch_checkpoint``), the
deterministic evaluation episodes both use (``episodes``), the portable policy format
(``portable``) and the run-folder contract (``run_folder``: :class:`RunResult`).

It may import the foundation (errors, limits, fileio, children), ``bodies``, ``tasks``, ``sim``
and ``plots`` (drawing only); never ``evaluation``, ``studies``, ``analysis``, ``report`` or
``commands`` (tests/test_imports.py).
"""

from morphcomp.training.portable import PortablePolicy
from morphcomp.training.presets import ALGOS, PRESETS, RunSettings, TrainConfig, resolve_config
from morphcomp.training.run_folder import RunResult
from morphcomp.training.sb3 import train
from morphcomp.training.spec import ControllerSpec, env_dims, flops, flops_detailed, log2_flops, parse_hidden

__all__ = [
    "ALGOS",
    "PRESETS",
    "ControllerSpec",
    "PortablePolicy",
    "RunResult",
    "RunSettings",
    "TrainConfig",
    "env_dims",
    "flops",
    "flops_detailed",
    "log2_flops",
    "parse_hidden",
    "resolve_config",
    "train",
]
