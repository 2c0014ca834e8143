"""morphcomp: morphological vs. control complexity of EvoGym soft robots."""

from morphcomp.body import Body, InvalidBodyError
from morphcomp.errors import MorphcompError
from morphcomp.metrics import METRIC_NAMES, MorphologyMetrics, compute_metrics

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
