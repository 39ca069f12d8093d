"""SLAM filters: shared motion/camera maths, the event stream, and the filters.

``FILTERS`` maps a filter name to its class; :func:`run_filter` runs one over a Run and
returns :class:`Estimates`, the same shape for every filter.
"""

from .ekf import EkfSlam
from .estimates import Estimates, load_estimates

FILTERS = {"ekf": EkfSlam}

from .runner import run_filter  # noqa: E402  (needs FILTERS at call time only)

__all__ = ["FILTERS", "EkfSlam", "Estimates", "load_estimates", "run_filter"]
