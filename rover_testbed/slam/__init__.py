"""SLAM filters: shared motion/camera maths, the event stream, and the filters.

``FILTERS`` maps a filter name to its class; :func:`run_filter` runs one over a Run and
returns :class:`Estimates`, the same shape for every filter.

* ``ekf``: standard EKF-SLAM (paper Sec. 3)
* ``submap``: EKF-SLAM with local submaps, sequential map joining (Sec. 4)
* ``bodyfixed``: body-fixed (robocentric) SLAM with local submaps (Sec. 5)
"""

from .bodyfixed import BodyFixedSlam
from .ekf import EkfSlam
from .estimates import Estimates, load_estimates
from .submap import SubmapSlam

FILTERS = {"ekf": EkfSlam, "submap": SubmapSlam, "bodyfixed": BodyFixedSlam}

from .runner import run_filter  # noqa: E402  (needs FILTERS at call time only)

__all__ = ["FILTERS", "BodyFixedSlam", "EkfSlam", "Estimates", "SubmapSlam", "load_estimates", "run_filter"]
