"""Controllers: architecture and FLOPs, training presets, training, evaluation and rendering.

The study stage uses :class:`ControllerSpec`, :func:`flops`, :func:`log2_flops`,
:func:`flops_detailed`, :func:`env_dims`, :func:`train` (returning a :class:`RunResult`) and
:func:`evaluate_run`; ``morphcomp.control.render`` draws a trained policy as a GIF.
``morphcomp.control.fast_training.train_fast`` trains many runs at once on the fast backend
(JAX, imported only there), whose policies are :class:`PortablePolicy` files.
"""

from morphcomp.control.evaluation import evaluate_run
from morphcomp.control.portable import PortablePolicy
from morphcomp.control.presets import ALGOS, PRESETS, RunSettings, TrainConfig, resolve_config
from morphcomp.control.run_folder import RunResult
from morphcomp.control.spec import ControllerSpec, env_dims, flops, flops_detailed, log2_flops, parse_hidden
from morphcomp.control.training import train

__all__ = [
    "ALGOS",
    "PRESETS",
    "ControllerSpec",
    "PortablePolicy",
    "RunResult",
    "RunSettings",
    "TrainConfig",
    "env_dims",
    "evaluate_run",
    "flops",
    "flops_detailed",
    "log2_flops",
    "parse_hidden",
    "resolve_config",
    "train",
]
