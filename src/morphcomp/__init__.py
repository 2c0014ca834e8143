"""morphcomp: morphological vs. control complexity of EvoGym soft robots."""

from morphcomp.bodies.body import Body, InvalidBodyError
from morphcomp.bodies.metrics import METRIC_NAMES, MorphologyMetrics, compute_metrics
from morphcomp.errors import MorphcompError

__version__ = "0.1.0"

__all__ = [
    "METRIC_NAMES",
    "Body",
    "InvalidBodyError",
    "MorphcompError",
    "MorphologyMetrics",
    "__version__",
    "compute_metrics",
]
